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


@pytest.mark.parametrize("name, want", [
    ("linear", ((0, 0.0), (5, 5e-5), (10, 1e-4), (55, 5e-5), (100, 0.0), (120, 0.0))),
    ("constant_with_warmup", ((0, 0.0), (5, 5e-5), (10, 1e-4), (55, 1e-4), (100, 1e-4), (120, 1e-4))),
    ("constant", ((0, 1e-4), (5, 1e-4), (10, 1e-4), (100, 1e-4))),
])
def test_schedules_are_hfs(name, want):
    """HF's get_linear_schedule_with_warmup, get_constant_schedule_with_warmup, get_constant_schedule."""
    schedule = learning_rate_schedule(OptimizerConfig(peak_learning_rate=1e-4, total_steps=100, warmup_steps=10, schedule=name))
    for step, value in want:
        np.testing.assert_allclose(float(schedule(step)), value, rtol=1e-6, atol=1e-12)


def test_schedule_takes_a_huge_total():
    schedule = learning_rate_schedule(OptimizerConfig(total_steps=2**40, warmup_steps=10))
    np.testing.assert_allclose(float(schedule(2**39)), 5e-5, rtol=1e-6)
    with pytest.raises(ValueError, match="schedule must be one of"):
        OptimizerConfig(schedule="cosine")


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


def test_pad_row_trains_by_default_and_buffer_and_vocabulary_padding_never_do():
    params = _params()
    grads = _grads(params, 0.5)
    base = dict(peak_learning_rate=1e-2, total_steps=10, warmup_steps=0, vocab_size=5, pad_token_id=PAD)
    updates = _one_update(OptimizerConfig(**base), params, grads)
    table = np.asarray(updates["word_embeddings"]["embedding"])
    assert np.all(np.asarray(updates["final_logits_bias"]) == 0)
    assert np.all(table[5] == 0)  # vocabulary padding row
    assert np.all(table[[0, PAD, 2, 3, 4]] != 0)  # the pad row trains, as in the original
    frozen = _one_update(OptimizerConfig(freeze_pad_row=True, **base), params, grads)
    table = np.asarray(frozen["word_embeddings"]["embedding"])
    assert np.all(table[PAD] == 0) and np.all(table[5] == 0) and np.all(table[[0, 2, 3, 4]] != 0)
    assert np.all(np.asarray(frozen["final_logits_bias"]) == 0)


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



B1, B2, EPS, WD = 0.9, 0.999, 1e-8, 0.01
ADAMW_STEPS = 1500


def torch_adamw_terms(p, g, m, v, step: int, lr: float, decay: float):
    """torch.optim.AdamW's single-tensor step in float64: (decay term, Adam term, new m, new v,
    scale). The update is the sum of the terms; `scale` is what float32 rounding is relative to
    (the moment update's magnitudes before they cancel, through the same step)."""
    m_scale = B1 * np.abs(m) + (1 - B1) * np.abs(g)
    m = B1 * m + (1 - B1) * g
    v = B2 * v + (1 - B2) * g * g
    denom = np.sqrt(v) / np.sqrt(1 - B2**step) + EPS
    step_size = lr / (1 - B1**step)
    decay_term = -lr * decay * p
    return decay_term, -step_size * m / denom, m, v, np.abs(decay_term) + step_size * m_scale / denom


def _adamw_run():
    """1500 steps of our float32 AdamW on random gradients of many scales (clipping inactive)."""
    rng = np.random.default_rng(0)
    params = {"w": jnp.asarray(rng.normal(size=64), jnp.float32), "bias": jnp.asarray(rng.normal(size=8), jnp.float32)}
    config = OptimizerConfig(peak_learning_rate=1e-3, total_steps=ADAMW_STEPS, warmup_steps=100, clip_norm=1e9)
    opt = make_optimizer(config)
    step_fn = jax.jit(lambda p, s, g: opt.tx.update(g, s, p))
    state = opt.tx.init(params)
    for step in range(1, ADAMW_STEPS + 1):
        grads = {k: jnp.asarray(rng.normal(size=v.shape) * 10 ** rng.uniform(-3, 1), jnp.float32) for k, v in params.items()}
        before, adam_state = params, state[2][0]
        updates, state = step_fn(params, state, grads)
        params = optax.apply_updates(params, updates)
        yield step, float(opt.schedule(step - 1)), before, grads, adam_state, updates


def test_adamw_updates_are_torchs_float64_formula_to_float32_precision():
    """Every update of 1500 steps within 2e-6 of torch's formula in float64 applied to the same
    state, relative to the size of its terms; optax's own adamw is 6.6e-6 off (its float32 1 − β^t
    cancels)."""
    worst = 0.0
    for step, lr, params, grads, adam_state, updates in _adamw_run():
        if lr == 0.0:
            continue
        for k in params:
            decay, adam, _, _, scale = torch_adamw_terms(
                np.asarray(params[k], np.float64), np.asarray(grads[k], np.float64),
                np.asarray(adam_state.mu[k], np.float64), np.asarray(adam_state.nu[k], np.float64),
                step, lr, 0.0 if k == "bias" else WD,
            )
            error = np.abs(np.asarray(updates[k], np.float64) - (decay + adam)) / scale
            worst = max(worst, float(np.max(error)))
    assert worst < 2e-6, worst


def test_adamw_trajectory_follows_torchs_float64_run():
    """The same 1500 gradients through torch's float64 AdamW: parameters agree to float32 drift."""
    p = m = v = None
    for step, lr, params, grads, _, updates in _adamw_run():
        if p is None:
            p = {k: np.asarray(x, np.float64) for k, x in params.items()}
            m, v = ({k: np.zeros_like(x) for k, x in p.items()} for _ in range(2))
        for k in p:
            decay, adam, m[k], v[k], _ = torch_adamw_terms(p[k], np.asarray(grads[k], np.float64), m[k], v[k], step, lr,
                                                        0.0 if k == "bias" else WD)
            p[k] = p[k] + decay + adam
        ours = {k: np.asarray(optax.apply_updates(params, updates)[k], np.float64) for k in p}
    moved = {k: np.abs(p[k] - np.asarray(params[k], np.float64)) for k in p}
    for k in p:
        np.testing.assert_allclose(ours[k], p[k], rtol=0, atol=1e-5 * max(1.0, float(np.max(moved[k]))))
