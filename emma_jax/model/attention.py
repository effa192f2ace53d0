"""Attention: the Longformer encoder attention as EMMA runs it, and plain decoder attention.

The encoder follows the dense formulation of reference §3.6/§3.7, which equals the original's
banded Longformer result: a non-global query attends (local q/k/v) to keys inside its window
that its mask allows and are not global, plus every global key at any distance; a global (text)
query attends with its own q/k/v projections. All of it sits behind `longformer_attention`, so
a banded O(S·window) implementation can replace the dense one and be tested against it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

MASK_VALUE = -1e9  # finite, so fully masked rows stay finite (exp underflows to exactly 0)


class EncoderMasks(NamedTuple):
    """Window-independent parts of the encoder masks, for a batch of sequences of length S."""

    local_keys: jax.Array  # (B, S, S) bool: keys a non-global query may see inside its window
    global_keys: jax.Array  # (B, S) bool: global tokens, visible to every non-global query
    global_query_keys: jax.Array  # (B, S, S) bool: keys a global query sees
    is_global: jax.Array  # (B, S) bool: queries that use the global projections
    zero_rows: jax.Array  # (B, S) bool: query rows whose output is set to 0 (2-D pads)


def encoder_masks(attention_mask: jax.Array, global_attention_mask: jax.Array) -> EncoderMasks:
    """Masks of reference §3.4 (2-D (B,S) mask) or §3.7 (3-D (B,S,S) temporal mask)."""
    is_global = global_attention_mask > 0
    if attention_mask.ndim == 2:
        real = attention_mask > 0
        allowed = jnp.broadcast_to(real[:, None, :], real.shape + real.shape[-1:])
        return EncoderMasks(
            local_keys=allowed & ~is_global[:, None, :],
            global_keys=is_global,
            global_query_keys=allowed,
            is_global=is_global,
            zero_rows=~real,
        )
    allowed = attention_mask > 0  # M[i, j]
    # A global query sees the keys every query may see (column count equals its maximum),
    # minus global keys that may not see themselves (reference §3.7).
    column_count = allowed.sum(axis=1)  # (B, S)
    visible_to_all = column_count == column_count.max(axis=-1, keepdims=True)
    self_visible = jnp.diagonal(allowed, axis1=1, axis2=2)
    keys = visible_to_all & ~(is_global & ~self_visible)
    return EncoderMasks(
        local_keys=allowed & ~is_global[:, None, :],
        global_keys=is_global,
        global_query_keys=jnp.broadcast_to(keys[:, None, :], allowed.shape),
        is_global=is_global,
        zero_rows=jnp.zeros_like(is_global),
    )


def window_band(length: int, attention_window: jax.Array | int) -> jax.Array:
    """(S, S) bool: |i - j| <= attention_window / 2 (the one-sided Longformer window)."""
    positions = jnp.arange(length)
    return jnp.abs(positions[:, None] - positions[None, :]) <= attention_window // 2


def dot_product_attention(query: jax.Array, key: jax.Array, value: jax.Array, allowed: jax.Array) -> jax.Array:
    """softmax(q·k masked) · v with the softmax in float32.

    query (B, Q, H, dh), already scaled; key/value (B, K, H, dh); allowed (B, Q, K) bool.
    """
    scores = jnp.einsum("bqhd,bkhd->bhqk", query, key, preferred_element_type=jnp.float32)
    scores = jnp.where(allowed[:, None, :, :], scores, MASK_VALUE)
    probs = jax.nn.softmax(scores, axis=-1).astype(value.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", probs, value)


def longformer_attention(
    local_qkv: tuple[jax.Array, jax.Array, jax.Array],
    global_qkv: tuple[jax.Array, jax.Array, jax.Array],
    masks: EncoderMasks,
    attention_window: jax.Array | int,
) -> jax.Array:
    """EMMA's encoder self-attention, dense formulation. Inputs (B, S, H, dh), q scaled."""
    length = local_qkv[0].shape[1]
    band = window_band(length, attention_window)
    local_allowed = (band[None] & masks.local_keys) | masks.global_keys[:, None, :]
    local = dot_product_attention(*local_qkv, local_allowed)
    global_ = dot_product_attention(*global_qkv, masks.global_query_keys)
    out = jnp.where(masks.is_global[:, :, None, None], global_, local)
    return jnp.where(masks.zero_rows[:, :, None, None], jnp.zeros_like(out), out)
