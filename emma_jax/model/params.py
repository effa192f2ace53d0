"""The parameter tree of `Emma` in one place: its paths and shapes, its layouts, and the moves
between them (as big_vision keeps `load()` and scan/unscan beside each model).

- `flatten` / `unflatten`: nested dicts <-> {"a/b/c": leaf}.
- `stack_layers` / `unstack_layers`: a scanned `layers` stack <-> `layers_{i}` subtrees.
- `strip_vocabulary_padding`: the word embedding and `final_logits_bias` cut to `vocab_size` rows.
- `expected_shapes` / `check_params`: what `Emma(config)` initialises, and a refusal naming each
  parameter that differs.
- `with_kernel_layout`: kernels moved between "in_out" and torch's "out_in" by logical axis name.
- `quantize_weights`: the decoding step's matrices rounded to int8, a float32 scale per row.
- `resize_vocabulary`: rows moved between vocabulary variants by token, as the original's
  `resize_token_embeddings` does for base -> variant.

Reading the original's files stays in `emma_jax.convert`; training, evaluation, conversion and the
agent all move parameter trees with these functions.
"""

from __future__ import annotations

import functools
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen import meta

from emma_jax import vocabulary
from emma_jax.configs import EmmaConfig
from emma_jax.model.emma import Emma, init_variables, padded_vocab_size

LAYER_STACKS = ("encoder", "decoder")
WORD_EMBEDDINGS = ("word_embeddings", "embedding")
FINAL_LOGITS_BIAS = "final_logits_bias"


# --- paths ----------------------------------------------------------------------------------


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> {'a/b/c': leaf}."""
    flat: dict[str, Any] = {}
    for name, value in tree.items():
        path = f"{prefix}{name}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, path + "/"))
        else:
            flat[path] = value
    return flat


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    """{'a/b/c': leaf} -> nested dicts."""
    tree: dict[str, Any] = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split("/")
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return tree


# --- layouts --------------------------------------------------------------------------------


def stack_layers(params: Mapping[str, Any]) -> dict[str, Any]:
    """`layers_{i}` subtrees of the encoder and decoder as one stacked `layers` (the scanned layout)."""
    out = dict(params)
    for stack in LAYER_STACKS:
        group = dict(out[stack])
        names = sorted((k for k in group if k.startswith("layers_")), key=lambda k: int(k.split("_")[1]))
        if names:
            group["layers"] = jax.tree.map(lambda *xs: np.stack(xs), *[group.pop(k) for k in names])
        out[stack] = group
    return out


def unstack_layers(params: Mapping[str, Any]) -> dict[str, Any]:
    """Scanned `encoder/layers` and `decoder/layers` stacks as `layers_{i}` subtrees."""
    out = dict(params)
    for stack in LAYER_STACKS:
        group = dict(out[stack])
        if "layers" not in group:
            continue
        layers = group.pop("layers")
        count = jax.tree.leaves(layers)[0].shape[0]
        for i in range(count):
            group[f"layers_{i}"] = jax.tree.map(lambda x, i=i: x[i], layers)
        out[stack] = group
    return out


def is_scanned(params: Mapping[str, Any]) -> bool:
    return any(path.startswith(("encoder/layers/", "decoder/layers/")) for path in flatten(params))


def strip_vocabulary_padding(params: Mapping[str, Any], vocab_size: int) -> dict[str, Any]:
    """Params with the word embedding and `final_logits_bias` cut to `vocab_size` rows."""
    out = dict(params)
    out["word_embeddings"] = {**params["word_embeddings"], "embedding": params["word_embeddings"]["embedding"][:vocab_size]}
    out[FINAL_LOGITS_BIAS] = params[FINAL_LOGITS_BIAS][..., :vocab_size]
    return out


# --- shapes ---------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def expected_shapes(model: Emma) -> dict[str, tuple[int, ...]]:
    """Flat path -> shape of every parameter `model` initialises, top-level paths first."""
    abstract = jax.eval_shape(lambda: init_variables(model, jax.random.key(0)))
    shapes = {path: tuple(x.shape) for path, x in flatten(meta.unbox(abstract["params"])).items()}
    return dict(sorted(shapes.items(), key=lambda item: (item[0].count("/"), item[0])))


def check_params(params: Mapping[str, Any], model: Emma) -> None:
    """Refuse parameters of another config, naming every mismatching parameter and its shapes."""
    expected = expected_shapes(model)
    got = {path: tuple(x.shape) for path, x in flatten(meta.unbox(params)).items()}
    problems = [f"missing parameter {p} {s}" for p, s in expected.items() if p not in got]
    problems += [f"unexpected parameter {p} {s}" for p, s in got.items() if p not in expected]
    problems += [f"parameter {p} has shape {got[p]}, the config expects {s}" for p, s in expected.items()
                 if p in got and got[p] != s]  # fmt: skip
    if problems:
        cfg = model.config
        raise ValueError(
            f"checkpoint does not match the model config (vocab_size {cfg.vocab_size}, d_model {cfg.d_model}, "
            f"{cfg.encoder_layers}+{cfg.decoder_layers} layers): " + "; ".join(problems[:10])
            + (f"; and {len(problems) - 10} more" if len(problems) > 10 else "")
        )


# --- kernel layout --------------------------------------------------------------------------


def _param_axis_names(model: Emma) -> dict[tuple, tuple[str, ...]]:
    """Each parameter's logical axis names, keyed by its path."""
    boxed = jax.eval_shape(lambda: init_variables(model, jax.random.key(0)))["params"]
    is_box = lambda x: isinstance(x, nn.Partitioned)  # noqa: E731
    return {path: box.names for path, box in jax.tree_util.tree_leaves_with_path(boxed, is_leaf=is_box)}


