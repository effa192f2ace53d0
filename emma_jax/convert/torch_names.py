"""THE mapping between our parameter tree and the original `EmmaForConditionalGeneration` state dict.

One declarative table (`TABLE`, in the original's `state_dict()` order) lists every key of the
original: a parameter (our path, the transform, the torch shape in config symbols), a tied alias
of another key, or a `position_ids` buffer. `from_torch_state_dict` and `to_torch_state_dict`
both walk it, so the two directions cannot drift apart. Every key must match a rule and every
rule must be consumed, or the conversion fails with one message listing every problem.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from emma_jax.configs import EmmaConfig
from emma_jax.model.params import flatten, is_scanned, unflatten

Dims = Mapping[str, int]
Shape = tuple[int, ...]
Progress = Callable[[str], None]

# Layer placeholders in the table's names; they expand over encoder / decoder layers.
ENC = "{enc}"
DEC = "{dec}"
_LAYER_GROUPS = {ENC: "encoder layer", DEC: "decoder layer"}


class ConversionError(ValueError):
    """A state dict or parameter tree that does not match the config; lists every problem."""

    def __init__(self, what: str, problems: Sequence[str]):
        self.problems = list(problems)
        lines = "\n  ".join(self.problems)
        super().__init__(f"{what}: {len(self.problems)} problem(s):\n  {lines}")


# --- transforms: torch tensor <-> our array ----------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Transform:
    """Identity: an Embedding / LayerNorm / bias tensor that we store as it is."""

    def ours_shape(self, torch_shape: Shape, dims: Dims) -> Shape:
        return torch_shape

    def to_ours(self, x: np.ndarray, dims: Dims) -> np.ndarray:
        return x

    def to_torch(self, y: np.ndarray, dims: Dims) -> np.ndarray:
        return y


@dataclasses.dataclass(frozen=True)
class Transpose(Transform):
    """A torch Linear weight (out, in) is our kernel (in, out)."""

    def ours_shape(self, torch_shape, dims):
        return torch_shape[::-1]

    def to_ours(self, x, dims):
        return x.T

    def to_torch(self, y, dims):
        return y.T


@dataclasses.dataclass(frozen=True)
class SplitHeadsIn(Transform):
    """A q/k/v Linear weight (H*dh, D) is our kernel (D, H, dh)."""

    heads: str

    def ours_shape(self, torch_shape, dims):
        out, d_in = torch_shape
        return (d_in, dims[self.heads], out // dims[self.heads])

    def to_ours(self, x, dims):
        return x.T.reshape(self.ours_shape(x.shape, dims))

    def to_torch(self, y, dims):
        return y.reshape(y.shape[0], -1).T


@dataclasses.dataclass(frozen=True)
class SplitHeadsBias(Transform):
    """A q/k/v Linear bias (H*dh,) is our bias (H, dh)."""

    heads: str

    def ours_shape(self, torch_shape, dims):
        return (dims[self.heads], torch_shape[0] // dims[self.heads])

    def to_ours(self, x, dims):
        return x.reshape(self.ours_shape(x.shape, dims))

    def to_torch(self, y, dims):
        return y.reshape(-1)


@dataclasses.dataclass(frozen=True)
class MergeHeadsOut(Transform):
    """An output-projection Linear weight (D, H*dh) is our kernel (H, dh, D)."""

    heads: str

    def ours_shape(self, torch_shape, dims):
        out, d_in = torch_shape
        return (dims[self.heads], d_in // dims[self.heads], out)

    def to_ours(self, x, dims):
        return x.T.reshape(self.ours_shape(x.shape, dims))

    def to_torch(self, y, dims):
        return y.reshape(-1, y.shape[-1]).T


@dataclasses.dataclass(frozen=True)
class VocabRows(Transform):
    """The word embedding (V, D); ours has zero rows appended up to the padded vocabulary V'."""

    def ours_shape(self, torch_shape, dims):
        return (dims["Vp"],) + torch_shape[1:]

    def to_ours(self, x, dims):
        return _pad_rows(x, dims["Vp"])

    def to_torch(self, y, dims):
        return y[: dims["V"]]


