"""Small building blocks shared by the encoder and decoder: projections, layer norms, dropout.

Every parameter carries logical axis names (see `docs/design.md`) so that training can shard
them with one rules table; compute dtype and parameter dtype are separate on every layer.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
from flax import linen as nn

Dtype = Any

# Logical axis names of parameters and key activations.
VOCAB, EMBED, HEADS, KV, MLP = "vocab", "embed", "heads", "kv", "mlp"
POSITIONS, LAYERS = "positions", "layers"
BATCH, LENGTH = "batch", "length"


def normal_init(std: float, axes: Sequence[str]):
    return nn.with_logical_partitioning(nn.initializers.normal(stddev=std), tuple(axes))


def zeros_init(axes: Sequence[str]):
    return nn.with_logical_partitioning(nn.initializers.zeros_init(), tuple(axes))


def flat_matmul(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """(…, K) x (K, N) as one 2-D matmul accumulated in float32, output in x's dtype.

    With the leading axes folded into one, the weight gradient is a plain (K, M) x (M, N) dot.
    Given the 3-D form, XLA:CPU instead transposed the output gradient inside the fusion that
    computes it (layer-norm and dropout backward), which ran at about 0.3 GB/s.
    """
    out = _matmul(x.reshape(-1, x.shape[-1]), kernel)
    return out.reshape(x.shape[:-1] + kernel.shape[-1:])


@jax.custom_vjp
def _matmul(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """x @ kernel with a float32 result cast back to x's dtype.

    XLA:CPU runs a bf16 x bf16 -> f32 dot on AMX, about 5x its float32 rate, but converts a
    bf16-output dot to float32. The custom VJP keeps both gradient dots on operands of the
    compute dtype; JAX's own rule would pair float32 cotangents with bf16 operands.
    """
    return jnp.dot(x, kernel, preferred_element_type=jnp.float32).astype(x.dtype)


def _matmul_fwd(x: jax.Array, kernel: jax.Array):
    return _matmul(x, kernel), (x, kernel)


def _matmul_bwd(residuals, grad: jax.Array):
    x, kernel = residuals
    grad_x = jnp.dot(grad, kernel.T, preferred_element_type=jnp.float32).astype(x.dtype)
    grad_kernel = jnp.dot(x.T, grad, preferred_element_type=jnp.float32).astype(kernel.dtype)
    return grad_x, grad_kernel


_matmul.defvjp(_matmul_fwd, _matmul_bwd)


class Projection(nn.Module):
    """The last axes of x that the kernel's leading axes name -> `features`, plus a bias.

    Kernel (*in, *features) with logical axes `kernel_axes`, bias (*features); computed as one
    2-D `flat_matmul`. The torch Linear layers (kernel = weight.T) and the attention projections
    are all this; see `dense`, `head_projection` and `output_projection`.
    """

    features: tuple[int, ...]
    kernel_axes: tuple[str, ...]
    std: float
    dtype: Dtype
    param_dtype: Dtype

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        num_in = len(self.kernel_axes) - len(self.features)
        batch_shape, in_shape = x.shape[: x.ndim - num_in], x.shape[x.ndim - num_in :]
        kernel = self.param("kernel", normal_init(self.std, self.kernel_axes), in_shape + self.features, self.param_dtype)
        bias = self.param("bias", zeros_init(self.kernel_axes[num_in:]), self.features, self.param_dtype)
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        flat = flat_matmul(x.reshape(batch_shape + (-1,)), kernel.reshape(-1, bias.size))
        return (flat + bias.reshape(-1)).reshape(batch_shape + self.features)


def dense(features: int, in_axis: str, out_axis: str, *, std: float, dtype: Dtype, param_dtype: Dtype, name: str | None = None) -> Projection:
    """A Linear layer: (…, D) -> (…, features), kernel (D, features)."""
    return Projection((features,), (in_axis, out_axis), std, dtype, param_dtype, name=name)


def head_projection(num_heads: int, head_dim: int, *, std: float, dtype: Dtype, param_dtype: Dtype, name: str | None = None) -> Projection:
    """D -> (heads, head_dim): a query, key or value projection, kernel (D, heads, head_dim)."""
    return Projection((num_heads, head_dim), (EMBED, HEADS, KV), std, dtype, param_dtype, name=name)


def output_projection(features: int, *, std: float, dtype: Dtype, param_dtype: Dtype, name: str | None = None) -> Projection:
    """(heads, head_dim) -> D: the attention output projection, kernel (heads, head_dim, D).

    As one flat matmul: in the decoding loop XLA:CPU ran `nn.DenseGeneral`'s two-axis
    `dot_general` 1.8x slower (65 vs 35 µs at batch 16).
    """
    return Projection((features,), (HEADS, KV, EMBED), std, dtype, param_dtype, name=name)


def layer_norm(*, eps: float, dtype: Dtype, param_dtype: Dtype, name: str | None = None) -> nn.LayerNorm:
    """LayerNorm with float32 statistics (eps 1e-5 as in the original, not Flax's 1e-6)."""
    return nn.LayerNorm(
        epsilon=eps,
        dtype=dtype,
        param_dtype=param_dtype,
        use_fast_variance=False,
        force_float32_reductions=True,
        scale_init=nn.with_logical_partitioning(nn.initializers.ones_init(), (EMBED,)),
        bias_init=zeros_init((EMBED,)),
        name=name,
    )


class PositionTable(nn.Module):
    """A learned position table read as a contiguous slice, rows [start, start + length).

    A slice (not a gather) keeps the gradient a padded copy instead of a scatter into the
    whole (positions, D) table.
    """

    num_positions: int
    features: int
    std: float
    dtype: Dtype
    param_dtype: Dtype

    @nn.compact
    def __call__(self, length: int, start: jax.Array | int = 0) -> jax.Array:
        table = self.param("embedding", normal_init(self.std, (POSITIONS, EMBED)), (self.num_positions, self.features), self.param_dtype)
        return jax.lax.dynamic_slice_in_dim(table, start, length, axis=0).astype(self.dtype)


def gelu(x: jax.Array) -> jax.Array:
    """The exact (erf) GELU of torch.nn.functional.gelu."""
    return jax.nn.gelu(x, approximate=False)


class ExampleDropout(nn.Module):
    """Dropout whose mask for each example depends only on (rng, example id).

    The rng comes from the `dropout` collection; folding in the example's index in the global
    batch makes a step's randomness independent of how the batch is split across devices.
    """

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, example_ids: jax.Array, deterministic: bool) -> jax.Array:
        if deterministic or self.rate == 0.0:
            return x
        rng = self.make_rng("dropout")
        keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(rng, example_ids)
        keep = jax.vmap(lambda key: jax.random.bernoulli(key, 1.0 - self.rate, x.shape[1:]))(keys)
        return jnp.where(keep, x / (1.0 - self.rate), jnp.zeros_like(x)).astype(x.dtype)


def feed_forward(
    x: jax.Array,
    *,
    hidden_dim: int,
    model_dim: int,
    std: float,
    activation_dropout: float,
    example_ids: jax.Array,
    deterministic: bool,
    dtype: Dtype,
    param_dtype: Dtype,
) -> jax.Array:
    """fc2(gelu(fc1 x)); call inside a compact method, so `fc1`/`fc2` belong to the caller."""
    kw = dict(std=std, dtype=dtype, param_dtype=param_dtype)
    h = gelu(dense(hidden_dim, EMBED, MLP, name="fc1", **kw)(x))
    h = ExampleDropout(activation_dropout)(h, example_ids, deterministic)
    return dense(model_dim, MLP, EMBED, name="fc2", **kw)(h)
