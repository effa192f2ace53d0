"""Moving weights between the vocabularies of the original (base 10252, action, cr, combined).

Rows are matched by token, not by id: the base ids are kept, and each token a variant appends is
copied from the source variant if it has it, else initialised as the original's
`resize_token_embeddings` does (a fresh N(0, init_std) row; `final_logits_bias` padded with
zeros). Growing base -> variant is exactly the original's resize; variant -> variant (e.g.
combined -> action, whose `<stop>` sits at a different id) keeps the trained rows.
"""

from __future__ import annotations

import warnings
from typing import Any, Mapping

import numpy as np

from emma_jax import vocabulary
from emma_jax.configs import EmmaConfig
from emma_jax.convert.torch_formats import variant_of

WORD_EMBEDDINGS = ("word_embeddings", "embedding")
FINAL_LOGITS_BIAS = ("final_logits_bias",)


def row_sources(source: str, target: str) -> list[int | None]:
    """For every id of the `target` variant, its id in `source` (None: a token `source` lacks)."""
    src, dst = vocabulary.variant(source), vocabulary.variant(target)
    rows: list[int | None] = list(range(vocabulary.BASE_VOCAB_SIZE))
    for token in dst.added_tokens:
        rows.append(src.token_id(token) if token in src.added_tokens else None)
    return rows


def _padded(rows: int, multiple: int) -> int:
    return -(-rows // multiple) * multiple


def _take_rows(table: np.ndarray, sources: list[int | None], fill: np.ndarray, padded_rows: int) -> np.ndarray:
    out = np.zeros((padded_rows,) + table.shape[1:], dtype=table.dtype)
    known = [(i, s) for i, s in enumerate(sources) if s is not None]
    out[[i for i, _ in known]] = table[[s for _, s in known]]
    new = [i for i, s in enumerate(sources) if s is None]
    out[new] = fill[: len(new)].astype(table.dtype)
    return out


def _count_new_rows(sources: list[int | None], source: str, target: str, config: EmmaConfig) -> int:
    """How many rows must be initialised; warns, since an export should rarely need any."""
    new_rows = sum(s is None for s in sources)
    if new_rows:
        warnings.warn(f"vocabulary {source} -> {target}: {new_rows} token row(s) the weights never "
                      f"learned are initialised N(0, {config.init_std}), as the original's resize does",
                      stacklevel=3)
    return new_rows


def resize_vocabulary(
    variables: Mapping[str, Any],
    config: EmmaConfig,
    target: str,
    *,
    seed: int = 0,
    vocab_pad_multiple: int = 1,
) -> tuple[dict[str, Any], EmmaConfig]:
    """`{"params": ...}` of `config`'s vocabulary -> the `target` variant's (rows padded to the multiple)."""
    source = variant_of(config)
    params = dict(variables["params"])
    sources = row_sources(source, target)
    new_rows = _count_new_rows(sources, source, target, config)
    padded = _padded(len(sources), vocab_pad_multiple)
    table = np.asarray(params["word_embeddings"]["embedding"])
    rng = np.random.default_rng(seed)
    fill = rng.standard_normal((new_rows, table.shape[1])) * config.init_std
    params["word_embeddings"] = {"embedding": _take_rows(table, sources, fill, padded)}
    bias = np.asarray(params["final_logits_bias"])
    params["final_logits_bias"] = _take_rows(bias, sources, np.zeros(new_rows), padded)
    return {**variables, "params": params}, config.with_vocabulary(target)


def resize_state_dict(
    state_dict: Mapping[str, np.ndarray], config: EmmaConfig, target: str, *, seed: int = 0
) -> tuple[dict[str, np.ndarray], EmmaConfig]:
    """The original's state dict moved to the `target` variant: only the word embedding (and its
    tied aliases) and `final_logits_bias` are new arrays; every other tensor is shared."""
    from emma_jax.convert.torch_names import word_embedding_keys

    source = variant_of(config)
    if source == target:
        return dict(state_dict), config
    sources = row_sources(source, target)
    new_rows = _count_new_rows(sources, source, target, config)
    word_keys = word_embedding_keys(config)
    table = state_dict[word_keys[0]]
    fill = np.random.default_rng(seed).standard_normal((new_rows, table.shape[1])) * config.init_std
    new_table = _take_rows(table, sources, fill, len(sources))
    out = dict(state_dict)
    for key in word_keys:
        out[key] = new_table
    bias = state_dict["final_logits_bias"][0]
    out["final_logits_bias"] = _take_rows(bias, sources, np.zeros(new_rows), len(sources))[None]
    return out, config.with_vocabulary(target)