@dataclasses.dataclass(frozen=True)
class VocabBias(Transform):
    """`final_logits_bias` (1, V) is our vector (V',), zero-padded."""

    def ours_shape(self, torch_shape, dims):
        return (dims["Vp"],)

    def to_ours(self, x, dims):
        return _pad_rows(x[0], dims["Vp"])

    def to_torch(self, y, dims):
        return y[None, : dims["V"]]


def _pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
    if x.shape[0] == rows:
        return x
    pad = np.zeros((rows - x.shape[0],) + x.shape[1:], dtype=x.dtype)
    return np.concatenate([x, pad])


# --- the table -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Param:
    """A torch key that is one of our parameters."""

    torch: str
    ours: str
    transform: Transform
    shape: tuple[str | int, ...]  # torch shape, in the symbols of `table_dims`


@dataclasses.dataclass(frozen=True)
class Alias:
    """A torch key that holds the same tensor as `of` (weight tying); it has no parameter of ours."""

    torch: str
    of: str


@dataclasses.dataclass(frozen=True)
class PositionIds:
    """The `position_ids` buffer (1, Mf) = arange(Mf); unused by the forward, required by strict loads."""

    torch: str
    shape: tuple[str | int, ...] = (1, "Mf")


Entry = Param | Alias | PositionIds


def _linear(torch: str, ours: str, out: str, d_in: str, heads: str | None = None, split: str = "") -> list[Param]:
    """Weight and bias of one torch Linear; `split` is 'in' (q/k/v) or 'out' (output projection)."""
    if split == "in":
        weight, bias = SplitHeadsIn(heads), SplitHeadsBias(heads)
    elif split == "out":
        weight, bias = MergeHeadsOut(heads), Transform()
    else:
        weight, bias = Transpose(), Transform()
    return [
        Param(f"{torch}.weight", f"{ours}/kernel", weight, (out, d_in)),
        Param(f"{torch}.bias", f"{ours}/bias", bias, (out,)),
    ]


def _layer_norm(torch: str, ours: str) -> list[Param]:
    return [
        Param(f"{torch}.weight", f"{ours}/scale", Transform(), ("D",)),
        Param(f"{torch}.bias", f"{ours}/bias", Transform(), ("D",)),
    ]


def _decoder_attention(name: str) -> list[Param]:
    torch, ours = f"emma.decoder.layers.{DEC}.{name}", f"decoder/layers_{DEC}/{name}"
    return [
        *_linear(f"{torch}.k_proj", f"{ours}/k_proj", "D", "D", "Hd", "in"),
        *_linear(f"{torch}.v_proj", f"{ours}/v_proj", "D", "D", "Hd", "in"),
        *_linear(f"{torch}.q_proj", f"{ours}/q_proj", "D", "D", "Hd", "in"),
        *_linear(f"{torch}.out_proj", f"{ours}/out_proj", "D", "D", "Hd", "out"),
        *_layer_norm(f"emma.decoder.layers.{DEC}.{name}_layer_norm", f"decoder/layers_{DEC}/{name}_layer_norm"),
    ]


WORD_EMBEDDING_KEY = "emma.scene_embeddings.image_position_embeddings.word_embeddings.weight"
_PROJECTION = "emma.scene_embeddings.image_position_embeddings.projection"
_POSITION_IDS = "emma.scene_embeddings.image_position_embeddings.position_ids"
_LONGFORMER = f"emma.encoder.layers.{ENC}.self_attn.longformer_self_attn"
_ENC_LAYER = f"emma.encoder.layers.{ENC}"
_ENC_OURS = f"encoder/layers_{ENC}"

