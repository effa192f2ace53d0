"""The loop on the DTC sources: a fine-tune from `downstream.init_checkpoint` that resumes on the
same batches, and the recipes' `simbot` source on the original's databases."""

from __future__ import annotations

import collections
import functools
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_downstream_pipeline import ALL_TASKS, DB_DIR, write_features

from emma_jax.convert import load_init_checkpoint
from emma_jax.data import downstream_pipeline as dp
from emma_jax.data.batch import FILLER_TASK_ID, task_id
from emma_jax.data.sources.simbot import read_instances
from emma_jax.data.tasks import downstream as ds
from emma_jax.training import checkpoints, loop
from emma_jax.training.downstream_data import downstream_datasets, generated_split
from emma_jax.training.run_config import default_config, model_config

STEPS = 4
TINY = {"encoder_layers": 1, "decoder_layers": 1, "attention_window": [128], "d_model": 32,
        "encoder_ffn_dim": 64, "decoder_ffn_dim": 64, "encoder_attention_heads": 2, "decoder_attention_heads": 2}  # fmt: skip
REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def finetune_config(num_steps: int, init_checkpoint: str, eval_every: int = 0):
    c = default_config()
    c.model.update(preset="emma-tiny-combined", overrides=TINY)
    c.data.update(source="generated_simbot", num_examples=24, num_validation_examples=6)
    c.downstream.update(max_frames=2, max_text_tokens=48, max_target_tokens=24, shuffle_objects=True, init_checkpoint=init_checkpoint)
    c.train.update(batch_size=8, num_steps=num_steps, log_every=1, checkpoint_every=2, eval_every=eval_every)
    c.optimizer.update(peak_learning_rate=0.0, schedule_steps=STEPS)
    return c


def test_finetune_starts_from_the_configured_checkpoint_and_resumes_on_the_same_batches(tmp_path):
    pretrain = default_config()
    pretrain.model.overrides = TINY
    pretrain.data.update(num_examples=8, num_frames=1, num_objects=3, text_length=5, target_length=4)
    pretrain.train.update(batch_size=8, num_steps=1, eval_every=0)
    loop.train(pretrain, str(tmp_path / "pretrain"))

    init = str(tmp_path / "pretrain")
    load = functools.partial(load_init_checkpoint, init)  # what launch/pretrain.py does with the config's path
    straight = loop.train(finetune_config(STEPS, init, eval_every=2), str(tmp_path / "straight"), load_init=load)
    half = loop.train(finetune_config(STEPS // 2, init), str(tmp_path / "resumed"), load_init=load)
    resumed = loop.train(finetune_config(STEPS, init), str(tmp_path / "resumed"), load_init=None)  # resumes
    curve = {**half.losses, **resumed.losses}
    assert [curve[s] for s in sorted(curve)] == [straight.losses[s] for s in range(1, STEPS + 1)]
    assert len(set(straight.losses.values())) == STEPS  # every step saw a different batch

    before, _ = checkpoints.load_params(tmp_path / "pretrain")
    after, config = checkpoints.load_params(tmp_path / "straight")
    assert config.vocab_size == 10259
    np.testing.assert_array_equal(after["word_embeddings"]["embedding"][:10252], before["word_embeddings"]["embedding"])
    np.testing.assert_array_equal(after["decoder"]["layers_0"]["fc1"]["kernel"], before["decoder"]["layers_0"]["fc1"]["kernel"])
    validation = [json.loads(line) for line in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    assert any(f"val/loss/{ds.ROUTING_TASK}" in m and f"val/loss/{ds.ACTION_TASK}" in m for m in validation)
    check_eval_launcher(tmp_path / "straight", init)


def check_eval_launcher(workdir: Path, init: str) -> None:
    """`launch/eval.py` on the fine-tuned run scores every validation item, per mission type too."""
    config = workdir.parent / "finetune_config.py"
    config.write_text(
        f"import sys\nsys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        f"from test_downstream_training import finetune_config\n\n"
        f"def get_config():\n    return finetune_config({STEPS}, {init!r})\n"
    )
    result = subprocess.run([sys.executable, "launch/eval.py", f"--config={config}", f"--checkpoint={workdir}", "--num_beams=1"],
                            cwd=REPO, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((workdir / "eval" / f"validation_step{STEPS}.json").read_text())
    split = generated_split(6, seed=1)
    items = dp.split_items(split.instances, split.names, ALL_TASKS, max_frames=2)
    assert report["counts"] == dict(collections.Counter(i.task for i in items))
    assert {"accuracy", "macro_f1"} <= set(report["metrics"][ds.ROUTING_TASK])
    assert {"action_exact_match", "instruction_exact_match"} <= set(report["metrics"][ds.ACTION_TASK])
    assert any(key.startswith(f"{ds.GROUNDING_TASK}/") for key in report["metrics"])  # per mission type
    samples = (workdir / "eval" / f"validation_step{STEPS}_samples.txt").read_text()
    assert "input:      act according to the instruction: inventory: empty. <<commander>>" in samples


def load_recipe(name: str, *args):
    spec = importlib.util.spec_from_file_location(name, CONFIGS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config(*args)


def test_recipe_reads_the_originals_databases_and_feature_files(fixtures_dir, tmp_path):
    db = fixtures_dir / DB_DIR
    for split in ("train", "valid"):
        write_features(read_instances(db / f"simbot_instructions_{split}.db"), tmp_path)
    c = load_recipe("dtc_unified")
    c.train.batch_size = 8
    c.downstream.update(train_db=str(db / "simbot_instructions_train.db"), valid_db=str(db / "simbot_instructions_valid.db"),
                        features_dir=str(tmp_path))  # fmt: skip
    c.data.tokenizer = str(fixtures_dir / "heriot-watt" / "emma-base")
    train, validation = downstream_datasets(c, model_config(c), str(tmp_path), slice(0, 8), 0, 1)
    batch = next(train)
    assert batch["language_token_ids"].shape == (8, 128) and batch["labels"].shape == (8, 128)
    assert batch["scene_features"].shape[1] in (1, 2, 4, 8, 15)
    tasks = {int(t) for b in validation.batches for t in b["task_id"] if t != FILLER_TASK_ID}
    assert tasks == {task_id(ds.ROUTING_TASK), task_id(ds.ACTION_TASK)}  # the fixtures have no Search instructions


def test_simbot_source_names_what_it_lacks(tmp_path):
    c = load_recipe("dtc_modular_cr")
    with pytest.raises(ValueError, match="needs downstream.train_db and downstream.features_dir"):
        downstream_datasets(c, model_config(c), str(tmp_path), slice(0, 8), 0, 1)
    c.downstream.update(train_db="x.db", valid_db="y.db", features_dir=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="SimBot database not found: x.db"):
        downstream_datasets(c, model_config(c), str(tmp_path), slice(0, 8), 0, 1)


def test_run_config_checks_the_downstream_tasks():
    from emma_jax.training.run_config import validate

    c = load_recipe("dtc_unified")
    c.downstream.tasks = (ds.ROUTING_TASK, "navigation")
    with pytest.raises(ValueError, match=r"downstream.tasks must be some of .*got \['contextual_routing', 'navigation'\]"):
        validate(c)
