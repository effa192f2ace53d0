"""The EMMA (BART/LED) decoder: learned positions, causal self-attention, cross-attention.

With `decode=True` the decoder runs incrementally on a `cache` collection: each self-attention
keeps a key/value cache of `max_decode_length` positions, each cross-attention caches the
projected encoder states on its first call (both heads-first with batch and heads merged,
(B·H, length, dh), that axis first, or second under `scan_layers`; float32 in every compute
dtype), and the decoder keeps one `cache_index`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn

from emma_jax.configs import EmmaConfig
from emma_jax.model.attention import cached_attention, dot_product_attention
from emma_jax.model.layers import ExampleDropout, PositionTable, feed_forward, head_projection, layer_norm, output_projection
from emma_jax.model.runtime import Runtime

# The caches' dtype. XLA:CPU runs the one-query attention dots of a step in float32 whatever
# their operands, so a bfloat16 cache was converted to float32 at every step; float32 values
# hold the bfloat16 keys and values exactly, and the caches are small beside the weights.
CACHE_DTYPE = jnp.float32


class DecoderAttention(nn.Module):
    """Multi-head attention with q/k/v/out projections named as in BART."""

    config: EmmaConfig
    runtime: Runtime
    is_cross_attention: bool
    decode: bool = False
    max_decode_length: int | None = None

    @nn.compact
    def __call__(self, y: jax.Array, keys_from: jax.Array, allowed: jax.Array, cache_index: jax.Array | None) -> jax.Array:
        cfg = self.config
        kw = dict(std=cfg.init_std, runtime=self.runtime)
        heads, head_dim = cfg.decoder_attention_heads, cfg.decoder_head_dim
        # Cross-attention keys and values are projected once per call, not per step: float weights.
        per_call_kw = dict(kw, runtime=self.runtime.replace(weight_format="float")) if self.is_cross_attention else kw

        def project(name: str, h: jax.Array) -> jax.Array:
            return head_projection(heads, head_dim, name=name, **(kw if name == "q_proj" else per_call_kw))(h)

        query = project("q_proj", y) * head_dim**-0.5
        keys_from = keys_from if self.is_cross_attention else y
        if not self.decode:
            key, value = project("k_proj", keys_from), project("v_proj", keys_from)
            out = dot_product_attention(query, key, value, allowed)
        elif self.is_cross_attention:
            out = cached_attention(query, *self._cached_cross_key_value(project, keys_from), allowed)
        else:
            key, value = self._append_to_cache(project("k_proj", y), project("v_proj", y), cache_index)
            out = cached_attention(query, key, value, allowed)
        return output_projection(cfg.d_model, name="out_proj", **kw)(out)

    def _cached_cross_key_value(self, project, encoder_states):
        """Encoder keys/values, projected on the first decoding call and cached (B·H, S, dh)."""
        if not self.has_variable("cache", "cross_key"):
            self.put_variable("cache", "cross_key", _cache_layout(project("k_proj", encoder_states)))
            self.put_variable("cache", "cross_value", _cache_layout(project("v_proj", encoder_states)))
        return self.get_variable("cache", "cross_key"), self.get_variable("cache", "cross_value")

    def _append_to_cache(self, key, value, cache_index):
        """Write this call's keys/values at `cache_index` of the (B·H, max_len, dh) cache."""
        batch, _, heads, head_dim = key.shape
        shape = (batch * heads, self.max_decode_length, head_dim)
        cached_key = self.variable("cache", "cached_key", jnp.zeros, shape, CACHE_DTYPE)
        cached_value = self.variable("cache", "cached_value", jnp.zeros, shape, CACHE_DTYPE)
        start = (0, cache_index, 0)
        cached_key.value = jax.lax.dynamic_update_slice(cached_key.value, _cache_layout(key), start)
        cached_value.value = jax.lax.dynamic_update_slice(cached_value.value, _cache_layout(value), start)
        return cached_key.value, cached_value.value


def _cache_layout(x: jax.Array) -> jax.Array:
    """(B, L, H, dh) projections -> the cache's (B·H, L, dh) in CACHE_DTYPE."""
    batch, length, heads, head_dim = x.shape
    return jnp.swapaxes(x, 1, 2).reshape(batch * heads, length, head_dim).astype(CACHE_DTYPE)