TABLE: tuple[Entry, ...] = (
    Param("final_logits_bias", "final_logits_bias", VocabBias(), (1, "V")),
    # Scene embeddings; the word embedding and the coordinate projection are canonical here.
    *_linear("emma.scene_embeddings.obj_embedding", "scene_embeddings/obj_embedding", "D", "Fs"),
    *_layer_norm("emma.scene_embeddings.layer_norm", "scene_embeddings/layer_norm"),
    PositionIds(_POSITION_IDS),
    Param(WORD_EMBEDDING_KEY, "word_embeddings/embedding", VocabRows(), ("V", "D")),
    *_linear(_PROJECTION, "image_position_projection", "D", "C"),
    # Object embeddings.
    *_linear("emma.object_embeddings.obj_embedding", "object_embeddings/obj_embedding", "D", "Fo"),
    *_layer_norm("emma.object_embeddings.layer_norm", "object_embeddings/layer_norm"),
    Alias("emma.object_embeddings.word_embeddings.weight", WORD_EMBEDDING_KEY),
    Alias("emma.object_embeddings.image_position_embeddings.position_ids", _POSITION_IDS),
    Alias("emma.object_embeddings.image_position_embeddings.word_embeddings.weight", WORD_EMBEDDING_KEY),
    Alias("emma.object_embeddings.image_position_embeddings.projection.weight", f"{_PROJECTION}.weight"),
    Alias("emma.object_embeddings.image_position_embeddings.projection.bias", f"{_PROJECTION}.bias"),
    # Encoder.
    Alias("emma.encoder.embed_tokens.weight", WORD_EMBEDDING_KEY),
    *[
        p
        for name in ("query", "key", "value", "query_global", "key_global", "value_global")
        for p in _linear(f"{_LONGFORMER}.{name}", f"{_ENC_OURS}/self_attn/{name}", "D", "D", "He", "in")
    ],
    *_linear(f"{_ENC_LAYER}.self_attn.output", f"{_ENC_OURS}/self_attn/output", "D", "D", "He", "out"),
    *_layer_norm(f"{_ENC_LAYER}.self_attn_layer_norm", f"{_ENC_OURS}/self_attn_layer_norm"),
    *_linear(f"{_ENC_LAYER}.fc1", f"{_ENC_OURS}/fc1", "Fe", "D"),
    *_linear(f"{_ENC_LAYER}.fc2", f"{_ENC_OURS}/fc2", "D", "Fe"),
    *_layer_norm(f"{_ENC_LAYER}.final_layer_norm", f"{_ENC_OURS}/final_layer_norm"),
    *_layer_norm("emma.encoder.layernorm_embedding", "encoder/layernorm_embedding"),
    Param("emma.encoder.embed_text_positions.weight", "encoder/embed_text_positions/embedding", Transform(), ("Pe", "D")),
    # Decoder.
    Alias("emma.decoder.embed_tokens.weight", WORD_EMBEDDING_KEY),
    Param("emma.decoder.embed_positions.weight", "decoder/embed_positions/embedding", Transform(), ("Pd", "D")),
    *_decoder_attention("self_attn"),
    *_decoder_attention("encoder_attn"),
    *_linear(f"emma.decoder.layers.{DEC}.fc1", f"decoder/layers_{DEC}/fc1", "Fd", "D"),
    *_linear(f"emma.decoder.layers.{DEC}.fc2", f"decoder/layers_{DEC}/fc2", "D", "Fd"),
    *_layer_norm(f"emma.decoder.layers.{DEC}.final_layer_norm", f"decoder/layers_{DEC}/final_layer_norm"),
    *_layer_norm("emma.decoder.layernorm_embedding", "decoder/layernorm_embedding"),
    Alias("lm_head.weight", WORD_EMBEDDING_KEY),
)


