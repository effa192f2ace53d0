"""The README's first command, as a new user runs it: it learns, says what it did, draws its
losses, and its checkpoint evaluates to the figures the README states (slow)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from emma_jax.training.metric_writer import read_metrics
from emma_jax.training.report import PLOT_FILE

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]
STEPS, LOG_EVERY = 1000, 100  # configs/tiny.py
# The README's "after the quick run" figures, each with a margin below what was measured (5.44,
# 1.99, 0.59, 0.61; VQA's majority answer scores 0.22, MLM and CIDEr start at 0). ITM (0.69 vs
# 0.56 for always "true") and grounding (at the 0.375 of always <vis_token_1>) are too near their
# chance level to hold across machines' rounding, so for them the test checks the form.
FLOORS = {
    ("captioning", "cider"): 3.0,
    ("dense_captioning", "cider"): 1.0,
    ("vqa", "accuracy"): 0.4,
    ("mlm", "exact_match"): 0.4,
}
FORMS = {"itm": r"(true|false)", "visual_grounding": r"<vis_token_\d+>", "captioning": r"a \w+ \w+ (left|right) of a \w+ \w+"}


def _launch(script: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, f"launch/{script}", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=900)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("quick") / "tiny"
    return workdir, _launch("pretrain.py", "--config=configs/tiny.py", f"--workdir={workdir}")


def test_the_quick_run_learns_the_generated_data(quick_run):
    workdir, result = quick_run
    assert result.returncode == 0, result.stderr[-3000:]
    scores = json.loads((workdir / "eval" / f"validation_step{STEPS}.json").read_text())["metrics"]
    below = {k: scores[k[0]][k[1]] for k, floor in FLOORS.items() if scores[k[0]][k[1]] < floor}
    assert not below, f"under the README's figures: {below}; all: {scores}"
    samples = (workdir / "eval" / f"validation_step{STEPS}_samples.txt").read_text()
    rows = re.findall(r"^\[(\w+)\]\n  input: .*\n  target: .*\n  prediction: (.*)$", samples, flags=re.M)
    assert len(rows) == 7 * 5 and all(prediction.strip() for _, prediction in rows)
    for task, form in FORMS.items():
        predicted = [p.strip() for t, p in rows if t == task]
        assert predicted and all(re.fullmatch(form, p) for p in predicted), (task, predicted)


def test_the_quick_run_tells_its_story(quick_run):
    workdir, result = quick_run
    lines = result.stderr.splitlines()
    progress = [line for line in lines if re.match(rf"^\d\d:\d\d:\d\d step +\d+/{STEPS}  loss", line)]
    assert len(progress) == STEPS // LOG_EVERY
    assert all(len(line) < 100 for line in progress)
    first_eta = re.search(r"eta (\d+)s$|eta (\d+)m(\d\d)s$", progress[0])
    assert first_eta, progress[0]  # measured after the compiling first step, so it exists at once
    assert any("compiling the train step" in line for line in lines)
    summary = result.stdout
    assert summary.startswith(f"run complete: {STEPS} steps in ")
    for task in ("mlm", "itm", "captioning", "dense_captioning", "visual_grounding", "vqa", "relation_detection"):
        assert re.search(rf"^  {task} +\d+\.\d{{3}} +\d+\.\d{{3}}", summary, flags=re.M), task
    assert f"checkpoint: {workdir / 'checkpoints' / str(STEPS)}" in summary
    assert f"python launch/eval.py --config=configs/tiny.py --checkpoint={workdir}" in summary
    assert (workdir / PLOT_FILE).read_bytes()[:4] == b"\x89PNG"
    records = read_metrics(workdir / "metrics.jsonl")
    assert [r["step"] for r in records] == list(range(1, STEPS + 1))  # each step once
    assert "eval/validation/vqa/accuracy" in records[-1] and "val/loss/vqa" in records[-1]


def test_eval_prints_the_same_figures_as_a_table(quick_run):
    workdir, _ = quick_run
    result = _launch("eval.py", "--config=configs/tiny.py", f"--checkpoint={workdir}", f"--workdir={workdir / 'again'}")
    assert result.returncode == 0, result.stderr[-3000:]
    in_run = json.loads((workdir / "eval" / f"validation_step{STEPS}.json").read_text())["metrics"]
    table = {line.split()[0]: line.split() for line in result.stdout.splitlines() if line.split()[:1] and line.split()[0] in in_run}
    assert set(table) == set(in_run)
    for task, metrics in in_run.items():
        printed = dict(zip(table[task][2::2], map(float, table[task][3::2])))
        assert printed == pytest.approx({k: round(v, 3) for k, v in metrics.items()}, abs=0.02), task
    assert len(result.stderr.splitlines()) <= 6, result.stderr  # our lines, not the libraries'
    assert (workdir / "again" / "eval" / f"validation_step{STEPS}_samples.html").exists()


def test_a_finished_run_started_again_says_it_is_complete(quick_run):
    workdir, _ = quick_run
    result = _launch("pretrain.py", "--config=configs/tiny.py", f"--workdir={workdir}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith(f"run already complete: step {STEPS} of {STEPS}")
    assert "compiling the train step" not in result.stderr
