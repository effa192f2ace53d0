"""The original's state dict moved between its vocabularies (base 10252, action, cr, combined).

Rows are matched by token with the same rule as our parameters (`emma_jax.model.params.row_sources`):
base ids are kept, each added token is copied from the source variant if it has it, else initialised
as the original's `resize_token_embeddings` does (N(0, init_std); `final_logits_bias` padded with zeros).
"""

from __future__ import annotations

import warnings
from typing import Mapping

import numpy as np

from emma_jax.configs import EmmaConfig
from emma_jax.convert.torch_formats import variant_of
from emma_jax.convert.torch_names import word_embedding_keys
from emma_jax.model.params import new_token_rows, row_sources, take_rows


def resize_state_dict(
    state_dict: Mapping[str, np.ndarray], config: EmmaConfig, target: str, *, seed: int = 0
) -> tuple[dict[str, np.ndarray], EmmaConfig]:
    """The original's state dict moved to the `target` variant: only the word embedding (and its
    tied aliases) and `final_logits_bias` are new arrays; every other tensor is shared."""
    source = variant_of(config)
    if source == target:
        return dict(state_dict), config
    sources = row_sources(source, target)
    new_rows = sum(s is None for s in sources)
    if new_rows:  # an export should rarely need any
        warnings.warn(f"vocabulary {source} -> {target}: {new_rows} token row(s) the weights never "
                      f"learned are initialised N(0, {config.init_std}), as the original's resize does",
                      stacklevel=2)
    word_keys = word_embedding_keys(config)
    table = state_dict[word_keys[0]]
    new_table = take_rows(table, sources, new_token_rows(new_rows, table.shape[1], config.init_std, seed), len(sources))
    out = dict(state_dict)
    for key in word_keys:
        out[key] = new_table
    bias = state_dict["final_logits_bias"][0]
    out["final_logits_bias"] = take_rows(bias, sources, np.zeros(new_rows), len(sources))[None]
    return out, config.with_vocabulary(target)