def table_dims(config: EmmaConfig, vocab_pad_multiple: int = 1) -> dict[str, int]:
    """The values of the table's shape symbols for one config (Vp: vocabulary padded for sharding)."""
    if vocab_pad_multiple < 1:
        raise ValueError(f"vocab_pad_multiple must be >= 1, got {vocab_pad_multiple}")
    return {
        "V": config.vocab_size,
        "Vp": math.ceil(config.vocab_size / vocab_pad_multiple) * vocab_pad_multiple,
        "D": config.d_model,
        "He": config.encoder_attention_heads,
        "Hd": config.decoder_attention_heads,
        "Fe": config.encoder_ffn_dim,
        "Fd": config.decoder_ffn_dim,
        "Fs": config.scene_features_dim,
        "Fo": config.object_features_dim,
        "C": config.image_coordinates_dim,
        "Pe": config.max_encoder_position_embeddings,
        "Pd": config.max_decoder_position_embeddings,
        "Mf": config.max_frame_embeddings,
    }


# --- expansion over layers -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Key:
    """One concrete table entry: a template expanded for layer `layer` (None outside the layers)."""

    entry: Entry
    torch: str
    ours: str | None
    layer: int | None
    group: str  # for progress lines: "scene_embeddings", "encoder layer 3", ...

    def ours_path(self, scan_layers: bool) -> str | None:
        """Our flat path ('a/b/c'); with `scan_layers` the per-layer subtrees become one 'layers'."""
        if self.ours is None or self.layer is None or not scan_layers:
            return self.ours
        return self.ours.replace(f"layers_{self.layer}/", "layers/", 1)


def _placeholder(entry: Entry) -> str | None:
    for mark in (ENC, DEC):
        if mark in entry.torch:
            return mark
    return None


def _fill(entry: Entry, mark: str, i: int) -> Entry:
    sub = lambda s: s.replace(mark, str(i))  # noqa: E731
    if isinstance(entry, Param):
        return dataclasses.replace(entry, torch=sub(entry.torch), ours=sub(entry.ours))
    return dataclasses.replace(entry, torch=sub(entry.torch))


def expand(config: EmmaConfig) -> list[Key]:
    """Every key of the original state dict for `config`, in its `state_dict()` order."""
    layers = {ENC: config.encoder_layers, DEC: config.decoder_layers}
    keys: list[Key] = []
    for mark, run in itertools.groupby(TABLE, key=_placeholder):
        run = list(run)
        if mark is None:
            keys += [_key(entry, None, _top_group(entry.torch)) for entry in run]
            continue
        for i in range(layers[mark]):  # layer-major, as torch lists a ModuleList
            keys += [_key(_fill(entry, mark, i), i, f"{_LAYER_GROUPS[mark]} {i}") for entry in run]
    return keys


def _key(entry: Entry, layer: int | None, group: str) -> Key:
    ours = entry.ours if isinstance(entry, Param) else None
    return Key(entry, entry.torch, ours, layer, group)


def _top_group(torch_key: str) -> str:
    parts = torch_key.split(".")
    return parts[1] if parts[0] == "emma" else parts[0]


def torch_keys(config: EmmaConfig) -> list[str]:
    """The original's state-dict keys for `config` (171 for emma-small, 315 for emma-base)."""
    return [k.torch for k in expand(config)]


def _resolve(shape: Iterable[str | int], dims: Dims) -> Shape:
    return tuple(dims[s] if isinstance(s, str) else s for s in shape)


def _is_float(dtype: Any) -> bool:
    import jax.numpy as jnp  # local: keeps `torch_names` importable by numpy-only tools

    return bool(jnp.issubdtype(dtype, jnp.floating))


# --- original -> ours ------------------------------------------------------------------------


