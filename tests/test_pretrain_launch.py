"""The launcher: bad configs fail at start; N steps straight == N/2, SIGKILL, resume, N/2 (bitwise)."""

import importlib.util
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from tiny_runs import tiny_run_config

from emma_jax.configs import EMMA_BASE
from emma_jax.training import checkpoints, loop
from emma_jax.training.run_config import model_config, optimizer_config, validate

REPO = Path(__file__).resolve().parents[1]
N = 6
CONFIG = tiny_run_config(
    train=dict(batch_size=8, num_steps=N, log_every=1, checkpoint_every=N // 2, eval_every=0),
    optimizer=dict(peak_learning_rate=1e-2, warmup_steps=0.2),
    parallel=dict(data=4, model=2, rules="fsdp_tensor_parallel"),
)
# Trains with the same config file, and SIGKILLs itself once the step-N/2 checkpoint is on disk.
KILLED_RUN = textwrap.dedent(
    """
    import importlib.util, os, signal, sys, time
    from emma_jax.training import loop
    spec = importlib.util.spec_from_file_location("cfg", sys.argv[1])
    cfg = importlib.util.module_from_spec(spec); spec.loader.exec_module(cfg)
    workdir, kill_at = sys.argv[2], int(sys.argv[3])

    def on_step(step):
        if step == kill_at:
            while not os.path.isdir(os.path.join(workdir, "checkpoints", str(kill_at))):
                time.sleep(0.05)
            os.kill(os.getpid(), signal.SIGKILL)

    loop.train(cfg.get_config(), workdir, on_step=on_step)
    """
)


def _launch(*args, cwd=REPO):
    return subprocess.run(
        [sys.executable, "launch/pretrain.py", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def _losses(workdir: Path) -> dict[int, float]:
    out = {}
    for line in (workdir / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        if "train/loss" in record:
            out[record["step"]] = record["train/loss"]
    return out


def _load_config(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config()


@pytest.fixture
def config_file(tmp_path):
    path = tmp_path / "run.py"
    path.write_text(CONFIG)
    return path


def test_unknown_config_key_fails_at_start(config_file, tmp_path):
    result = _launch(f"--config={config_file}", "--config.train.batchsize=4", f"--workdir={tmp_path / 'w'}")
    assert result.returncode != 0
    assert 'Did you mean "batch_size"' in result.stderr
    bad = tmp_path / "bad.py"
    bad.write_text(CONFIG.replace("return c", "c.optimizer.lr = 1.0\n    return c"))
    result = _launch(f"--config={bad}", f"--workdir={tmp_path / 'w'}")
    assert result.returncode != 0 and 'Key "lr" does not exist' in result.stderr


def test_batch_not_divisible_by_data_parallel_size_fails_at_start(config_file, tmp_path):
    result = _launch(f"--config={config_file}", "--config.train.batch_size=6", f"--workdir={tmp_path / 'w'}")
    assert result.returncode != 0
    assert "batch_size 6 is not divisible by data-parallel size 4" in result.stderr


@pytest.mark.slow
def test_sigkill_and_resume_reproduce_the_straight_run_bitwise(config_file, tmp_path):
    straight = loop.train(_load_config(config_file), str(tmp_path / "straight"))

    workdir = tmp_path / "resumed"
    killed = subprocess.run(
        [sys.executable, "-c", KILLED_RUN, str(config_file), str(workdir), str(N // 2)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert checkpoints.Checkpointer(workdir / "checkpoints").complete_steps() == [N // 2]
    assert sorted(_losses(workdir)) == list(range(1, N // 2 + 1))
    resumed = _launch(f"--config={config_file}", f"--workdir={workdir}")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"resumed from step {N // 2}" in resumed.stderr

    assert _losses(workdir) == straight.losses  # the whole curve, exactly
    params, _ = checkpoints.load_params(workdir / "checkpoints")
    expected, _ = checkpoints.load_params(tmp_path / "straight" / "checkpoints")
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(expected)):
        np.testing.assert_array_equal(a, b)
    final = jax.device_get(straight.state.params)
    np.testing.assert_array_equal(params["encoder"]["layers_0"]["fc1"]["kernel"], final["encoder"]["layers"]["fc1"]["kernel"][0])


def test_config_files_validate_and_the_paper_recipe_is_the_papers():
    for name in ("tiny", "pretrain_base", "dtc_tiny"):
        config = _load_config(REPO / "configs" / f"{name}.py")
        validate(config)
        if name == "pretrain_base":
            assert model_config(config) == EMMA_BASE
            opt = optimizer_config(config, 10252)
            assert (config.train.batch_size, opt.total_steps, opt.warmup_steps, opt.peak_learning_rate) == (2048, 100_000, 10_000, 1e-4)
            assert (opt.b1, opt.b2, opt.eps, opt.weight_decay, opt.clip_norm, opt.decay_mask) == (0.9, 0.999, 1e-8, 0.01, 1.0, "original")


def test_lengths_beyond_the_models_positions_are_refused():
    config = _load_config(REPO / "configs" / "pretrain_base.py")
    config.model.preset = "emma-tiny"  # 32 decoder positions; the recipe's targets are 128 tokens
    with pytest.raises(ValueError, match=r"data.target_length 128 exceeds the model's 32 decoder positions \(emma-tiny\)"):
        validate(config)
    config.data.target_length = 32
    validate(config)
    dtc = _load_config(REPO / "configs" / "dtc_unified.py")
    dtc.model.preset = "emma-tiny-combined"
    with pytest.raises(ValueError, match=r"downstream.max_target_tokens 128 exceeds the model's 32 decoder positions"):
        validate(dtc)


@pytest.mark.slow
def test_finetune_from_a_pretraining_run_into_a_larger_vocabulary(config_file, tmp_path):
    """--init_checkpoint: the 10252 rows are copied into the action vocabulary (10253); the new row
    starts from the fresh init and its logits bias from 0."""
    pretrain = tmp_path / "pretrain"
    result = _launch(f"--config={config_file}", "--config.train.num_steps=1", "--config.parallel.model=1",
                     "--config.parallel.data=-1", f"--workdir={pretrain}")
    assert result.returncode == 0, result.stderr[-2000:]
    finetune = tmp_path / "finetune"
    result = _launch(f"--config={config_file}", "--config.model.preset=emma-tiny-action", "--config.train.num_steps=1",
                     "--config.optimizer.peak_learning_rate=0.0",
                     f"--init_checkpoint={pretrain}", f"--workdir={finetune}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "initialised parameters from" in result.stderr
    before, _ = checkpoints.load_params(pretrain / "checkpoints")
    after, config = checkpoints.load_params(finetune / "checkpoints")
    assert config.vocab_size == 10253
    table = after["word_embeddings"]["embedding"]
    np.testing.assert_array_equal(table[:10252], before["word_embeddings"]["embedding"])  # lr 0: unchanged
    assert np.any(table[10252] != 0)
    np.testing.assert_array_equal(after["final_logits_bias"][10252:], 0)
    np.testing.assert_array_equal(after["encoder"]["layers_0"]["fc2"]["kernel"], before["encoder"]["layers_0"]["fc2"]["kernel"])
