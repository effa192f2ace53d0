"""Conversion between our parameters and the original PyTorch EMMA's checkpoints."""

from emma_jax.convert.original import load_init_checkpoint
from emma_jax.convert.torch_names import (
    ConversionError,
    expected_tree_shapes,
    from_torch_state_dict,
    to_torch_state_dict,
    torch_keys,
)

__all__ = [
    "ConversionError",
    "expected_tree_shapes",
    "from_torch_state_dict",
    "load_init_checkpoint",
    "to_torch_state_dict",
    "torch_keys",
]