def _check_state_dict(state_dict: Mapping[str, Any], keys: Sequence[Key], dims: Dims) -> list[str]:
    """Every problem of a torch state dict against the table: missing, unexpected, shape, dtype, tie."""
    problems = []
    expected = {k.torch for k in keys}
    missing = [k.torch for k in keys if k.torch not in state_dict]
    unexpected = sorted(set(state_dict) - expected)
    problems += [f"missing key {name!r}" for name in missing]
    problems += [f"unexpected key {name!r}" for name in unexpected]
    if unexpected and all(name.startswith("emma.") for name in state_dict):
        problems.append("hint: every key starts with 'emma.': a Lightning state dict; strip that prefix first")
    by_name = {k.torch: k for k in keys}
    for k in keys:
        if k.torch not in state_dict:
            continue
        x = state_dict[k.torch]
        target = k.entry.of if isinstance(k.entry, Alias) else None
        entry = by_name[target].entry if target else k.entry  # an alias is checked as its tensor
        want = _resolve(entry.shape, dims)
        if tuple(x.shape) != want:
            problems.append(f"key {k.torch!r}: shape {tuple(x.shape)}, expected {want}")
            continue
        if isinstance(entry, PositionIds):
            if not np.issubdtype(x.dtype, np.integer):
                problems.append(f"key {k.torch!r}: dtype {x.dtype}, expected an integer buffer")
            elif not np.array_equal(x, np.arange(dims["Mf"])[None]):
                problems.append(f"key {k.torch!r}: position_ids buffer is not arange({dims['Mf']})")
            continue
        if not _is_float(x.dtype):
            problems.append(f"key {k.torch!r}: dtype {x.dtype}, expected a float dtype")
            continue
        if target is not None and target in state_dict:
            ref = state_dict[target]
            if tuple(ref.shape) == want and not np.array_equal(np.asarray(x), np.asarray(ref)):
                problems.append(f"key {k.torch!r}: tied alias of {target!r} but holds different values")
    return problems


