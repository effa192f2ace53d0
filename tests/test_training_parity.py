"""Training as the original trains: 20 steps from the golden weights against torch's recipe
(clip_grad_norm_ 1.0, AdamW with its decay groups, constant lr 1e-4, no dropout) transcribed in
float64 and fed our model's gradients. The pad row trains (reference §2)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from golden_utils import load_golden

from emma_jax import vocabulary
from emma_jax.convert import from_torch_state_dict
from emma_jax.model import Emma
from emma_jax.training.losses import sequence_loss_terms
from emma_jax.training.optimizer import OptimizerConfig, decay_mask, make_optimizer
from emma_jax.training.state import create_train_state, model_inputs
from emma_jax.training.step import train_step

STEPS, LEARNING_RATE = 20, 1e-4
B1, B2, EPS, WEIGHT_DECAY, MAX_NORM = 0.9, 0.999, 1e-8, 0.01, 1.0


@pytest.fixture(scope="module")
def golden_run(golden_dir):
    config, state_dict, arrays = load_golden(golden_dir, "emma_small_public")
    config = config.replace(dropout=0.0)
    params = from_torch_state_dict(state_dict, config)["params"]
    batch = {**{k: jnp.asarray(v) for k, v in model_inputs(arrays).items()}, "labels": jnp.asarray(arrays["labels"])}
    return Emma(config), config, params, batch


def loss_and_grads(model, batch):
    """params -> (mean per-sequence loss, its gradient), jitted."""

    def mean_loss(p):
        out = model.apply({"params": p}, **model_inputs(batch), deterministic=True)
        return sequence_loss_terms(out.logits, batch["labels"]).mean()

    return jax.jit(jax.value_and_grad(mean_loss))


def torch_recipe_float64(model, params, batch):
    """The original's training step in float64 on our gradients: (losses, final params)."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    decays = decay_mask(p)
    m, v = (jax.tree.map(np.zeros_like, p) for _ in range(2))
    losses, gradient = [], loss_and_grads(model, batch)
    for step in range(1, STEPS + 1):
        loss, grads = gradient(jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), p))
        losses.append(float(loss))
        grads = jax.tree.map(lambda g: np.asarray(g, np.float64), grads)
        grads["final_logits_bias"] = np.zeros_like(grads["final_logits_bias"])  # a buffer there
        norm = np.sqrt(sum(float(np.sum(g * g)) for g in jax.tree.leaves(grads)))
        scale = min(1.0, MAX_NORM / (norm + 1e-6))

        def adamw(x, g, m_, v_, decays_):
            g = g * scale
            x = x * (1 - LEARNING_RATE * WEIGHT_DECAY * decays_)
            m_ = B1 * m_ + (1 - B1) * g
            v_ = B2 * v_ + (1 - B2) * g * g
            denom = np.sqrt(v_) / np.sqrt(1 - B2**step) + EPS
            return x - LEARNING_RATE / (1 - B1**step) * m_ / denom, m_, v_

        out = jax.tree.map(adamw, p, grads, m, v, decays)
        is_triple = lambda t: isinstance(t, tuple)  # noqa: E731
        p, m, v = (jax.tree.map(lambda t, i=i: t[i], out, is_leaf=is_triple) for i in range(3))
        p["final_logits_bias"] = np.asarray(params["final_logits_bias"], np.float64)
    return losses, p


def our_run(model, config, params, batch, **optimizer):
    opt = make_optimizer(OptimizerConfig(peak_learning_rate=LEARNING_RATE, total_steps=STEPS, warmup_steps=0,
                                         schedule="constant", vocab_size=config.vocab_size, **optimizer))
    state = create_train_state(params, opt.tx, jax.random.PRNGKey(0))
    step = jax.jit(functools.partial(train_step, model=model, optimizer=opt))
    losses = []
    for _ in range(STEPS):
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    return losses, state.params


def pad_row_move(before, after) -> float:
    row = vocabulary.PAD_ID
    return float(np.max(np.abs(np.asarray(after["word_embeddings"]["embedding"][row], np.float64)
                              - np.asarray(before["word_embeddings"]["embedding"][row], np.float64))))


def test_twenty_steps_from_the_golden_weights_follow_the_original_recipe(golden_run):
    model, config, params, batch = golden_run
    reference_losses, reference = torch_recipe_float64(model, params, batch)
    losses, ours = our_run(model, config, params, batch)
    frozen_losses, frozen = our_run(model, config, params, batch, freeze_pad_row=True)
    gap = np.max(np.abs(np.subtract(losses, reference_losses)))
    frozen_gap = np.max(np.abs(np.subtract(frozen_losses, reference_losses)))
    print(f"\nloss curve: reference {np.round(reference_losses[::5], 6)}, max |ours - reference| {gap:.2e}, "
          f"with a frozen pad row {frozen_gap:.2e}; pad row moved {pad_row_move(params, reference):.2e} "
          f"(reference) / {pad_row_move(params, ours):.2e} (ours)")
    assert reference_losses[-1] < reference_losses[0]
    assert gap < 2e-6, gap
    assert frozen_gap > 10 * gap  # freezing the pad row is visibly not the original's recipe
    np.testing.assert_allclose(pad_row_move(params, ours), pad_row_move(params, reference), rtol=1e-3)
    assert 2.0e-3 < pad_row_move(params, ours) < 2.2e-3  # the original, run on these weights: 2.1e-3
    assert pad_row_move(params, frozen) == 0.0
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ours), jax.tree.leaves(reference)):
        np.testing.assert_allclose(np.asarray(a, np.float64), b, rtol=0, atol=2e-6, err_msg=jax.tree_util.keystr(path))
