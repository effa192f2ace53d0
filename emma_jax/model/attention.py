"""Attention: the Longformer encoder attention as EMMA runs it, and plain decoder attention.

The encoder follows the dense formulation of reference §3.6/§3.7, which equals the original's
banded Longformer result: a non-global query attends (local q/k/v) to keys inside its window
that its mask allows and are not global, plus every global key at any distance; a global (text)
query attends with its own q/k/v projections. `longformer_attention` is the one entry point;
`impl="dense"` scores every pair (O(S²)), `impl="banded"` only the window and the global
columns (O(S·(window + G))), with the same result; `"auto"` (`resolve_impl`) picks one by the
encoder length.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

MASK_VALUE = -1e9  # finite, so fully masked rows stay finite (exp underflows to exactly 0)
ATTENTION_IMPLS = ("dense", "banded")
ATTENTION_CHOICES = ATTENTION_IMPLS + ("auto",)
# "auto" runs banded from this encoder length on: the train-step crossover `launch/benchmark.py
# --attention_impls=dense,banded --frames=...` measured (docs/benchmarks.md): dense was 8% faster
# at 336 tokens, banded 7% faster at 632 and 1.4x at 1224.
BANDED_FROM_LENGTH = 512


def resolve_impl(impl: str, length: int, windows: tuple[int, ...], *, scanned: bool) -> str:
    """The implementation to run for an encoder sequence of `length` tokens: `impl` itself unless
    it is "auto", which picks banded from BANDED_FROM_LENGTH tokens on (and, for scanned layers,
    only when they share one window, which banded needs static)."""
    if impl not in ATTENTION_CHOICES:
        raise ValueError(f"unknown attention impl {impl!r}; expected one of {ATTENTION_CHOICES}")
    if impl != "auto":
        return impl
    return "banded" if length >= BANDED_FROM_LENGTH and not (scanned and len(set(windows)) > 1) else "dense"


class EncoderMasks(NamedTuple):
    """Window-independent parts of the encoder masks for sequences of length S.

    `local_keys` is (B, 1, S) for 2-D masks (the same for every query) and (B, S, S) for 3-D.
    """

    local_keys: jax.Array  # keys a non-global query may see inside its window (never global)
    global_keys: jax.Array  # (B, S) global tokens, visible to every non-global query
    global_query_keys: jax.Array  # (B, S) keys every global query sees
    is_global: jax.Array  # (B, S) queries that use the global projections
    zero_rows: jax.Array  # (B, S) query rows whose output is set to 0 (2-D pads)


def encoder_masks(attention_mask: jax.Array, global_attention_mask: jax.Array) -> EncoderMasks:
    """Masks of reference §3.4 (2-D (B,S) mask) or §3.7 (3-D (B,S,S) temporal mask)."""
    is_global = global_attention_mask > 0
    if attention_mask.ndim == 2:
        real = attention_mask > 0
        return EncoderMasks(
            local_keys=(real & ~is_global)[:, None, :],
            global_keys=is_global,
            global_query_keys=real,
            is_global=is_global,
            zero_rows=~real,
        )
    allowed = attention_mask > 0  # M[i, j]
    # A global query sees the keys every query may see (column count equals its maximum),
    # minus global keys that may not see themselves (reference §3.7).
    column_count = allowed.sum(axis=1)  # (B, S)
    visible_to_all = column_count == column_count.max(axis=-1, keepdims=True)
    self_visible = jnp.diagonal(allowed, axis1=1, axis2=2)
    return EncoderMasks(
        local_keys=allowed & ~is_global[:, None, :],
        global_keys=is_global,
        global_query_keys=visible_to_all & ~(is_global & ~self_visible),
        is_global=is_global,
        zero_rows=jnp.zeros_like(is_global),
    )


def window_band(query_positions: jax.Array, key_positions: jax.Array, attention_window) -> jax.Array:
    """|i - j| <= attention_window / 2 (the one-sided Longformer window)."""
    return jnp.abs(query_positions[..., :, None] - key_positions[..., None, :]) <= attention_window // 2


def _masked_softmax(scores: jax.Array, allowed: jax.Array) -> jax.Array:
    return jax.nn.softmax(jnp.where(allowed, scores, MASK_VALUE), axis=-1)


def _swap_heads(x: jax.Array) -> jax.Array:
    """(B, L, H, dh) <-> (B, H, L, dh)."""
    return jnp.swapaxes(x, 1, 2)


def _attention(query: jax.Array, key: jax.Array, value: jax.Array, allowed: jax.Array) -> jax.Array:
    """softmax(q·k masked) · v with the softmax in float32, over any leading (batch) axes.

    query (..., Q, dh), already scaled; key/value (..., K, dh); allowed broadcastable to
    (..., Q, K). Returns (..., Q, dh). The probabilities and the output are rounded to the
    query's dtype (the compute dtype; a decoding cache may hold float32).
    """
    scores = jnp.einsum("...qd,...kd->...qk", query, key, preferred_element_type=jnp.float32)
    probs = _masked_softmax(scores, allowed).astype(query.dtype)
    return jnp.einsum("...qk,...kd->...qd", probs, value, preferred_element_type=jnp.float32).astype(query.dtype)


def heads_first_attention(query: jax.Array, key: jax.Array, value: jax.Array, allowed: jax.Array) -> jax.Array:
    """`_attention` on heads-first arrays: query (B, H, Q, dh), key/value (B, H, K, dh), allowed
    broadcastable to (B, Q, K). Returns (B, H, Q, dh)."""
    return _attention(query, key, value, allowed[:, None])


def dot_product_attention(query: jax.Array, key: jax.Array, value: jax.Array, allowed: jax.Array) -> jax.Array:
    """`heads_first_attention` on (B, L, H, dh) arrays, output (B, Q, H, dh).

    The explicit transposes are deliberate: given the (B, L, H, dh) einsums directly, XLA:CPU
    picks layouts that make the attention 2.6× slower (docs/benchmarks.md).
    """
    return _swap_heads(heads_first_attention(*map(_swap_heads, (query, key, value)), allowed))


def cached_attention(query: jax.Array, key: jax.Array, value: jax.Array, allowed: jax.Array) -> jax.Array:
    """`dot_product_attention` over a decoding cache with batch and heads merged: key/value (B·H, K, dh).

    Heads-first, each step reads the cache without transposing it; with the two axes merged the
    attention dots take the cache as it is stored. Read through a (B, H, …) view instead, the
    cache that a step has just written was written twice, by two fusions, and the decoding loop
    copied each self-attention cache four times a step to give both their own buffer.
    """
    batch, length, heads, head_dim = query.shape
    merged = lambda x: x.reshape((batch * heads,) + x.shape[2:])  # noqa: E731
    allowed = jnp.broadcast_to(allowed[:, None], (batch, heads) + allowed.shape[1:])
    out = _attention(merged(_swap_heads(query)), key, value, merged(allowed))
    return _swap_heads(out.reshape(batch, heads, length, head_dim))


def longformer_attention(
    local_qkv: tuple[jax.Array, jax.Array, jax.Array],
    global_qkv: tuple[jax.Array, jax.Array, jax.Array],
    masks: EncoderMasks,
    attention_window,
    *,
    impl: str = "dense",
    max_global_tokens: int | None = None,
) -> jax.Array:
    """EMMA's encoder self-attention. Inputs (B, S, H, dh) with q scaled; output (B, S, H, dh).

    The global query may cover only the last T <= S positions, (B, T, H, dh): global tokens are
    text tokens, which come last, so the encoder projects global queries for the text alone.
    Every global token must lie among those T positions. `impl="banded"` needs a static
    `attention_window` and `max_global_tokens` >= the number of global tokens in any row.
    """
    if impl == "dense":
        out = _dense_longformer(local_qkv, global_qkv, masks, attention_window)
    elif impl == "banded":
        if max_global_tokens is None:
            raise ValueError("banded attention needs max_global_tokens (an upper bound on global tokens per row)")
        out = _banded_longformer(local_qkv, global_qkv, masks, int(attention_window), max_global_tokens)
    else:
        raise ValueError(f"unknown attention impl {impl!r}; expected one of {ATTENTION_IMPLS}")
    return jnp.where(masks.zero_rows[:, :, None, None], jnp.zeros_like(out), out)


def _global_query_start(local_qkv, global_qkv) -> int:
    """The first position the global queries cover."""
    return local_qkv[0].shape[1] - global_qkv[0].shape[1]


def _dense_longformer(local_qkv, global_qkv, masks, attention_window):
    start = _global_query_start(local_qkv, global_qkv)
    positions = jnp.arange(local_qkv[0].shape[1])
    band = window_band(positions, positions, attention_window)
    local_allowed = (band[None] & masks.local_keys) | masks.global_keys[:, None, :]
    local = dot_product_attention(*local_qkv, local_allowed)
    global_ = dot_product_attention(*global_qkv, masks.global_query_keys[:, None, :])
    tail = jnp.where(masks.is_global[:, start:, None, None], global_, local[:, start:])
    return jnp.concatenate([local[:, :start], tail], axis=1)


def _blocks_with_neighbours(x: jax.Array, block: int, num_blocks: int) -> jax.Array:
    """(B, S', ...) -> (B, nb, 3·block, ...): each block with the blocks before and after it."""
    pad = [(0, 0), (block, block)] + [(0, 0)] * (x.ndim - 2)
    padded = jnp.pad(x, pad)
    shifted = [padded[:, k * block : (k + num_blocks) * block] for k in range(3)]
    shifted = [s.reshape((s.shape[0], num_blocks, block) + s.shape[2:]) for s in shifted]
    return jnp.concatenate(shifted, axis=2)


def _banded_local_keys(local_keys: jax.Array, length: int, block: int, num_blocks: int) -> jax.Array:
    """The window part of `local_keys`, laid out as (B, nb, block, 3·block)."""
    padded_length = num_blocks * block
    if local_keys.shape[1] == 1:  # 2-D masks: one key vector for every query
        keys = jnp.pad(local_keys[:, 0], [(0, 0), (0, padded_length - length)])
        return _blocks_with_neighbours(keys, block, num_blocks)[:, :, None, :]
    rows = jnp.pad(local_keys, [(0, 0), (0, padded_length - length), (block, padded_length - length + block)])
    rows = rows.reshape(rows.shape[0], num_blocks, block, rows.shape[-1])
    columns = jnp.arange(num_blocks)[:, None] * block + jnp.arange(3 * block)[None]  # padded key index
    return jnp.take_along_axis(rows, columns[None, :, None, :], axis=-1)


def _global_slots(is_global: jax.Array, max_global_tokens: int) -> tuple[jax.Array, jax.Array]:
    """Positions of each row's global tokens, in order, padded to max_global_tokens."""
    order = jnp.argsort(~is_global, axis=-1, stable=True)[:, :max_global_tokens]
    return order, jnp.take_along_axis(is_global, order, axis=-1)


def _banded_longformer(local_qkv, global_qkv, masks, attention_window: int, max_global_tokens: int):
    query, key, value = local_qkv
    batch, length, heads, head_dim = query.shape
    block = max(attention_window // 2, 1)
    num_blocks = -(-length // block)
    pad = [(0, 0), (0, num_blocks * block - length), (0, 0), (0, 0)]
    query_blocks = jnp.pad(query, pad).reshape(batch, num_blocks, block, heads, head_dim)
    key_band = _blocks_with_neighbours(jnp.pad(key, pad), block, num_blocks)
    value_band = _blocks_with_neighbours(jnp.pad(value, pad), block, num_blocks)

    query_positions = jnp.arange(num_blocks)[:, None] * block + jnp.arange(block)[None]
    key_positions = query_positions[:, :1] - block + jnp.arange(3 * block)[None]
    in_range = (key_positions >= 0) & (key_positions < length)
    band = window_band(query_positions, key_positions, attention_window) & in_range[:, None, :]
    band_allowed = band[None] & _banded_local_keys(masks.local_keys, length, block, num_blocks)

    slots, slot_valid = _global_slots(masks.global_keys, max_global_tokens)
    take = lambda x: jnp.take_along_axis(x, slots[:, :, None, None], axis=1)
    global_key, global_value = take(key), take(value)  # global columns use the LOCAL key/value

    band_scores = jnp.einsum("bnqhd,bnkhd->bhnqk", query_blocks, key_band, preferred_element_type=jnp.float32)
    column_scores = jnp.einsum("bnqhd,bghd->bhnqg", query_blocks, global_key, preferred_element_type=jnp.float32)
    scores = jnp.concatenate([column_scores, band_scores], axis=-1)
    allowed = jnp.concatenate(
        [
            jnp.broadcast_to(slot_valid[:, None, None, :], (batch, num_blocks, block, max_global_tokens)),
            jnp.broadcast_to(band_allowed, (batch, num_blocks, block, 3 * block)),
        ],
        axis=-1,
    )
    probs = _masked_softmax(scores, allowed[:, None]).astype(value.dtype)
    local = jnp.einsum("bhnqg,bghd->bnqhd", probs[..., :max_global_tokens], global_value, preferred_element_type=jnp.float32)
    local = local + jnp.einsum("bhnqk,bnkhd->bnqhd", probs[..., max_global_tokens:], value_band, preferred_element_type=jnp.float32)
    local = local.astype(value.dtype)
    local = local.reshape(batch, num_blocks * block, heads, head_dim)[:, :length]

    start = _global_query_start(local_qkv, global_qkv)
    query_rows = jnp.clip(slots - start, 0, global_qkv[0].shape[1] - 1)  # unused slots: any row
    global_query = jnp.take_along_axis(global_qkv[0], query_rows[:, :, None, None], axis=1)
    global_out = dot_product_attention(global_query, *global_qkv[1:], masks.global_query_keys[:, None, :])
    rows = jnp.where(slot_valid, slots, length)  # unused slots scatter out of range and are dropped
    scattered = jnp.zeros_like(local).at[jnp.arange(batch)[:, None], rows].set(global_out, mode="drop")
    return jnp.where(masks.is_global[:, :, None, None], scattered, local)