class DecoderLayer(nn.Module):
    """y = LN(y + self_attn); y = LN(y + cross_attn); y = LN(y + ffn) (post-LN)."""

    config: EmmaConfig
    runtime: Runtime
    deterministic: bool
    decode: bool = False
    max_decode_length: int | None = None

    @nn.compact
    def __call__(self, y, encoder_states, self_allowed, cross_allowed, example_ids, cache_index):
        cfg = self.config
        attn_kw = dict(runtime=self.runtime, decode=self.decode, max_decode_length=self.max_decode_length)
        dropout = lambda h: ExampleDropout(cfg.dropout)(h, example_ids, self.deterministic)
        norm = lambda name, h: layer_norm(eps=cfg.layer_norm_eps, runtime=self.runtime, name=name)(h)

        h = DecoderAttention(cfg, is_cross_attention=False, name="self_attn", **attn_kw)(y, y, self_allowed, cache_index)
        y = norm("self_attn_layer_norm", y + dropout(h))
        h = DecoderAttention(cfg, is_cross_attention=True, name="encoder_attn", **attn_kw)(
            y, encoder_states, cross_allowed, cache_index
        )
        y = norm("encoder_attn_layer_norm", y + dropout(h))
        h = feed_forward(
            y,
            hidden_dim=cfg.decoder_ffn_dim,
            model_dim=cfg.d_model,
            std=cfg.init_std,
            activation_dropout=cfg.activation_dropout,
            example_ids=example_ids,
            deterministic=self.deterministic,
            runtime=self.runtime,
        )
        return norm("final_layer_norm", y + dropout(h))


class _ScanDecoderLayer(DecoderLayer):
    """DecoderLayer in nn.scan's (carry, ...) -> (carry, output) form."""

    def __call__(self, y, *args):
        y = super().__call__(y, *args)
        return y, y


def _self_attention_allowed(decoder_attention_mask, batch: int, length: int) -> jax.Array:
    """Causal mask, plus the key padding mask when the step has more than one token (ref. §3.8)."""
    causal = jnp.tril(jnp.ones((length, length), bool))[None]
    if decoder_attention_mask is None or length == 1:
        return jnp.broadcast_to(causal, (batch, length, length))
    return causal & (decoder_attention_mask > 0)[:, None, :]


def _cross_attention_allowed(mask: jax.Array, length: int, cache_index: jax.Array | None) -> jax.Array:
    """(B, T, S) bool from a 2-D (B, S) or 3-D (B, T_total, S) decoder-encoder mask."""
    if mask.ndim == 2:
        return jnp.broadcast_to((mask > 0)[:, None, :], (mask.shape[0], length, mask.shape[1]))
    if cache_index is not None:  # decoding: the rows of the positions being decoded
        mask = jax.lax.dynamic_slice_in_dim(mask, cache_index, length, axis=1)
    return mask > 0


class Decoder(nn.Module):
    """Token + position embedding, layernorm_embedding, then the layer stack."""

    config: EmmaConfig
    runtime: Runtime

    @nn.compact
    def __call__(
        self,
        token_embeds: jax.Array,
        encoder_states: jax.Array,
        cross_attention_mask: jax.Array,
        decoder_attention_mask: jax.Array | None,
        example_ids: jax.Array,
        deterministic: bool,
        decode: bool = False,
        max_decode_length: int | None = None,
        output_hidden_states: bool = False,
    ) -> tuple[jax.Array, jax.Array | None]:
        cfg, runtime = self.config, self.runtime
        batch, length = token_embeds.shape[:2]

        if decode:
            index = self.variable("cache", "cache_index", lambda: jnp.zeros((), jnp.int32))
            cache_index = index.value
            index.value = cache_index + length
            positions = cache_index + jnp.arange(length)
            self_allowed = jnp.arange(max_decode_length)[None, :] <= positions[:, None]
            self_allowed = jnp.broadcast_to(self_allowed[None], (batch, length, max_decode_length))
        else:
            cache_index = None
            self_allowed = _self_attention_allowed(decoder_attention_mask, batch, length)
        cross_allowed = _cross_attention_allowed(cross_attention_mask, length, cache_index)

        position_embeds = PositionTable(
            cfg.max_decoder_position_embeddings, cfg.d_model, cfg.init_std, runtime, name="embed_positions"
        )(length, 0 if cache_index is None else cache_index, decode=decode)
        y = layer_norm(eps=cfg.layer_norm_eps, runtime=runtime, name="layernorm_embedding")(token_embeds + position_embeds[None])
        y = ExampleDropout(cfg.dropout)(y, example_ids, deterministic)

        layer_kw = dict(runtime=runtime, deterministic=deterministic, decode=decode, max_decode_length=max_decode_length)
        args = (encoder_states, self_allowed, cross_allowed, example_ids, cache_index)
        if runtime.scan_layers:
            layer_cls = nn.remat(_ScanDecoderLayer) if runtime.remat else _ScanDecoderLayer
            stack = nn.scan(
                layer_cls,
                variable_axes={"params": 0, "cache": 0},
                split_rngs={"params": True, "dropout": True},
                in_axes=(nn.broadcast,) * len(args),
                length=cfg.decoder_layers,
                metadata_params={nn.PARTITION_NAME: "layers"},
            )(cfg, name="layers", **layer_kw)
            last, per_layer = stack(y, *args)
            return last, (jnp.concatenate([y[None], per_layer]) if output_hidden_states else None)

        layer_cls = nn.remat(DecoderLayer) if runtime.remat else DecoderLayer
        hidden = [y]
        for j in range(cfg.decoder_layers):
            y = layer_cls(cfg, name=f"layers_{j}", **layer_kw)(y, *args)
            hidden.append(y)
        return y, (jnp.stack(hidden) if output_hidden_states else None)
