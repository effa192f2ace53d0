"""The encoder attention on its own: window and global semantics, masks, per-layer windows."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emma_jax import configs
from emma_jax.model import Emma, dummy_inputs
from emma_jax.model.attention import encoder_masks, longformer_attention

HEADS, HEAD_DIM = 2, 4


def reference_attention(local_qkv, global_qkv, real, is_global, window):
    """Per-query loop over the allowed key sets of reference §3.6, in numpy float64."""
    q, k, v = (np.asarray(x, np.float64) for x in local_qkv)
    qg, kg, vg = (np.asarray(x, np.float64) for x in global_qkv)
    batch, length = real.shape
    out = np.zeros(q.shape)
    for b in range(batch):
        for i in range(length):
            if not real[b, i]:
                continue  # pad rows are zero
            if is_global[b, i]:
                keys = [j for j in range(length) if real[b, j]]
                query, key, value = qg[b, i], kg[b, keys], vg[b, keys]
            else:
                keys = [j for j in range(length) if (abs(i - j) <= window // 2 and real[b, j] and not is_global[b, j]) or is_global[b, j]]
                query, key, value = q[b, i], k[b, keys], v[b, keys]
            scores = np.einsum("hd,khd->hk", query, key)
            probs = np.exp(scores - scores.max(-1, keepdims=True))
            probs /= probs.sum(-1, keepdims=True)
            out[b, i] = np.einsum("hk,khd->hd", probs, value)
    return out


def random_qkv(rng, batch, length):
    return tuple(jnp.asarray(rng.normal(size=(batch, length, HEADS, HEAD_DIM)), jnp.float32) for _ in range(3))


def layout(batch, length, text_start, rng):
    """Vision tokens then text (global) with random pads inside both blocks."""
    real = rng.uniform(size=(batch, length)) > 0.15
    is_global = np.zeros((batch, length), bool)
    is_global[:, text_start:] = real[:, text_start:]
    return real, is_global


@pytest.mark.parametrize("window", [128, 6, 40])
def test_dense_attention_matches_the_rules_on_long_sequences(window):
    rng = np.random.default_rng(window)
    batch, length = 2, 300
    real, is_global = layout(batch, length, text_start=260, rng=rng)
    local, global_ = random_qkv(rng, batch, length), random_qkv(rng, batch, length)
    masks = encoder_masks(jnp.asarray(real, jnp.int32), jnp.asarray(is_global, jnp.int32))
    ours = longformer_attention(local, global_, masks, window)
    expected = reference_attention(local, global_, real, is_global, window)
    np.testing.assert_allclose(np.asarray(ours), expected, atol=2e-5)


def test_keys_outside_the_window_and_pads_do_not_change_outputs():
    rng = np.random.default_rng(0)
    batch, length, window = 1, 300, 128
    real, is_global = layout(batch, length, text_start=280, rng=rng)
    real[0, 10] = True
    local, global_ = random_qkv(rng, batch, length), random_qkv(rng, batch, length)
    masks = encoder_masks(jnp.asarray(real, jnp.int32), jnp.asarray(is_global, jnp.int32))
    base = np.asarray(longformer_attention(local, global_, masks, window))

    far = 10 + window // 2 + 1  # a non-global key just outside query 10's window
    assert not is_global[0, far]
    pads = ~real[0]
    changed = tuple(x.at[0, far].add(5.0).at[0, pads].add(3.0) for x in local)
    out = np.asarray(longformer_attention(changed, global_, masks, window))
    np.testing.assert_array_equal(out[0, 10], base[0, 10])  # query 10 never sees `far` or a pad
    assert np.abs(out[0, far] - base[0, far]).max() > 1e-3  # ... while `far` itself does change
    np.testing.assert_array_equal(out[0, pads], 0.0)  # pad rows are zero

    # A global key is seen at any distance, through the local key/value projections.
    text = int(np.flatnonzero(is_global[0])[0])
    moved = tuple(x.at[0, text].add(5.0) for x in local)
    out = np.asarray(longformer_attention(moved, global_, masks, window))
    assert np.abs(out[0, 10] - base[0, 10]).max() > 1e-3


def test_windows_apply_per_layer():
    """With windows (8, 16), layer 0 equals a model with (8, 128); layer 1 does not."""
    config = configs.EMMA_TINY.replace(encoder_layers=2, decoder_layers=1, attention_window=(8, 16))
    inputs = dummy_inputs(config, batch_size=1, num_frames=2, num_objects=40, text_length=3, target_length=2)
    rng = np.random.default_rng(0)
    inputs["object_features"] = rng.normal(size=inputs["object_features"].shape).astype(np.float32)
    inputs["object_coordinates"] = rng.uniform(size=inputs["object_coordinates"].shape).astype(np.float32)
    variables = Emma(config).init(jax.random.PRNGKey(0), **inputs)

    def hidden(windows):
        model = Emma(config.replace(attention_window=windows))
        return np.asarray(model.apply(variables, **inputs, output_hidden_states=True).encoder_hidden_states)

    narrow_wide, narrow_wider = hidden((8, 16)), hidden((8, 128))
    np.testing.assert_array_equal(narrow_wide[1], narrow_wider[1])
    assert np.abs(narrow_wide[2] - narrow_wider[2]).max() > 1e-4


def random_temporal_mask(rng, batch, length, text_start):
    """A 3-D mask from random temporal ids: pads 0, history and text -1, future frames 1..3."""
    ids = rng.choice([0, -1, 1, 2, 3], size=(batch, length), p=[0.1, 0.3, 0.2, 0.2, 0.2])
    ids[:, text_start:] = np.where(rng.uniform(size=(batch, length - text_start)) > 0.1, -1, 0)
    mask = (ids[:, None, :] <= ids[:, :, None]) & (ids[:, :, None] != 0) & (ids[:, None, :] != 0)
    is_global = np.zeros((batch, length), bool)
    is_global[:, text_start:] = ids[:, text_start:] != 0
    return mask.astype(np.int32), is_global


def random_masks(rng, batch, length, text_start, mask_dims):
    """Encoder masks from a random 2-D layout or a random 3-D temporal mask."""
    if mask_dims == 2:
        real, is_global = layout(batch, length, text_start, rng)
        attention_mask = real.astype(np.int32)
    else:
        attention_mask, is_global = random_temporal_mask(rng, batch, length, text_start)
    return encoder_masks(jnp.asarray(attention_mask), jnp.asarray(is_global, jnp.int32))


@pytest.mark.parametrize("window, length", [(128, 300), (6, 61), (40, 300)])
@pytest.mark.parametrize("mask_dims", [2, 3])
def test_banded_attention_equals_dense(window, length, mask_dims):
    rng = np.random.default_rng(window + length + mask_dims)
    batch, text_start = 2, length - 25
    masks = random_masks(rng, batch, length, text_start, mask_dims)
    local, global_ = random_qkv(rng, batch, length), random_qkv(rng, batch, length)
    dense = longformer_attention(local, global_, masks, window, impl="dense")
    banded = longformer_attention(local, global_, masks, window, impl="banded", max_global_tokens=length - text_start)
    np.testing.assert_allclose(np.asarray(banded), np.asarray(dense), atol=2e-6)


@pytest.mark.parametrize("impl", ["dense", "banded"])
@pytest.mark.parametrize("mask_dims", [2, 3])
def test_global_queries_of_the_text_segment_alone_give_the_same_result(impl, mask_dims):
    """The encoder projects global queries for the last T (text) positions only."""
    rng = np.random.default_rng(7 + mask_dims)
    batch, length, window = 3, 90, 16
    text_start = length - 30
    masks = random_masks(rng, batch, length, text_start, mask_dims)
    local, global_ = random_qkv(rng, batch, length), random_qkv(rng, batch, length)
    text_query = (global_[0][:, text_start:],) + tuple(global_[1:])
    kw = dict(impl=impl, max_global_tokens=length - text_start)
    full = longformer_attention(local, global_, masks, window, **kw)
    text_only = longformer_attention(local, text_query, masks, window, **kw)
    if impl == "banded":  # both gather the same max_global_tokens query rows: the same products
        np.testing.assert_array_equal(np.asarray(text_only), np.asarray(full))
    else:  # a 90-row and a 30-row product: XLA:CPU may block them differently (seen: 4.8e-7 apart)
        np.testing.assert_allclose(np.asarray(text_only), np.asarray(full), rtol=0, atol=1e-6)


def test_unknown_attention_impl_is_refused():
    masks = encoder_masks(jnp.ones((1, 4), jnp.int32), jnp.zeros((1, 4), jnp.int32))
    qkv = random_qkv(np.random.default_rng(0), 1, 4)
    with pytest.raises(ValueError, match="unknown attention impl 'flash'"):
        longformer_attention(qkv, qkv, masks, 4, impl="flash")
