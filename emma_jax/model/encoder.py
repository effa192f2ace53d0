"""The EMMA encoder: text embedding, the concatenated sequence, post-LN Longformer layers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn

from emma_jax.configs import EmmaConfig
from emma_jax.model.attention import EncoderMasks, encoder_masks, longformer_attention, resolve_impl
from emma_jax.model.layers import ExampleDropout, PositionTable, feed_forward, head_projection, layer_norm, output_projection
from emma_jax.model.runtime import Runtime

LOCAL_PROJECTIONS = ("query", "key", "value")
GLOBAL_PROJECTIONS = ("query_global", "key_global", "value_global")


class EncoderSelfAttention(nn.Module):
    """Longformer self-attention with separate projections for global (text) queries;
    `runtime.attention_impl` is resolved ("dense" or "banded")."""

    config: EmmaConfig
    runtime: Runtime
    text_length: int  # the last positions: the only ones that can be global

    @nn.compact
    def __call__(self, x: jax.Array, masks: EncoderMasks, attention_window: jax.Array) -> jax.Array:
        cfg = self.config
        kw = dict(std=cfg.init_std, runtime=self.runtime)
        project = lambda name, h: head_projection(cfg.encoder_attention_heads, cfg.encoder_head_dim, name=name, **kw)(h)
        scale = cfg.encoder_head_dim**-0.5

        def qkv(names, query_source):
            q, k, v = project(names[0], query_source), project(names[1], x), project(names[2], x)
            return q * scale, k, v  # the bias is added before scaling, as in the original

        out = longformer_attention(
            qkv(LOCAL_PROJECTIONS, x),
            qkv(GLOBAL_PROJECTIONS, x[:, -self.text_length :]),  # global tokens are text tokens
            masks,
            attention_window,
            impl=self.runtime.attention_impl,
            max_global_tokens=self.text_length,
        )
        return output_projection(cfg.d_model, name="output", **kw)(out)


class EncoderLayer(nn.Module):
    """x = LN(x + attn(x)); x = LN(x + ffn(x)) (post-LN, as LED)."""

    config: EmmaConfig
    runtime: Runtime  # attention_impl resolved
    deterministic: bool
    text_length: int
    static_window: int | None = None  # overrides the `attention_window` argument (banded needs it static)

    @nn.compact
    def __call__(self, x, masks, example_ids, attention_window):
        cfg = self.config
        dropout = lambda h: ExampleDropout(cfg.dropout)(h, example_ids, self.deterministic)
        window = attention_window if self.static_window is None else self.static_window
        attn = EncoderSelfAttention(cfg, self.runtime, text_length=self.text_length, name="self_attn")
        h = attn(x, masks, window)
        x = layer_norm(eps=cfg.layer_norm_eps, runtime=self.runtime, name="self_attn_layer_norm")(x + dropout(h))
        h = feed_forward(
            x,
            hidden_dim=cfg.encoder_ffn_dim,
            model_dim=cfg.d_model,
            std=cfg.init_std,
            activation_dropout=cfg.activation_dropout,
            example_ids=example_ids,
            deterministic=self.deterministic,
            runtime=self.runtime,
        )
        return layer_norm(eps=cfg.layer_norm_eps, runtime=self.runtime, name="final_layer_norm")(x + dropout(h))


class _ScanEncoderLayer(EncoderLayer):
    """EncoderLayer in nn.scan's (carry, per-layer input) -> (carry, output) form."""

    def __call__(self, x, attention_window, masks, example_ids):
        x = super().__call__(x, masks, example_ids, attention_window)
        return x, x


class Encoder(nn.Module):
    """Text embedding, [scene | objects | text] concatenation and the layer stack."""

    config: EmmaConfig
    runtime: Runtime

    @nn.compact
    def __call__(
        self,
        scene_embeds: jax.Array,
        object_embeds: jax.Array,
        text_token_embeds: jax.Array,
        attention_mask: jax.Array,
        global_attention_mask: jax.Array,
        example_ids: jax.Array,
        deterministic: bool,
        output_hidden_states: bool = False,
    ) -> tuple[jax.Array, jax.Array | None]:
        cfg, runtime = self.config, self.runtime
        dropout = lambda h: ExampleDropout(cfg.dropout)(h, example_ids, deterministic)
        layernorm_embedding = layer_norm(eps=cfg.layer_norm_eps, runtime=runtime, name="layernorm_embedding")

        text_length = text_token_embeds.shape[1]
        positions = PositionTable(
            cfg.max_encoder_position_embeddings, cfg.d_model, cfg.init_std, runtime, name="embed_text_positions"
        )(text_length)
        # Text goes through layernorm_embedding here and again on the whole sequence (ref. §3.2).
        text = dropout(layernorm_embedding(text_token_embeds + positions[None]))
        x = jnp.concatenate([scene_embeds, object_embeds, text], axis=1).astype(runtime.dtype)
        x = dropout(layernorm_embedding(x))

        masks = encoder_masks(attention_mask, global_attention_mask)
        impl = resolve_impl(runtime.attention_impl, x.shape[1], cfg.attention_window, scanned=runtime.scan_layers)
        layer_kw = dict(runtime=runtime.replace(attention_impl=impl), deterministic=deterministic, text_length=text_length)
        if runtime.scan_layers:
            layer_kw["static_window"] = self._static_scan_window(impl)
            layer_cls = nn.remat(_ScanEncoderLayer) if runtime.remat else _ScanEncoderLayer
            stack = nn.scan(
                layer_cls,
                variable_axes={"params": 0},
                split_rngs={"params": True, "dropout": True},
                in_axes=(0, nn.broadcast, nn.broadcast),
                length=cfg.encoder_layers,
                metadata_params={nn.PARTITION_NAME: "layers"},
            )(cfg, name="layers", **layer_kw)
            windows = jnp.asarray(cfg.attention_window, jnp.int32)
            last, per_layer = stack(x, windows, masks, example_ids)
            hidden = jnp.concatenate([x[None], per_layer]) if output_hidden_states else None
            return last, hidden

        layer_cls = nn.remat(EncoderLayer) if runtime.remat else EncoderLayer
        hidden = [x]
        for i, window in enumerate(cfg.attention_window):
            # The window as an attribute stays a Python int under nn.remat, which traces call arguments.
            x = layer_cls(cfg, name=f"layers_{i}", static_window=window, **layer_kw)(x, masks, example_ids, window)
            hidden.append(x)
        return x, (jnp.stack(hidden) if output_hidden_states else None)

    def _static_scan_window(self, impl: str) -> int | None:
        """Banded attention needs a static window; scanned layers then share one."""
        if impl == "dense":
            return None
        if len(set(self.config.attention_window)) != 1:
            raise ValueError(
                f"banded attention with scan_layers needs one attention window for all layers, "
                f"got {self.config.attention_window}; use scan_layers=False"
            )
        return self.config.attention_window[0]
