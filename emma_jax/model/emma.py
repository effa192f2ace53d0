"""The EMMA encoder-decoder as one pure Flax module.

Scene tokens:  LN_scene(W_s·cnn + E[frame] + Proj(coords)); object tokens:
LN_obj(W_o·region + E[vis] + E[frame] + Proj(coords)); text: E[token] + learned positions. One
word-embedding table serves the encoder, the decoder, both sentinel lookups and the LM head,
and `final_logits_bias` (zeros in the original, never trained) is added to the logits.
"""

from __future__ import annotations

import flax
import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from emma_jax import vocabulary
from emma_jax.configs import EmmaConfig
from emma_jax.model.decoder import Decoder
from emma_jax.model.encoder import Encoder
from emma_jax.model.layers import (
    EMBED,
    VOCAB,
    ExampleDropout,
    dense,
    layer_norm,
    matmul_f32,
    matmul_int8,
    ones_init,
    read_rows_bitwise,
    zeros_init,
)
from emma_jax.model.runtime import Runtime


@flax.struct.dataclass
class EmmaOutput:
    logits: jax.Array  # (B, T, vocab_size) float32
    encoder_last_hidden_state: jax.Array  # (B, S, D)
    encoder_hidden_states: jax.Array | None = None  # (encoder_layers + 1, B, S, D)
    decoder_hidden_states: jax.Array | None = None  # (decoder_layers + 1, B, T, D)