def with_kernel_layout(model: Emma, params: Any, kernel_layout: str) -> tuple[Emma, Any]:
    """`model` under another `Runtime.kernel_layout`, and `params` (unboxed) with each kernel's axes moved to it.

    Axes are matched by their logical names, so the same function undoes it. The two pairs
    compute the same function; only the matmuls' operand layout differs.
    """
    target = model.clone(runtime=model.runtime.replace(kernel_layout=kernel_layout))
    if kernel_layout == model.runtime.kernel_layout:
        return target, params
    source_names, target_names = _param_axis_names(model), _param_axis_names(target)

    def relayout(path, x):
        if path not in source_names:
            raise ValueError(f"parameter {jax.tree_util.keystr(path)} is not one of the model's (see check_params)")
        source, names = source_names[path], target_names[path]
        if source == names:
            return x
        if len(set(source)) != len(source):
            raise ValueError(f"parameter {jax.tree_util.keystr(path)} repeats an axis name {source}; cannot relayout it")
        return jnp.transpose(x, [source.index(name) for name in names])

    return target, jax.tree_util.tree_map_with_path(relayout, params)


# --- int8 weights ---------------------------------------------------------------------------

INT8_MAX = 127


def _round_rows_to_int8(w: jax.Array, row_ndim: int) -> tuple[jax.Array, jax.Array]:
    """w as int8 and a float32 scale for each index of its first `row_ndim` axes: max |row| / 127."""
    w = jnp.asarray(w, jnp.float32)
    largest = jnp.max(jnp.abs(w), axis=tuple(range(row_ndim, w.ndim)))
    scale = jnp.where(largest > 0, largest / INT8_MAX, 1.0)
    rounded = jnp.round(w / scale.reshape(scale.shape + (1,) * (w.ndim - row_ndim)))
    return jnp.clip(rounded, -INT8_MAX, INT8_MAX).astype(jnp.int8), scale


def quantize_weights(model: Emma, params: Mapping[str, Any]) -> tuple[Emma, dict[str, Any]]:
    """`model` with `Runtime.weight_format` "int8", and float `params` (unboxed, "out_in") to match.

    The matrices each decoding step reads, the decoder's projection kernels (N, K) but the
    cross-attention keys' and values' and the word-embedding table (the LM head), are rounded
    per output row n to int8, w[n] ≈ q[n] · scale[n] with scale[n] = max |w[n]| / 127, the
    scale stored beside it (`kernel_scale`, `word_embeddings_scale`); the rest stays float.
    """
    if model.runtime.kernel_layout != "out_in":
        raise ValueError(f'quantize_weights needs the "out_in" kernel layout (see with_kernel_layout), got {model.runtime.kernel_layout!r}')
    target = model.clone(runtime=model.runtime.replace(weight_format="int8"))
    shapes, flat = expected_shapes(target), flatten(params)
    out = dict(flat)
    for path, scale_shape in shapes.items():
        if path.endswith("kernel_scale"):
            matrix = path.removesuffix("_scale")
        elif path == "word_embeddings_scale":
            matrix = "word_embeddings/embedding"
        else:
            continue
        if matrix not in flat:
            raise ValueError(f"quantize_weights: parameter {matrix} is missing (see check_params)")
        out[matrix], out[path] = _round_rows_to_int8(flat[matrix], len(scale_shape))
    return target, unflatten(out)


