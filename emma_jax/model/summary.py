"""Parameter counts, as the original reports its trainable parameters."""

from __future__ import annotations

import jax
import numpy as np
from flax import linen as nn

from emma_jax.configs import EmmaConfig
from emma_jax.model.emma import Emma, init_variables

# Never trained in the original (a buffer there), so not a trainable parameter.
BUFFER_PARAMS = ("final_logits_bias",)


def parameter_count(config: EmmaConfig) -> int:
    """Trainable parameters: each tied weight once, buffers excluded (no memory allocated)."""
    shapes = jax.eval_shape(lambda: nn.meta.unbox(init_variables(Emma(config), jax.random.PRNGKey(0))))
    flat = jax.tree_util.tree_flatten_with_path(shapes["params"])[0]
    return sum(int(np.prod(x.shape)) for path, x in flat if path[0].key not in BUFFER_PARAMS)