def padded_vocab_size(vocab_size: int, multiple: int) -> int:
    """The vocabulary rounded up to a multiple, so a sharded vocab axis divides evenly."""
    return -(-vocab_size // multiple) * multiple


def _word_embedding_init(std: float, pad_id: int):
    """N(0, std) with the pad row zero, as the original's `_init_weights`."""

    def init(key, shape, dtype=jnp.float32):
        table = jax.random.normal(key, shape, dtype) * std
        return table.at[pad_id].set(0)

    return nn.with_logical_partitioning(init, (VOCAB, EMBED))


class VisualEmbedding(nn.Module):
    """LN(Linear(features) + added embeddings), then dropout: a scene or object token."""

    config: EmmaConfig
    runtime: Runtime
    features_axis: str

    @nn.compact
    def __call__(self, features, added_embeds, example_ids, deterministic):
        cfg = self.config
        project = dense(cfg.d_model, self.features_axis, EMBED, std=cfg.init_std, runtime=self.runtime, name="obj_embedding")
        x = project(features)
        x = layer_norm(eps=cfg.layer_norm_eps, runtime=self.runtime, name="layer_norm")(x + added_embeds)
        return ExampleDropout(cfg.dropout)(x, example_ids, deterministic)


class Emma(nn.Module):
    """EMMA: `apply(variables, **inputs)`; `encode` and `decode` are usable as apply methods.

    `config` is the architecture, `runtime` how it computes (dtypes, scan, remat, attention
    implementation, kernel layout), and `vocab_pad_multiple` rounds the vocabulary rows up.
    """

    config: EmmaConfig
    runtime: Runtime = Runtime()
    vocab_pad_multiple: int = 1

    def setup(self):
        cfg, runtime = self.config, self.runtime
        vocab = padded_vocab_size(cfg.vocab_size, self.vocab_pad_multiple)
        if runtime.weight_format == "int8":
            self.word_embeddings = nn.Embed(vocab, cfg.d_model, embedding_init=zeros_init((VOCAB, EMBED)), param_dtype=jnp.int8)
            self.word_embeddings_scale = self.param("word_embeddings_scale", ones_init((VOCAB,)), (vocab,), jnp.float32)
        else:
            self.word_embeddings = nn.Embed(
                vocab, cfg.d_model, embedding_init=_word_embedding_init(cfg.init_std, cfg.pad_token_id),
                dtype=runtime.dtype, param_dtype=runtime.param_dtype,
            )  # fmt: skip
        self.final_logits_bias = self.param("final_logits_bias", zeros_init((VOCAB,)), (vocab,), runtime.param_dtype)
        encoder_runtime = runtime.replace(weight_format="float")  # int8 is for the weights each decoding step reads
        self.image_position_projection = dense(cfg.d_model, "coords", EMBED, std=cfg.init_std, runtime=encoder_runtime)
        self.scene_embeddings = VisualEmbedding(cfg, encoder_runtime, "scene_features")
        self.object_embeddings = VisualEmbedding(cfg, encoder_runtime, "object_features")
        self.encoder = Encoder(cfg, encoder_runtime)
        self.decoder = Decoder(cfg, runtime)

    def encode(
        self,
        *,
        scene_features,
        scene_coordinates,
        scene_frame_tokens,
        object_features,
        object_coordinates,
        object_frame_tokens,
        visual_token_ids,
        language_token_ids,
        attention_mask,
        global_attention_mask,
        example_ids=None,
        deterministic: bool = True,
        output_hidden_states: bool = False,
    ) -> tuple[jax.Array, jax.Array | None]:
        """Encoder inputs -> (encoder states (B, S, D), per-layer states or None)."""
        example_ids = _default_example_ids(example_ids, scene_features.shape[0])
        embed = self._token_embeddings
        project = self.image_position_projection
        scene = self.scene_embeddings(
            scene_features.astype(self.runtime.dtype),
            embed(scene_frame_tokens) + project(scene_coordinates.astype(self.runtime.dtype)),
            example_ids,
            deterministic,
        )
        objects = self.object_embeddings(
            object_features.astype(self.runtime.dtype),
            embed(visual_token_ids) + embed(object_frame_tokens) + project(object_coordinates.astype(self.runtime.dtype)),
            example_ids,
            deterministic,
        )
        return self.encoder(
            scene,
            objects,
            embed(language_token_ids),
            attention_mask,
            global_attention_mask,
            example_ids,
            deterministic,
            output_hidden_states,
        )

    def decode(
        self,
        decoder_input_ids,
        encoder_hidden_states,
        encoder_attention_mask,
        decoder_attention_mask=None,
        decoder_encoder_attention_mask=None,
        example_ids=None,
        deterministic: bool = True,
        decode: bool = False,
        max_decode_length: int | None = None,
        output_hidden_states: bool = False,
    ) -> tuple[jax.Array, jax.Array | None]:
        """Decoder inputs + encoder states -> (logits (B, T, V) float32, per-layer states or None).

        The cross-attention mask is `decoder_encoder_attention_mask` (2-D or 3-D) when given,
        else the encoder's 2-D `encoder_attention_mask`, as in the original.
        """
        if decode and max_decode_length is None:
            raise ValueError("decode=True needs max_decode_length (the size of the key/value cache)")
        cross_mask = encoder_attention_mask if decoder_encoder_attention_mask is None else decoder_encoder_attention_mask
        if cross_mask.ndim == 3 and decoder_encoder_attention_mask is None:
            raise ValueError("a 3-D encoder attention_mask needs a decoder_encoder_attention_mask (B, T, S)")
        example_ids = _default_example_ids(example_ids, decoder_input_ids.shape[0])
        hidden, per_layer = self.decoder(
            self._token_embeddings(decoder_input_ids, decode),
            encoder_hidden_states,
            cross_mask,
            decoder_attention_mask,
            example_ids,
            deterministic,
            decode=decode,
            max_decode_length=max_decode_length,
            output_hidden_states=output_hidden_states,
        )
        return self.lm_logits(hidden), per_layer

    def _token_embeddings(self, ids: jax.Array, decode: bool = False) -> jax.Array:
        """Rows of the word embeddings, gathered in the table's dtype, then cast to the compute dtype.

        Casting after the gather keeps the backward's scatter-adds in the table's dtype, where XLA
        merges the five lookups (four in the encoder, one in the decoder) into one scatter onto the
        LM head's gradient. Cast first (as `nn.Embed` does), each lookup scatters into a zeroed
        bfloat16 table of its own, five live at once. `decode` reads the rows bitwise. An int8
        table's rows are scaled by their float32 scales.
        """
        table = self.word_embeddings.embedding
        take = lambda t: jnp.take(t, ids, axis=0)
        if self.runtime.weight_format == "int8":
            return (take(table).astype(jnp.float32) * take(self.word_embeddings_scale)[..., None]).astype(self.runtime.dtype)
        return (read_rows_bitwise(table, take) if decode else take(table)).astype(self.runtime.dtype)

    def lm_logits(self, hidden: jax.Array) -> jax.Array:
        """hidden · E^T + final_logits_bias in float32, vocabulary padding removed."""
        rows = hidden.reshape(-1, hidden.shape[-1]).astype(self.runtime.dtype)
        table = self.word_embeddings.embedding
        if self.runtime.weight_format == "int8":
            flat = matmul_int8(rows, table, self.word_embeddings_scale)
        else:
            flat = matmul_f32(rows, table.astype(self.runtime.dtype), transposed=True)
        logits = flat.reshape(hidden.shape[:-1] + (-1,)) + self.final_logits_bias.astype(jnp.float32)
        return logits[..., : self.config.vocab_size]

    def __call__(
        self,
        *,
        scene_features,
        scene_coordinates,
        scene_frame_tokens,
        object_features,
        object_coordinates,
        object_frame_tokens,
        visual_token_ids,
        language_token_ids,
        attention_mask,
        global_attention_mask,
        decoder_input_ids,
        decoder_attention_mask=None,
        decoder_encoder_attention_mask=None,
        example_ids=None,
        deterministic: bool = True,
        output_hidden_states: bool = False,
    ) -> EmmaOutput:
        encoder_states, encoder_hidden = self.encode(
            scene_features=scene_features,
            scene_coordinates=scene_coordinates,
            scene_frame_tokens=scene_frame_tokens,
            object_features=object_features,
            object_coordinates=object_coordinates,
            object_frame_tokens=object_frame_tokens,
            visual_token_ids=visual_token_ids,
            language_token_ids=language_token_ids,
            attention_mask=attention_mask,
            global_attention_mask=global_attention_mask,
            example_ids=example_ids,
            deterministic=deterministic,
            output_hidden_states=output_hidden_states,
        )
        logits, decoder_hidden = self.decode(
            decoder_input_ids,
            encoder_states,
            attention_mask,
            decoder_attention_mask=decoder_attention_mask,
            decoder_encoder_attention_mask=decoder_encoder_attention_mask,
            example_ids=example_ids,
            deterministic=deterministic,
            output_hidden_states=output_hidden_states,
        )
        return EmmaOutput(logits, encoder_states, encoder_hidden, decoder_hidden)


def _default_example_ids(example_ids, batch_size: int) -> jax.Array:
    return jnp.arange(batch_size, dtype=jnp.int32) if example_ids is None else example_ids


def dummy_inputs(
    config: EmmaConfig,
    *,
    batch_size: int = 1,
    num_frames: int = 1,
    num_objects: int = 1,
    text_length: int = 1,
    target_length: int = 1,
) -> dict[str, np.ndarray]:
    """All-real inputs of the given sizes, for `init` and shape-only uses."""
    b, f, n, l, t = batch_size, num_frames, num_objects, text_length, target_length
    frame = np.full((b, f), vocabulary.frame_token_id(1), np.int32)
    return dict(
        scene_features=np.zeros((b, f, config.scene_features_dim), np.float32),
        scene_coordinates=np.zeros((b, f, config.image_coordinates_dim), np.float32),
        scene_frame_tokens=frame,
        object_features=np.zeros((b, n, config.object_features_dim), np.float32),
        object_coordinates=np.zeros((b, n, config.image_coordinates_dim), np.float32),
        object_frame_tokens=np.full((b, n), vocabulary.frame_token_id(1), np.int32),
        visual_token_ids=np.full((b, n), vocabulary.vis_token_id(1), np.int32),
        language_token_ids=np.full((b, l), vocabulary.BOS_ID, np.int32),
        attention_mask=np.ones((b, f + n + l), np.int32),
        global_attention_mask=np.concatenate([np.zeros((b, f + n), np.int32), np.ones((b, l), np.int32)], axis=1),
        decoder_input_ids=np.full((b, t), config.decoder_start_token_id, np.int32),
        decoder_attention_mask=np.ones((b, t), np.int32),
    )


def init_variables(model: Emma, rng: jax.Array, **sizes) -> dict:
    """Boxed (logically partitioned) variables of `model`, from `dummy_inputs`."""
    return model.init(rng, **dummy_inputs(model.config, **sizes))
