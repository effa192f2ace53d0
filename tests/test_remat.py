"""Rematerialisation changes memory and time, never the loss or the gradients (float32), with
dropout on, scanned and unscanned, dense and banded attention (whose window must stay static
under remat), and the run config's `model.remat` reaches the model."""

import jax
import numpy as np
import pytest

from emma_jax.data.batch import BatchShape, synthetic_batch
from emma_jax.model import Emma
from emma_jax.training import components
from emma_jax.training.run_config import default_config
from emma_jax.training.state import init_params
from emma_jax.training.step import microbatch_grads

SHAPE = BatchShape(4, 2, 8, 7, 5)


def small_config(scan_layers: bool, remat: bool, attention_impl: str):
    config = default_config()
    config.model.preset = "emma-tiny"
    config.model.overrides = {"encoder_layers": 2, "decoder_layers": 2, "attention_window": [16, 16], "dropout": 0.1}
    config.model.scan_layers = scan_layers
    config.model.remat = remat
    config.model.attention_impl = attention_impl
    return config


def loss_and_grads_fn(model: Emma, batch):
    """jit(params, dropout key) -> (loss sum, gradients) of the train step's micro-batch gradient."""

    def run(params, key):
        grads, terms = microbatch_grads(model, params, batch, key, 0, label_smoothing=0.0, grad_accum_steps=1)
        return terms.loss_sum, grads

    return jax.jit(run)


@pytest.mark.parametrize("attention_impl", ["dense", "banded"])
@pytest.mark.parametrize("scan_layers", [False, True], ids=["unscanned", "scanned"])
def test_remat_gives_the_same_loss_and_gradients(scan_layers, attention_impl):
    plain, _ = components.build_model(small_config(scan_layers, remat=False, attention_impl=attention_impl))
    rematted, _ = components.build_model(small_config(scan_layers, remat=True, attention_impl=attention_impl))
    assert rematted.runtime.remat and not plain.runtime.remat
    batch = synthetic_batch(SHAPE, vocab_size=plain.config.vocab_size, seed=1)
    params = init_params(plain, batch, jax.random.PRNGKey(0))
    plain_fn, remat_fn = loss_and_grads_fn(plain, batch), loss_and_grads_fn(rematted, batch)
    loss, grads = plain_fn(params, jax.random.PRNGKey(7))
    loss_remat, grads_remat = remat_fn(params, jax.random.PRNGKey(7))
    assert np.isfinite(loss) and loss > 0
    np.testing.assert_allclose(float(loss_remat), float(loss), rtol=1e-6)
    flat, flat_remat = jax.tree.leaves(grads), jax.tree.leaves(grads_remat)
    assert len(flat) == len(flat_remat)
    for g, g_remat in zip(flat, flat_remat):
        np.testing.assert_allclose(np.asarray(g_remat), np.asarray(g), rtol=0, atol=1e-6)
    # Dropout is on: another dropout key changes the loss, so equal losses mean equal masks.
    assert abs(float(plain_fn(params, jax.random.PRNGKey(8))[0]) - float(loss)) > 1e-4
