"""`model.attention_impl` from the run config: dense, banded and auto agree through the launcher's
model, on multi-frame batches longer than the window (2-D and 3-D masks), in training losses,
logits and decoding."""

import dataclasses

import jax
import numpy as np
import pytest

from emma_jax import vocabulary
from emma_jax.data.batch import BatchShape, collate, synthetic_examples
from emma_jax.evaluation import decoding
from emma_jax.model import Emma
from emma_jax.model.attention import BANDED_FROM_LENGTH, resolve_impl
from emma_jax.model_inputs import ENCODER_INPUT_FIELDS
from emma_jax.training import components
from emma_jax.training.run_config import default_config, validate
from emma_jax.training.state import init_params, model_inputs
from emma_jax.training.step import eval_step

FRAMES, OBJECTS_PER_FRAME, TEXT, TARGET = 16, 31, 12, 6
SHAPE = BatchShape(3, FRAMES, FRAMES * OBJECTS_PER_FRAME, TEXT, TARGET)  # S = 524, windows 32 and 16


def run_config(impl: str, *, scan_layers: bool = False, windows=(32, 16)):
    config = default_config()
    config.model.preset = "emma-tiny"
    config.model.overrides = {"encoder_layers": len(windows), "decoder_layers": 1, "attention_window": list(windows)}
    config.model.scan_layers = scan_layers
    config.model.attention_impl = impl
    validate(config)
    return config


def with_temporal_ids(example, rng: np.random.Generator):
    """`example` with random frame temporal ids (history -1, future 1..3) and sorted target ids."""
    frame_ids = rng.choice([-1, 1, 2, 3], size=len(example.scene_features))
    return dataclasses.replace(
        example,
        scene_temporal_ids=frame_ids,
        object_temporal_ids=frame_ids[example.object_frame_tokens - vocabulary.frame_token_id(1)],
        target_temporal_ids=np.sort(rng.choice([1, 2, 3], size=len(example.target_token_ids))),
    )


def trajectory_batch(temporal: bool, vocab_size: int) -> dict[str, np.ndarray]:
    """Synthetic examples; with `temporal`, random frame temporal ids (3-D masks)."""
    examples = synthetic_examples(SHAPE.batch_size, SHAPE, objects_per_frame=OBJECTS_PER_FRAME, vocab_size=vocab_size, seed=3)
    if temporal:
        rng = np.random.default_rng(0)
        examples = [with_temporal_ids(ex, rng) for ex in examples]
    batch = collate(examples, SHAPE)
    assert batch["attention_mask"].ndim == (3 if temporal else 2)
    return batch


def encoder_states(model, params, batch) -> np.ndarray:
    inputs = {k: batch[k] for k in ENCODER_INPUT_FIELDS}
    return np.asarray(model.apply({"params": params}, **inputs, method=Emma.encode)[0])


def test_resolve_impl_picks_banded_from_the_crossover():
    assert resolve_impl("auto", BANDED_FROM_LENGTH - 1, (128,), scanned=False) == "dense"
    assert resolve_impl("auto", BANDED_FROM_LENGTH, (128,), scanned=False) == "banded"
    assert resolve_impl("auto", BANDED_FROM_LENGTH, (128, 64), scanned=True) == "dense"  # banded needs one static window
    assert resolve_impl("dense", 10_000, (128,), scanned=False) == "dense"
    with pytest.raises(ValueError, match="unknown attention impl 'flash'"):
        resolve_impl("flash", 10, (128,), scanned=False)


def test_the_run_config_refuses_an_unknown_impl():
    config = default_config()
    config.model.attention_impl = "flash"
    with pytest.raises(ValueError, match=r"model.attention_impl must be one of \('dense', 'banded', 'auto'\), got 'flash'"):
        validate(config)


@pytest.mark.parametrize("temporal", [False, True], ids=["2d_masks", "3d_masks"])
def test_every_impl_gives_the_same_losses_and_logits(temporal):
    models = {impl: components.build_model(run_config(impl))[0] for impl in ("dense", "banded", "auto")}
    batch = trajectory_batch(temporal, models["dense"].config.vocab_size)
    assert SHAPE.encoder_length >= BANDED_FROM_LENGTH  # auto runs banded here
    params = init_params(models["dense"], batch, jax.random.PRNGKey(0))
    states = {impl: encoder_states(m, params, batch) for impl, m in models.items()}
    logits = {impl: np.asarray(m.apply({"params": params}, **model_inputs(batch)).logits) for impl, m in models.items()}
    losses = {impl: eval_step(params, batch, model=m) for impl, m in models.items()}
    for impl in ("banded", "auto"):
        np.testing.assert_allclose(states[impl], states["dense"], rtol=0, atol=2e-5)
        np.testing.assert_allclose(logits[impl], logits["dense"], rtol=0, atol=2e-5)
        for a, b in zip(jax.tree.leaves(losses[impl]), jax.tree.leaves(losses["dense"])):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    # The check has teeth: these encoder states depend on the window.
    narrow = components.build_model(run_config("dense", windows=(8, 8)))[0]
    assert np.abs(encoder_states(narrow, params, batch) - states["dense"]).max() > 1e-3  # 50x the tolerance


def test_scanned_layers_and_decoding_agree_across_impls():
    """Scanned layers sharing one window run banded under auto; greedy decoding (the encoder pass
    the agent and launch/eval.py use) gives the same tokens."""
    models = {impl: components.build_model(run_config(impl, scan_layers=True, windows=(32, 32)))[0] for impl in ("dense", "auto")}
    batch = trajectory_batch(False, models["dense"].config.vocab_size)
    params = init_params(models["dense"], batch, jax.random.PRNGKey(1))
    config = decoding.DecodingConfig(max_length=6, min_length=6)
    tokens = {impl: np.asarray(decoding.generate(m, params, batch, config).tokens) for impl, m in models.items()}
    np.testing.assert_array_equal(tokens["auto"], tokens["dense"])
    assert (tokens["dense"][:, 1:] != vocabulary.PAD_ID).all()
