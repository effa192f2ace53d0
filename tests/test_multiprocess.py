"""A real two-process run (gloo CPU collectives, 2 fake devices each) trains, checkpoints, resumes,
and agrees with a one-process run on 4 devices."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from tiny_runs import tiny_run_config

from emma_jax.training import checkpoints

REPO = Path(__file__).resolve().parents[1]
STEPS = 4
CONFIG = tiny_run_config(
    train=dict(batch_size=8, num_steps=STEPS, log_every=1, checkpoint_every=2, eval_every=2),
    optimizer=dict(peak_learning_rate=1e-2, warmup_steps=1, schedule_steps=STEPS),
    parallel=dict(data=2, model=2, rules="fsdp_tensor_parallel"),
    model=dict(vocab_pad_multiple=4),
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int) -> dict:
    return {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", "JAX_PLATFORMS": "cpu"}


def _start_two_processes(config: Path, workdir: Path, *overrides: str) -> list[subprocess.Popen]:
    port = _free_port()
    return [
        subprocess.Popen(
            [sys.executable, "launch/pretrain.py", f"--config={config}", f"--workdir={workdir}", *overrides,
             f"--coordinator_address=127.0.0.1:{port}", "--num_processes=2", f"--process_id={i}", "--cpu_collectives=gloo"],
            cwd=REPO, env=_env(2), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        for i in range(2)
    ]


def _two_processes(config: Path, workdir: Path, *overrides: str) -> list[tuple[str, str]]:
    procs = _start_two_processes(config, workdir, *overrides)
    outputs = [p.communicate(timeout=400) for p in procs]
    for p, (_, err) in zip(procs, outputs):
        assert p.returncode == 0, err[-3000:]
    return outputs


def _losses(workdir: Path, key: str = "train/loss") -> dict[int, float]:
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r[key] for r in records if key in r}


@pytest.mark.slow
def test_two_processes_train_checkpoint_resume_and_match_one_process(tmp_path):
    config = tmp_path / "run.py"
    config.write_text(CONFIG)
    one = tmp_path / "one"
    single = subprocess.run([sys.executable, "launch/pretrain.py", f"--config={config}", f"--workdir={one}"],
                            cwd=REPO, env=_env(4), capture_output=True, text=True, timeout=400)
    assert single.returncode == 0, single.stderr[-3000:]

    two = tmp_path / "two"
    _two_processes(config, two, f"--config.train.num_steps={STEPS // 2}")
    assert checkpoints.Checkpointer(two / "checkpoints").complete_steps() == [STEPS // 2]
    (_, err0), _ = _two_processes(config, two)
    assert f"resumed from step {STEPS // 2}" in err0
    steps = [json.loads(line)["step"] for line in (two / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, STEPS + 1))  # one line per step, from process 0 only, none twice after the resume

    np.testing.assert_allclose(list(_losses(two).values()), list(_losses(one).values()), atol=1e-6, rtol=0)
    assert sorted(_losses(two)) == list(range(1, STEPS + 1))
    np.testing.assert_allclose(_losses(two, "val/loss")[STEPS], _losses(one, "val/loss")[STEPS], atol=1e-6)
    params_two, _ = checkpoints.load_params(two / "checkpoints")
    params_one, _ = checkpoints.load_params(one / "checkpoints")
    for a, b in zip(jax.tree.leaves(params_two), jax.tree.leaves(params_one)):
        np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)


@pytest.mark.slow
def test_sigterm_to_one_process_stops_both_at_one_step_with_a_checkpoint(tmp_path):
    config = tmp_path / "run.py"
    config.write_text(CONFIG)
    workdir = tmp_path / "two"
    long_run = ("--config.train.num_steps=100000", "--config.train.checkpoint_every=100000", "--config.train.eval_every=0")
    procs = _start_two_processes(config, workdir, *long_run)
    metrics = workdir / "metrics.jsonl"
    deadline = time.monotonic() + 300
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs), "the run did not start"
        time.sleep(0.1)
    procs[1].send_signal(signal.SIGTERM)  # a preemption notice to one host only
    outputs = [p.communicate(timeout=300) for p in procs]
    stops = []
    for p, (_, err) in zip(procs, outputs):
        assert p.returncode == 0, err[-3000:]
        stops += [int(m) for m in re.findall(r"stopped by SIGTERM at step (\d+) of 100000", err)]
    assert len(stops) == 2 and stops[0] == stops[1], stops  # both processes name the same step
    stop = stops[0]
    assert checkpoints.Checkpointer(workdir / "checkpoints").complete_steps() == [stop]

    _two_processes(config, workdir, f"--config.train.num_steps={stop + 2}", *long_run[1:])
    one = tmp_path / "one"
    single = subprocess.run([sys.executable, "launch/pretrain.py", f"--config={config}", f"--workdir={one}",
                             f"--config.train.num_steps={stop + 2}", *long_run[1:]],
                            cwd=REPO, env=_env(4), capture_output=True, text=True, timeout=400)
    assert single.returncode == 0, single.stderr[-3000:]
    assert sorted(_losses(workdir)) == list(range(1, stop + 3))
    np.testing.assert_allclose(list(_losses(workdir).values()), list(_losses(one).values()), atol=1e-6, rtol=0)