# --- vocabulary -----------------------------------------------------------------------------


def row_sources(source: str, target: str) -> list[int | None]:
    """For every id of the `target` variant, its id in `source` (None: a token `source` lacks).

    Rows are matched by token: base ids are kept, and each added token comes from wherever the
    source variant has it (action's `<stop>` is combined's `<stop>`, not combined's `<act>`).
    """
    src, dst = vocabulary.variant(source), vocabulary.variant(target)
    rows: list[int | None] = list(range(vocabulary.BASE_VOCAB_SIZE))
    rows += [src.token_id(token) if token in src.added_tokens else None for token in dst.added_tokens]
    return rows


def take_rows(table: np.ndarray, sources: list[int | None], fill: np.ndarray, rows: int) -> np.ndarray:
    """`rows` rows: row i is `table[sources[i]]`, the rows whose source is None take `fill` in order,
    and rows past `len(sources)` (vocabulary padding) are zero."""
    table = np.asarray(table)
    out = np.zeros((rows,) + table.shape[1:], dtype=table.dtype)
    known = [(i, s) for i, s in enumerate(sources) if s is not None]
    out[[i for i, _ in known]] = table[[s for _, s in known]]
    new = [i for i, s in enumerate(sources) if s is None]
    out[new] = np.asarray(fill)[: len(new)].astype(table.dtype)
    return out


def new_token_rows(count: int, width: int, init_std: float, seed: int) -> np.ndarray:
    """The rows a resize initialises: N(0, init_std), as the original's `resize_token_embeddings`."""
    return np.random.default_rng(seed).standard_normal((count, width)) * init_std


def pad_vocabulary(params: Mapping[str, Any], vocab_size: int, vocab_pad_multiple: int) -> dict[str, Any]:
    """Params of `vocab_size` rows with zero rows up to the multiple (the padding the model adds)."""
    rows = padded_vocab_size(vocab_size, vocab_pad_multiple)
    sources: list[int | None] = list(range(vocab_size))
    out = dict(params)
    table = np.asarray(params["word_embeddings"]["embedding"])
    out["word_embeddings"] = {"embedding": take_rows(table, sources, table[:0], rows)}
    out[FINAL_LOGITS_BIAS] = take_rows(np.asarray(params[FINAL_LOGITS_BIAS]), sources, np.zeros(0), rows)
    return out


def resize_vocabulary(
    params: Mapping[str, Any],
    config: EmmaConfig,
    target: str,
    *,
    seed: int = 0,
    vocab_pad_multiple: int = 1,
) -> tuple[dict[str, Any], EmmaConfig]:
    """Unscanned params of `config`'s vocabulary variant -> the `target` variant's, matched by token.

    Old rows are kept bitwise, new tokens get fresh N(0, init_std) rows and a zero
    `final_logits_bias`; rows are padded to `vocab_pad_multiple`. Returns (params, target config).
    """
    source = vocabulary.variant_for_size(config.vocab_size)
    sources = row_sources(source, target)
    rows = padded_vocab_size(len(sources), vocab_pad_multiple)
    out = dict(params)
    table = np.asarray(params["word_embeddings"]["embedding"])[: config.vocab_size]
    fresh = new_token_rows(sum(s is None for s in sources), table.shape[1], config.init_std, seed)
    out["word_embeddings"] = {"embedding": take_rows(table, sources, fresh, rows)}
    bias = np.asarray(params[FINAL_LOGITS_BIAS])[: config.vocab_size]
    out[FINAL_LOGITS_BIAS] = take_rows(bias, sources, np.zeros(len(fresh)), rows)
    return out, config.with_vocabulary(target)
