"""The DTC recipes: the paper's and the original's settings, the downstream sub-tree."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from emma_jax.data.tasks.downstream import ACTION_TASK, GROUNDING_TASK, ROUTING_TASK, downstream_settings
from emma_jax.training.run_config import model_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, CONFIGS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    "name, vocab, tasks",
    [
        ("dtc_modular_cr", 10258, (ROUTING_TASK,)),
        ("dtc_modular_action", 10253, (ACTION_TASK, GROUNDING_TASK)),
        ("dtc_unified", 10259, (ROUTING_TASK, ACTION_TASK, GROUNDING_TASK)),
    ],
)
def test_paper_recipe(name, vocab, tasks):
    c = load(name).get_config()
    assert model_config(c).vocab_size == vocab
    assert (c.train.num_steps, c.train.batch_size, c.train.label_smoothing) == (10_000, 256, 0.1)
    assert (c.optimizer.peak_learning_rate, c.optimizer.warmup_steps, c.optimizer.weight_decay) == (1e-4, 1000, 0.01)
    assert c.optimizer.clip_norm == 1.0 and not c.optimizer.freeze_pad_row
    assert tuple(c.downstream.tasks) == tasks


def test_original_recipes_match_the_reference_table():
    cr = load("dtc_modular_cr").get_config("original")
    assert (cr.optimizer.peak_learning_rate, cr.optimizer.warmup_steps, cr.train.label_smoothing) == (5e-5, 0.1, 0.05)
    assert (cr.train.batch_size, cr.train.grad_accum_steps, cr.downstream.weight_temperature) == (128, 2, 1.5)
    assert (cr.downstream.num_beams, cr.downstream.max_generated_length) == (2, 8)
    action = load("dtc_modular_action").get_config("original")
    assert (action.optimizer.warmup_steps, action.train.batch_size, action.downstream.max_generated_length) == (0.01, 32, 25)
    unified = load("dtc_unified").get_config("original")
    assert (unified.train.batch_size, unified.train.grad_accum_steps, unified.train.num_steps) == (256, 16, 10_240)
    assert unified.downstream.shuffle_objects and unified.downstream.max_generated_length == 80
    with pytest.raises(ValueError, match="unknown recipe"):
        load("dtc_unified").get_config("other")


def test_downstream_settings_refuse_unknown_keys():
    assert downstream_settings(num_beams=2)["num_beams"] == 2
    with pytest.raises(KeyError, match="unknown downstream settings"):
        downstream_settings(beams=2)


@pytest.mark.parametrize("name", ["dtc_modular_cr", "dtc_modular_action", "dtc_unified"])
@pytest.mark.parametrize("recipe", ["paper", "original"])
def test_recipes_pass_the_run_config_checks(name, recipe):
    from emma_jax.training.run_config import validate

    validate(load(name).get_config(recipe))
