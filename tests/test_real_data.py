"""Real data end to end through the launchers (slow): the fixture instance DB and its VinVL `.pt`
features -> `launch/build_dataset.py` -> `launch/pretrain.py` (emma-small, the released
tokenizer, the paper's recipe at CPU sizes) -> `launch/eval.py` -> `launch/convert.py`."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
# build_dataset.py's summary on the fixture DB (docs/data.md): 34 of 62 instances have their features here.
INSTANCES, SKIPPED = 34, 28
EXAMPLES = {"mlm": 932, "itm": 101, "captioning": 101, "dense_captioning": 20, "visual_grounding": 20, "vqa": 218,
            "relation_detection": 18}  # fmt: skip
EVAL_TASKS = ("captioning", "vqa", "visual_grounding")
RUN = ["--config=configs/pretrain_base.py", "--config.model.preset=emma-small", "--config.data.text_length=64",
       "--config.data.target_length=16"]  # fmt: skip


def launch(script: str, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # one CPU device, as a user's machine
    result = subprocess.run([sys.executable, f"launch/{script}.py", *args], cwd=REPO, env=env, capture_output=True,
                            text=True, timeout=900)  # fmt: skip
    assert result.returncode == 0, f"{script}: {result.stderr[-3000:]}"
    return result


def test_fixture_data_builds_trains_evaluates_and_converts(fixtures_dir, tmp_path):
    db, tokenizer = fixtures_dir / "storage/fixtures/instances.db", fixtures_dir / "heriot-watt/emma-base"
    data, run = tmp_path / "data", tmp_path / "run"

    built = launch("build_dataset", f"--data_dir={data}", "--source=instance_db", f"--train={db}", f"--validation={db}",
                   f"--features_root={fixtures_dir}")  # fmt: skip
    summary = built.stdout + built.stderr
    assert re.search(rf"train: {INSTANCES} instances", summary), summary
    skipped = re.search(r"train: .* skipped (\{.*\})", summary).group(1)
    assert sum(int(n) for n in re.findall(r": (\d+)", skipped)) == SKIPPED, summary
    for task, count in EXAMPLES.items():
        assert re.search(rf"train: .*'{task}': {count}\b", summary), (task, summary)

    data_flags = [f"--config.data.dir={data}", f"--config.data.tokenizer={tokenizer}"]
    launch("pretrain", *RUN, f"--workdir={run}", *data_flags, "--config.train.batch_size=4", "--config.train.num_steps=3",
           "--config.train.log_every=1", "--config.train.eval_every=3", "--config.train.checkpoint_every=3",
           "--config.optimizer.warmup_steps=1")  # fmt: skip
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    losses = [r["train/loss"] for r in records if "train/loss" in r]
    assert len(losses) == 3 and all(math.isfinite(x) and x > 0 for x in losses), losses
    assert any(math.isfinite(r.get("val/loss", math.nan)) for r in records), records[-1]
    assert (run / "checkpoints" / "3").is_dir()

    evaluated = launch("eval", *RUN, f"--checkpoint={run}", *data_flags, f"--config.data.tasks={EVAL_TASKS!r}")
    report = json.loads((run / "eval" / "validation_step3.json").read_text())
    assert report["counts"] == {"captioning": EXAMPLES["captioning"], "vqa": EXAMPLES["vqa"],
                                "visual_grounding": EXAMPLES["visual_grounding"]}  # fmt: skip
    for task in EVAL_TASKS:
        assert all(math.isfinite(v) for v in report["metrics"][task].values()), report["metrics"]
        assert task in evaluated.stdout
    assert (run / "eval" / "validation_step3_samples.html").is_file()

    launch("convert", "--direction=to_original", f"--input={run}", f"--output={tmp_path / 'original'}",
           "--model_name=heriot-watt/emma-small", f"--tokenizer={fixtures_dir / 'heriot-watt/emma-small'}")  # fmt: skip
    out = tmp_path / "original"
    assert (out / "hf" / "config.json").is_file() and (out / "hf" / "pytorch_model.bin").is_file()
    assert (out / "combined.ckpt").is_file() and (out / "heriot-watt" / "emma-small-combined" / "config.json").is_file()
