"""How the model computes, apart from what it computes: one frozen object every module reads.

`EmmaConfig` is the architecture (it travels with checkpoints and the converter); `Runtime` is
the choice of a run or a decoder: dtypes, layer scan and remat, the encoder attention's
implementation and the kernel layout. Changing a Runtime field changes speed, memory or float
rounding, never the parameter names or what the model means.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

from emma_jax.model.attention import ATTENTION_CHOICES

KERNEL_LAYOUTS = ("in_out", "out_in")  # kernel (*in, *features), or (*features, *in) as torch's Linear weight
WEIGHT_FORMATS = ("float", "int8")  # int8: matrices rounded per output row, each with a float32 scale


@dataclasses.dataclass(frozen=True)
class Runtime:
    """Compute settings shared by every module of one model (hashable: a static module field)."""

    dtype: Any = jnp.float32  # compute dtype
    param_dtype: Any = jnp.float32
    scan_layers: bool = False  # one scanned layer per stack (parameters stacked on a "layers" axis)
    remat: bool = False  # recompute each layer's activations in the backward pass
    attention_impl: str = "dense"  # encoder: "dense", "banded" (O(S·window), same result) or "auto" (by length)
    kernel_layout: str = "in_out"  # "out_in" (torch's) decodes faster on CPU: `params.with_kernel_layout`
    weight_format: str = "float"  # "int8": the matrices each decoding step reads ("out_in"): `params.quantize_weights`

    def __post_init__(self):
        if self.attention_impl not in ATTENTION_CHOICES:
            raise ValueError(f"unknown attention impl {self.attention_impl!r}; expected one of {ATTENTION_CHOICES}")
        if self.kernel_layout not in KERNEL_LAYOUTS:
            raise ValueError(f"kernel_layout must be one of {KERNEL_LAYOUTS}, got {self.kernel_layout!r}")
        if self.weight_format not in WEIGHT_FORMATS:
            raise ValueError(f"weight_format must be one of {WEIGHT_FORMATS}, got {self.weight_format!r}")
        if self.weight_format == "int8" and self.kernel_layout != "out_in":
            raise ValueError('weight_format "int8" needs kernel_layout "out_in" (a scale per output row)')
        object.__setattr__(self, "dtype", jnp.dtype(self.dtype))
        object.__setattr__(self, "param_dtype", jnp.dtype(self.param_dtype))

    def replace(self, **changes) -> "Runtime":
        return dataclasses.replace(self, **changes)
