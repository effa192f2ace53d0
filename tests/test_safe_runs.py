"""Safe long runs, through the launcher in subprocesses: a changed config is refused, a corrupt step
is set aside, a failed save stops the run, SIGTERM saves and stops, metrics survive kills, and a bad
file is named in one line with nothing left behind."""

import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tiny_runs import tiny_run_config

from emma_jax.training import checkpoints, run_config

REPO = Path(__file__).resolve().parents[1]
N, EVERY = 12, 3
CONFIG = tiny_run_config(
    train=dict(batch_size=8, num_steps=N, log_every=1, checkpoint_every=EVERY, eval_every=0),
    optimizer=dict(peak_learning_rate=1e-2, warmup_steps=0.2, schedule_steps=N),  # fixed when num_steps changes
)


def _run(*args: str, fault: str | None = None) -> subprocess.CompletedProcess:
    command = [sys.executable, "tests/launch_with_fault.py", fault] if fault else [sys.executable, "launch/pretrain.py"]
    return subprocess.run([*command, *args], cwd=REPO, capture_output=True, text=True, timeout=400)


def _records(workdir: Path) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def _losses(workdir: Path) -> dict[int, float]:
    return {r["step"]: r["train/loss"] for r in _records(workdir)}


def _tree(directory: Path) -> dict[str, bytes]:
    """Every file under `directory` by relative path, with its bytes."""
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def _error_line(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    return [line for line in result.stderr.splitlines() if line.startswith("error: ")][-1]


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("config") / "run.py"
    path.write_text(CONFIG)
    return path


@pytest.fixture(scope="module")
def straight(config_file, tmp_path_factory) -> dict[int, float]:
    """The uninterrupted run's per-step losses."""
    workdir = tmp_path_factory.mktemp("straight")
    result = _run(f"--config={config_file}", f"--workdir={workdir}")
    assert result.returncode == 0, result.stderr[-3000:]
    return _losses(workdir)


@pytest.fixture(scope="module")
def nine_steps(config_file, tmp_path_factory) -> Path:
    """A workdir that trained 9 of the N steps (checkpoints 3, 6, 9)."""
    workdir = tmp_path_factory.mktemp("nine") / "run"
    result = _run(f"--config={config_file}", f"--workdir={workdir}", "--config.train.num_steps=9")
    assert result.returncode == 0, result.stderr[-3000:]
    return workdir


def _copy(workdir: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "run"
    shutil.copytree(workdir, copy)
    return copy


@pytest.mark.slow
def test_a_changed_config_is_refused_and_leaves_the_workdir_byte_identical(config_file, nine_steps, tmp_path):
    workdir = _copy(nine_steps, tmp_path)
    before = _tree(workdir)
    refused = _run(f"--config={config_file}", f"--workdir={workdir}", "--config.train.seed=1",
                   "--config.model.preset=emma-tiny-combined")
    line = _error_line(refused)
    assert "another config: model.preset 'emma-tiny' -> 'emma-tiny-combined', train.seed 0 -> 1" in line
    assert "--allow_config_change=model.preset,train.seed" in line and "another --workdir" in line
    assert _tree(workdir) == before

    shapes = _run(f"--config={config_file}", f"--workdir={workdir}", "--config.model.preset=emma-tiny-combined",
                  "--allow_config_change=model.preset")
    line = _error_line(shapes)
    assert "checkpoint step 9" in line and "another model's parameters" in line and "not corrupt" in line
    assert _tree(workdir) == before  # never taken for a corrupt step


@pytest.mark.slow
def test_safe_changes_resume_and_finish(config_file, nine_steps, straight, tmp_path):
    workdir = _copy(nine_steps, tmp_path)
    resumed = _run(f"--config={config_file}", f"--workdir={workdir}", f"--config.train.num_steps={N}",
                   "--config.train.log_every=2", "--config.parallel.data=4", "--config.parallel.model=2")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resumed from step 9" in resumed.stderr
    np.testing.assert_allclose(list(_losses(workdir).values()), list(straight.values()), rtol=1e-6)


@pytest.mark.slow
def test_a_corrupt_newest_step_is_set_aside_and_the_run_goes_past_it(config_file, nine_steps, straight, tmp_path):
    workdir = _copy(nine_steps, tmp_path)
    data = max((p for p in (workdir / "checkpoints" / "9" / "params").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    resumed = _run(f"--config={config_file}", f"--workdir={workdir}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "checkpoint step 9" in resumed.stderr and "set aside as 9.unreadable-" in resumed.stderr
    assert "resumed from step 6" in resumed.stderr and "Event loop is closed" not in resumed.stderr
    names = os.listdir(workdir / "checkpoints")
    assert sorted(n for n in names if n.isdigit()) == ["12", "6", "9"]
    assert any(n.startswith("9.unreadable-") for n in names)
    assert _losses(workdir) == straight  # steps 7..9 trained again, exactly as the first time


@pytest.mark.slow
def test_a_failed_save_stops_the_run_with_its_cause(config_file, straight, tmp_path):
    workdir = tmp_path / "run"
    failed = _run(f"--config={config_file}", f"--workdir={workdir}", fault="enospc@6")
    line = _error_line(failed)
    assert "saving checkpoint step 6" in line and "No space left on device" in line
    assert "Last complete checkpoint: step 3" in line
    assert checkpoints.Checkpointer(workdir / "checkpoints").complete_steps() == [3]
    assert max(_losses(workdir)) < 9  # stopped before the next save

    resumed = _run(f"--config={config_file}", f"--workdir={workdir}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "step 6 in" in resumed.stderr and "never finished saving" in resumed.stderr
    assert "resumed from step 3" in resumed.stderr
    assert any(".unfinished-" in n for n in os.listdir(workdir / "checkpoints"))
    assert _losses(workdir) == straight


@pytest.mark.slow
def test_sigterm_saves_the_current_step_and_the_resumed_run_matches_bitwise(config_file, straight, tmp_path):
    workdir = tmp_path / "run"
    # The signal lands after step 4 (from its on_step hook), so step 5 is the step in flight.
    stopped = _run(f"--config={config_file}", f"--workdir={workdir}", fault="sigterm@4")
    assert stopped.returncode == 0, stopped.stderr[-3000:]
    assert "stopped by SIGTERM at step 5 of 12; checkpoint step 5 saved" in stopped.stderr
    assert checkpoints.Checkpointer(workdir / "checkpoints").complete_steps() == [3, 5]
    resumed = _run(f"--config={config_file}", f"--workdir={workdir}")
    assert resumed.returncode == 0 and "resumed from step 5" in resumed.stderr, resumed.stderr[-3000:]
    assert _losses(workdir) == straight


@pytest.mark.slow
def test_metrics_hold_each_step_once_in_order_after_three_kills(config_file, straight, tmp_path):
    workdir = tmp_path / "run"
    for kill_at in (5, 8, 11):  # each after a checkpoint, with logged steps past it
        killed = _run(f"--config={config_file}", f"--workdir={workdir}", fault=f"sigkill@{kill_at}")
        assert killed.returncode == -9, killed.stderr[-3000:]
        assert max(_losses(workdir)) > kill_at // EVERY * EVERY
    finished = _run(f"--config={config_file}", f"--workdir={workdir}")
    assert finished.returncode == 0, finished.stderr[-3000:]
    assert [r["step"] for r in _records(workdir)] == list(range(1, N + 1))
    assert _losses(workdir) == straight


@pytest.mark.parametrize("case", ["init_text_ckpt", "init_truncated_safetensors", "convert_without_torch", "not_sqlite",
                                  "train_db_not_sqlite", "bad_arena", "arena_without_key"])
def test_a_bad_file_is_named_in_one_line_and_a_failed_start_leaves_nothing(case, config_file, tmp_path):
    workdir = tmp_path / "run"
    bad = tmp_path / "bad"
    if case == "init_text_ckpt":
        bad = tmp_path / "model.ckpt"
        bad.write_text("not a checkpoint\n")
        result = _run(f"--config={config_file}", f"--workdir={workdir}", f"--init_checkpoint={bad}")
        expected = [str(bad), "not a readable torch checkpoint"]
    elif case == "init_truncated_safetensors":
        bad = tmp_path / "model.safetensors"
        bad.write_bytes(struct.pack("<Q", 4096) + b'{"a": ')
        result = _run(f"--config={config_file}", f"--workdir={workdir}", f"--init_checkpoint={bad}", "--init_config=emma-tiny")
        expected = [str(bad), "not a valid safetensors file", "truncated"]
    elif case == "convert_without_torch":
        bad = tmp_path / "model.ckpt"
        bad.write_bytes(b"PK\x03\x04")
        script = ("import runpy, sys; sys.modules['torch'] = None; sys.argv = ['launch/convert.py'] + sys.argv[1:]; "
                  "runpy.run_path('launch/convert.py', run_name='__main__')")
        result = subprocess.run([sys.executable, "-c", script, "--direction=from_original", f"--input={bad}",
                                 f"--output={workdir}", "--config=emma-tiny"], cwd=REPO, capture_output=True, text=True)
        expected = ["needs torch", 'pip install -e ".[torch]"']
    elif case == "not_sqlite":
        bad = tmp_path / "instances.db"
        bad.write_text("x" * 4096)
        result = subprocess.run([sys.executable, "launch/build_dataset.py", f"--data_dir={workdir}", "--source=instance_db",
                                 f"--train={bad}"], cwd=REPO, capture_output=True, text=True, timeout=300)
        expected = [str(bad), "not a readable instance database"]
    elif case == "train_db_not_sqlite":
        bad = tmp_path / "train.db"
        bad.write_text("x" * 4096)
        result = _run("--config=configs/dtc_tiny.py", f"--workdir={workdir}", "--config.data.source=simbot",
                      f"--config.downstream.train_db={bad}", f"--config.downstream.features_dir={tmp_path}")
        expected = [str(bad), "not a readable"]
    else:
        bad = tmp_path / "arena_definitions.json"
        bad.write_text('{"asset_to_label": ' if case == "bad_arena" else '{"label_to_idx": {}}')
        result = _run("--config=configs/dtc_tiny.py", f"--workdir={workdir}", "--config.data.source=simbot",
                      f"--config.downstream.arena_definitions={bad}", f"--config.downstream.train_db={tmp_path / 'train.db'}")
        expected = [str(bad), "not a JSON arena definitions file" if case == "bad_arena" else "need 'asset_to_label'"]
    line = _error_line(result)
    for part in expected:
        assert part in line, line
    assert not workdir.exists(), sorted(os.listdir(workdir))


def test_the_resume_config_check_names_only_unsafe_keys():
    saved = json.loads(run_config.default_config().to_json())
    config = run_config.default_config()
    config.parallel.data, config.train.num_steps, config.data.num_workers = 4, 500, 2
    run_config.check_resumed_config(config, "W", (), 10, {"run": saved})  # all safe
    config.optimizer.peak_learning_rate, config.model.overrides = 3e-4, {"dropout": 0.0}
    expected = r"model.overrides.dropout None -> 0.0, optimizer.peak_learning_rate 0.0001 -> 0.0003\. "
    with pytest.raises(run_config.ConfigMismatchError, match=expected):
        run_config.check_resumed_config(config, "W", (), 10, {"run": saved})
    run_config.check_resumed_config(config, "W", ("optimizer", "model.overrides"), 10, {"run": saved})
    del saved["train"]["keep_checkpoints"]  # a key an older version did not save counts as its default
    run_config.check_resumed_config(config, "W", ("optimizer", "model"), 10, {"run": saved})
    config.model.overrides = {}  # an override taken away is a change too
    saved["model"]["overrides"] = {"dropout": 0.0}
    with pytest.raises(run_config.ConfigMismatchError, match=r"model.overrides.dropout 0.0 -> None"):
        run_config.check_resumed_config(config, "W", ("optimizer",), 10, {"run": saved})
