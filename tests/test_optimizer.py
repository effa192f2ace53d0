"""AdamW as the original: schedule, decay mask, frozen entries, clipping."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from emma_jax.training.optimizer import (
    OptimizerConfig,
    clip_by_global_norm_as_torch,
    decay_mask,
    learning_rate_schedule,
    make_optimizer,
    resolve_warmup_steps,
)

PAD = 1


def _params():
    rng = np.random.default_rng(0)
    return {
        "word_embeddings": {"embedding": jnp.asarray(rng.normal(size=(6, 3)), jnp.float32)},
        "final_logits_bias": jnp.asarray(rng.normal(size=(6,)), jnp.float32),
        "encoder": {
            "layers_0": {
                "fc1": {"kernel": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32), "bias": jnp.ones((4,))},
                "final_layer_norm": {"scale": jnp.ones((3,)), "bias": jnp.zeros((3,))},
            }
        },
    }


def _grads(params, scale=1.0):
    return jax.tree.map(lambda p: jnp.full_like(p, scale), params)


def test_schedule_is_hf_linear_warmup_then_linear_decay():
    schedule = learning_rate_schedule(OptimizerConfig(peak_learning_rate=1e-4, total_steps=100, warmup_steps=10))
    for step, want in ((0, 0.0), (5, 5e-5), (10, 1e-4), (55, 5e-5), (100, 0.0), (120, 0.0)):
        np.testing.assert_allclose(float(schedule(step)), want, rtol=1e-6, atol=1e-12)


def test_warmup_fraction_and_paper_recipe():
    assert resolve_warmup_steps(0.05, 2000) == 100
    assert resolve_warmup_steps(10_000, 100_000) == 10_000
    schedule = learning_rate_schedule(OptimizerConfig(total_steps=100_000, warmup_steps=10_000))
    np.testing.assert_allclose(float(schedule(10_000)), 1e-4, rtol=1e-6)
    np.testing.assert_allclose(float(schedule(55_000)), 5e-5, rtol=1e-6)
    with pytest.raises(ValueError, match="warmup_steps"):
        OptimizerConfig(total_steps=10, warmup_steps=20)
    with pytest.raises(ValueError, match="decay_mask"):
        OptimizerConfig(decay_mask="none")


def get(tree, *path):
    for key in path:
        tree = tree[key]
    return tree


def test_decay_masks():
    params = _params()
    original = decay_mask(params, "original")
    conventional = decay_mask(params, "conventional")
    layer = ("encoder", "layers_0")
    assert get(original, *layer, "final_layer_norm", "scale") is True  # the original decays LN weights
    assert get(conventional, *layer, "final_layer_norm", "scale") is False
    for mask in (original, conventional):
        assert get(mask, *layer, "fc1", "kernel") is True
        assert get(mask, *layer, "fc1", "bias") is False
        assert get(mask, *layer, "final_layer_norm", "bias") is False
        assert get(mask, "word_embeddings", "embedding") is True


def _one_update(config, params, grads):
    tx = make_optimizer(config).tx
    updates, _ = tx.update(grads, tx.init(params), params)
    return updates


def test_frozen_entries_get_no_update_and_pad_row_unfreezes_after_resize():
    params = _params()
    grads = _grads(params, 0.5)
    base = dict(peak_learning_rate=1e-2, total_steps=10, warmup_steps=0, vocab_size=5, pad_token_id=PAD)
    updates = _one_update(OptimizerConfig(**base), params, grads)
    table = np.asarray(updates["word_embeddings"]["embedding"])
    assert np.all(np.asarray(updates["final_logits_bias"]) == 0)
    assert np.all(table[PAD] == 0) and np.all(table[5] == 0)  # pad row, vocabulary padding row
    assert np.all(table[[0, 2, 3, 4]] != 0)
    resized = _one_update(OptimizerConfig(freeze_pad_row=False, **base), params, grads)
    table = np.asarray(resized["word_embeddings"]["embedding"])
    assert np.all(table[PAD] != 0) and np.all(table[5] == 0)
    assert np.all(np.asarray(resized["final_logits_bias"]) == 0)


def test_adamw_step_matches_torch_formula_with_clipping():
    """First step with β, ε, decoupled decay and global-norm clipping, computed by hand."""
    params = {"w": jnp.asarray([1.0, -2.0, 3.0]), "b": {"bias": jnp.asarray([0.5, 0.5])}}
    grads = {"w": jnp.asarray([3.0, 0.0, -4.0]), "b": {"bias": jnp.asarray([0.0, 12.0])}}  # norm 13
    lr, wd, eps = 1e-2, 0.01, 1e-8
    config = OptimizerConfig(peak_learning_rate=lr, total_steps=4, warmup_steps=0, weight_decay=wd, eps=eps, clip_norm=1.0)
    tx = make_optimizer(config).tx
    state = tx.init(params)
    updates, state = tx.update(grads, state, params)
    new = optax.apply_updates(params, updates)
    for path, decays in ((("w",), True), (("b", "bias"), False)):
        p = np.asarray(params[path[0]] if len(path) == 1 else params["b"]["bias"], np.float64)
        g = np.asarray(grads[path[0]] if len(path) == 1 else grads["b"]["bias"], np.float64) / (13.0 + 1e-6)
        m, v = 0.1 * g, 0.001 * g * g
        adam = (m / 0.1) / (np.sqrt(v / 0.001) + eps)
        want = p * (1 - lr * wd * decays) - lr * adam  # torch: decay, then the Adam step
        got = np.asarray(new[path[0]] if len(path) == 1 else new["b"]["bias"])
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_clipping_is_torchs_formula_with_its_epsilon():
    """g · min(1, max_norm / (norm + 1e-6)); optax's divide would give half, not a third, here."""
    grads = {"a": jnp.asarray([1.2e-6, 0.0]), "b": jnp.asarray([1.6e-6])}  # norm 2e-6
    clip = clip_by_global_norm_as_torch(1e-6)
    clipped, _ = clip.update(grads, clip.init(grads))
    for name in grads:
        np.testing.assert_allclose(clipped[name], np.asarray(grads[name]) / 3.0, rtol=1e-5)
    small = {"a": jnp.asarray([0.3, -0.4])}  # norm 0.5 < 1: unchanged, bit for bit
    unchanged, _ = clip_by_global_norm_as_torch(1.0).update(small, optax.EmptyState())
    np.testing.assert_array_equal(unchanged["a"], small["a"])