def from_torch_state_dict(
    state_dict: Mapping[str, Any],
    config: EmmaConfig,
    *,
    scan_layers: bool = False,
    vocab_pad_multiple: int = 1,
    dtype: Any = np.float32,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """The original's plain state dict (numpy arrays, any float dtype) -> `{"params": ...}` for `Emma`.

    Checks every key against the table first and raises one `ConversionError` listing all
    missing / unexpected keys, shape and dtype mismatches, unequal tied aliases and wrong
    `position_ids`. Word-embedding rows and `final_logits_bias` are zero-padded to a multiple of
    `vocab_pad_multiple`; with `scan_layers` the layers are stacked on a leading axis.
    """
    keys = expand(config)
    dims = table_dims(config, vocab_pad_multiple)
    problems = _check_state_dict(state_dict, keys, dims)
    if problems:
        raise ConversionError(f"state dict does not match the config (d_model {config.d_model}, "
                              f"{config.encoder_layers}+{config.decoder_layers} layers, vocab {config.vocab_size})", problems)
    layer_counts = {"encoder": config.encoder_layers, "decoder": config.decoder_layers}
    flat: dict[str, np.ndarray] = {}
    for group, members in _groups(keys):
        for k in members:
            if not isinstance(k.entry, Param):
                continue
            value = np.ascontiguousarray(k.entry.transform.to_ours(np.asarray(state_dict[k.torch]), dims), dtype=dtype)
            path = k.ours_path(scan_layers)
            if scan_layers and k.layer is not None:
                if path not in flat:
                    count = layer_counts[path.split("/", 1)[0]]
                    flat[path] = np.empty((count,) + value.shape, dtype=value.dtype)
                flat[path][k.layer] = value
            else:
                flat[path] = value
        if progress is not None:
            progress(f"converted {group} ({len(members)} keys)")
    return {"params": unflatten(flat)}


def _groups(keys: Sequence[Key]) -> Iterator[tuple[str, list[Key]]]:
    """Consecutive keys of one group (embeddings, one layer, ...), for progress lines."""
    current: list[Key] = []
    for k in keys:
        if current and k.group != current[0].group:
            yield current[0].group, current
            current = []
        current.append(k)
    if current:
        yield current[0].group, current


# --- ours -> original ------------------------------------------------------------------------


def _ours_dims(config: EmmaConfig, flat: Mapping[str, Any]) -> dict[str, int]:
    """Table dims with Vp read from the tree (vocabulary padding is stripped on export)."""
    dims = table_dims(config)
    table = flat.get("word_embeddings/embedding")
    if table is not None and table.ndim == 2 and table.shape[0] >= config.vocab_size:
        dims["Vp"] = table.shape[0]
    return dims


def expected_tree_shapes(config: EmmaConfig, *, scan_layers: bool = False, vocab_pad_multiple: int = 1) -> dict[str, Shape]:
    """Our flat parameter paths and shapes for `config`, derived from the table alone."""
    return _expected_shapes(config, table_dims(config, vocab_pad_multiple), scan_layers)


def _expected_shapes(config: EmmaConfig, dims: Dims, scan_layers: bool) -> dict[str, Shape]:
    layer_counts = {"encoder": config.encoder_layers, "decoder": config.decoder_layers}
    shapes: dict[str, Shape] = {}
    for k in expand(config):
        if isinstance(k.entry, Param):
            shape = k.entry.transform.ours_shape(_resolve(k.entry.shape, dims), dims)
            path = k.ours_path(scan_layers)
            if scan_layers and k.layer is not None:
                shape = (layer_counts[path.split("/", 1)[0]],) + shape
            shapes[path] = shape
    return shapes


def to_torch_state_dict(
    variables: Mapping[str, Any],
    config: EmmaConfig,
    *,
    dtype: Any = np.float32,
    progress: Progress | None = None,
) -> dict[str, np.ndarray]:
    """`{"params": ...}` (or the params tree itself; scanned or not, boxed or not) -> the original's state dict.

    Emits every key in the original's order, aliases as the same array as their tensor, both
    `position_ids` buffers (int64), `final_logits_bias` as (1, V), vocabulary padding removed.
    """
    params = variables["params"] if "params" in variables else variables
    flat = flatten(_unbox(params))
    scan_layers = is_scanned(_unbox(params))
    dims = _ours_dims(config, flat)
    want = _expected_shapes(config, dims, scan_layers)
    problems = [f"missing parameter {p!r} (expected shape {s})" for p, s in want.items() if p not in flat]
    problems += [f"unexpected parameter {p!r}" for p in sorted(set(flat) - set(want))]
    problems += [
        f"parameter {p!r}: shape {tuple(flat[p].shape)}, expected {s}"
        for p, s in want.items()
        if p in flat and tuple(flat[p].shape) != s
    ]
    problems += [
        f"parameter {p!r}: dtype {flat[p].dtype}, expected a float dtype"
        for p in want
        if p in flat and not _is_float(flat[p].dtype)
    ]
    if problems:
        raise ConversionError(f"parameters do not match the config (d_model {config.d_model}, "
                              f"{config.encoder_layers}+{config.decoder_layers} layers, vocab {config.vocab_size})", problems)
    out: dict[str, np.ndarray] = {}
    position_ids = np.arange(dims["Mf"], dtype=np.int64)[None]
    for group, members in _groups(expand(config)):
        for k in members:
            entry = k.entry
            if isinstance(entry, Alias):
                out[k.torch] = out[entry.of]
            elif isinstance(entry, PositionIds):
                out[k.torch] = position_ids
            else:
                value = np.asarray(flat[k.ours_path(scan_layers)])
                if scan_layers and k.layer is not None:
                    value = value[k.layer]
                out[k.torch] = np.ascontiguousarray(entry.transform.to_torch(value, dims), dtype=dtype)
        if progress is not None:
            progress(f"converted {group} ({len(members)} keys)")
    return out


# --- trees ----------------------------------------------------------------------------------


def _unbox(tree: Any) -> Any:
    from flax.linen import meta  # local: flax only when a boxed tree may come in

    return meta.unbox(tree)


def word_embedding_keys(config: EmmaConfig) -> list[str]:
    """The canonical word-embedding key first, then every torch key tied to it."""
    return [WORD_EMBEDDING_KEY] + [k.torch for k in expand(config) if isinstance(k.entry, Alias) and k.entry.of == WORD_EMBEDDING_KEY]
