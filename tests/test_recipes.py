"""The scaled recipes as a pod user launches them, at CPU sizes (slow).

`configs/pretrain_base.py` (bf16, scan + remat, FSDP, 1- and 4-frame buckets) and the DTC
recipes (`configs/dtc_*.py`) change only sizes here: emma-tiny of the same vocabulary variant,
batch 8, 4 steps, texts and targets that fit emma-tiny's 32 decoder positions. Each trains on the 8 fake CPU devices from real inputs (an
ArrayRecord dataset `launch/build_dataset.py` wrote from the fixture instance DB and VinVL
features; the fixture SimBot databases with frame features generated at the original's shapes,
in one 16-frame bucket), checkpoints at step 2, and resumes on a 4 x 2 mesh: steps 3 and 4 must give the losses of the
uninterrupted run.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from emma_jax.data.sources.simbot import read_instances
from emma_jax.training import loop

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
STEPS, RESUME_AT = 4, 2
SIZES = dict(batch_size=8, num_steps=STEPS, log_every=1, checkpoint_every=RESUME_AT, eval_every=0)


def recipe(name: str, **model):
    spec = importlib.util.spec_from_file_location(name, REPO / "configs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config()
    config.model.preset = "emma-tiny" + config.model.preset[len("emma-base"):]  # the same vocabulary variant
    config.model.update(model)
    config.train.update(SIZES)
    config.optimizer.update(warmup_steps=1, schedule_steps=STEPS, peak_learning_rate=1e-3)
    return config


@pytest.fixture(scope="module")
def pretraining_dataset(fixtures_dir, tmp_path_factory) -> Path:
    data_dir = tmp_path_factory.mktemp("built")
    result = subprocess.run(
        [sys.executable, "launch/build_dataset.py", f"--data_dir={data_dir}", "--source=instance_db",
         f"--train={fixtures_dir / 'storage/fixtures/instances.db'}", f"--validation={fixtures_dir / 'storage/fixtures/instances.db'}",
         f"--features_root={fixtures_dir}"],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    return data_dir


@pytest.fixture(scope="module")
def simbot_inputs(fixtures_dir, tmp_path_factory) -> dict:
    from test_downstream_pipeline import DB_DIR, write_features

    root = tmp_path_factory.mktemp("simbot")
    for split in ("train", "valid"):
        write_features(read_instances(fixtures_dir / DB_DIR / f"simbot_instructions_{split}.db"), root)
    arena = root / "arena_definitions.json"
    arena.write_text(json.dumps({"asset_to_label": {}, "special_asset_to_readable_name": {}, "label_to_idx": {}}))
    db = fixtures_dir / DB_DIR
    return dict(
        train_db=str(db / "simbot_instructions_train.db"),
        valid_db=str(db / "simbot_instructions_valid.db"),
        features_dir=str(root),
        arena_definitions=str(arena),
    )


def straight_and_resumed(config, tmp_path: Path) -> tuple[dict[int, float], dict[int, float]]:
    """Losses of an uninterrupted run on 8 data-parallel devices, and of the same run resumed from
    its step-2 checkpoint on a (data 4, model 2) mesh."""
    straight = loop.train(config, tmp_path / "straight")
    resumed_dir = tmp_path / "resumed"
    shutil.copytree(tmp_path / "straight", resumed_dir)
    shutil.rmtree(resumed_dir / "checkpoints" / str(STEPS))
    config.parallel.update(data=4, model=2)
    resumed = loop.train(config, resumed_dir)
    assert resumed.start_step == RESUME_AT
    return straight.losses, resumed.losses


@pytest.mark.parametrize("dtype, rtol", [("bfloat16", 1e-3), ("float32", 1e-6)])
def test_the_pretraining_recipe_trains_and_resumes_on_another_mesh(pretraining_dataset, fixtures_dir, tmp_path, dtype, rtol):
    config = recipe("pretrain_base", dtype=dtype)
    assert (config.model.scan_layers, config.model.remat, config.parallel.rules) == (True, True, "fsdp")
    config.data.update(dir=str(pretraining_dataset), tokenizer=str(fixtures_dir / "heriot-watt/emma-base"), text_length=128,
                       target_length=32)  # emma-tiny's decoder positions
    straight, resumed = straight_and_resumed(config, tmp_path)
    assert sorted(straight) == list(range(1, STEPS + 1)) and sorted(resumed) == [3, 4]
    assert all(0 < loss < 20 for loss in straight.values()), straight
    for step in (3, 4):
        assert resumed[step] == pytest.approx(straight[step], rel=rtol), (step, straight, resumed)
    assert straight[4] != pytest.approx(straight[1], rel=1e-3)  # it trained


@pytest.mark.parametrize("name", ["dtc_unified", "dtc_modular_action", "dtc_modular_cr"])
def test_the_dtc_recipes_train_and_resume_on_another_mesh(simbot_inputs, fixtures_dir, tmp_path, name):
    config = recipe(name)
    # One 16-frame bucket (every batch of a long trajectory's shape, banded under auto); targets
    # that fit emma-tiny's decoder positions.
    config.downstream.update(simbot_inputs, max_frames=16, bucket_frames=(16,), max_target_tokens=32)
    config.data.tokenizer = str(fixtures_dir / "heriot-watt/emma-base")
    straight, resumed = straight_and_resumed(config, tmp_path)
    for step in (3, 4):
        assert resumed[step] == pytest.approx(straight[step], rel=1e-6), (step, straight, resumed)
