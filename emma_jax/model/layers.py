"""Small building blocks shared by the encoder and decoder: projections, layer norms, dropout.

Every parameter carries logical axis names (see `docs/design.md`) so that training can shard
them with one rules table; each layer reads its compute and parameter dtypes and kernel layout
from the model's `Runtime`.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import linen as nn

from emma_jax import native
from emma_jax.model.runtime import Runtime

# Logical axis names of parameters and key activations.
VOCAB, EMBED, HEADS, KV, MLP = "vocab", "embed", "heads", "kv", "mlp"
POSITIONS, LAYERS = "positions", "layers"
BATCH, LENGTH = "batch", "length"


def normal_init(std: float, axes: Sequence[str]):
    return nn.with_logical_partitioning(nn.initializers.normal(stddev=std), tuple(axes))


def zeros_init(axes: Sequence[str]):
    return nn.with_logical_partitioning(nn.initializers.zeros_init(), tuple(axes))


def ones_init(axes: Sequence[str]):
    return nn.with_logical_partitioning(nn.initializers.ones_init(), tuple(axes))


_MIN_BFLOAT16_ROWS = 4


def matmul_f32(x: jax.Array, w: jax.Array, *, transposed: bool = False) -> jax.Array:
    """(M, K) x (K, N), or x (M, K) times the transpose of w (N, K), as one dot with a float32 result.

    XLA:CPU turns a one-row bfloat16 dot into a matrix-vector product that first converts the
    whole matrix to float32, 2x slower than float32 throughout; with more rows it runs its
    bfloat16 kernel, fastest here from four. So fewer bfloat16 rows are padded with zeros to four.
    The decoding loop's case, up to `native.MAX_ROWS` bfloat16 rows times a transposed bfloat16
    matrix, runs on CPU in `native.bf16_matvec` where that kernel is available: it reads the
    matrix about 2x faster than XLA:CPU's bf16 dot (docs/benchmarks.md).
    """
    if transposed and x.shape[0] <= native.MAX_ROWS and x.dtype == w.dtype == jnp.bfloat16 and native.bf16_matvec_available():
        return _few_rows_times_transpose(x, w)
    return _xla_matmul_f32(x, w, transposed)


def _xla_matmul_f32(x: jax.Array, w: jax.Array, transposed: bool) -> jax.Array:
    rows = x.shape[0]
    if rows < _MIN_BFLOAT16_ROWS and x.dtype == jnp.bfloat16:
        x = jnp.pad(x, ((0, _MIN_BFLOAT16_ROWS - rows), (0, 0)))
    dims = (((1,), (1 if transposed else 0,)), ((), ()))
    return jax.lax.dot_general(x, w, dims, preferred_element_type=jnp.float32)[:rows]


@jax.custom_vjp
def _few_rows_times_transpose(x: jax.Array, w: jax.Array) -> jax.Array:
    """x · wᵀ in float32: the native kernel when compiled for CPU, XLA's dot elsewhere.

    The FFI call has no derivative rules, so the VJP is written out: JAX's own for this dot, so
    that the gradients are the XLA path's bit for bit.
    """
    return jax.lax.platform_dependent(x, w, cpu=native.bf16_matvec, default=functools.partial(_xla_matmul_f32, transposed=True))


def _few_rows_times_transpose_fwd(x: jax.Array, w: jax.Array):
    return _few_rows_times_transpose(x, w), (x, w)


def _few_rows_times_transpose_bwd(residuals, grad: jax.Array):
    x, w = residuals
    grad_x = jnp.dot(grad, w.astype(grad.dtype)).astype(x.dtype)
    grad_w = jnp.dot(grad.T, x.astype(grad.dtype)).astype(w.dtype)
    return grad_x, grad_w


_few_rows_times_transpose.defvjp(_few_rows_times_transpose_fwd, _few_rows_times_transpose_bwd)


def matmul_int8(x: jax.Array, w: jax.Array, scale: jax.Array) -> jax.Array:
    """x (M, K) times the transpose of an int8 matrix w (N, K) whose row n stands for w[n] · scale[n].

    Float32 result. Up to `native.INT8_MAX_ROWS` rows (the decoding loop) run on CPU in
    `native.int8_matvec` where it is available, which reads half the bytes of bfloat16 and rounds
    x to int16 per row; otherwise XLA multiplies x by w in x's dtype (exact for int8) and scales
    the product. Not differentiable: int8 weights are for decoding.
    """
    if x.shape[0] <= native.INT8_MAX_ROWS and native.int8_matvec_available():
        return jax.lax.platform_dependent(x, w, scale, cpu=_native_int8, default=_xla_int8)
    return _xla_int8(x, w, scale)


def _native_int8(x: jax.Array, w: jax.Array, scale: jax.Array) -> jax.Array:
    return native.int8_matvec(x.astype(jnp.float32), w, scale)


def _xla_int8(x: jax.Array, w: jax.Array, scale: jax.Array) -> jax.Array:
    return _xla_matmul_f32(x, w.astype(x.dtype), transposed=True) * scale


def flat_affine(x: jax.Array, kernel: jax.Array, bias: jax.Array, *, transposed: bool = False) -> jax.Array:
    """(…, K) x (K, N) + bias (N) — or x times the transpose of kernel (N, K) — as one 2-D matmul
    accumulated in float32, the bias added to the float32 sum, output in x's dtype.

    With the leading axes folded into one, the weight gradient is a plain (K, M) x (M, N) dot.
    Given the 3-D form, XLA:CPU instead transposed the output gradient inside the fusion that
    computes it (layer-norm and dropout backward), which ran at about 0.3 GB/s.
    """
    out = _affine(x.reshape(-1, x.shape[-1]), kernel, bias, transposed)
    return out.reshape(x.shape[:-1] + out.shape[-1:])


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _affine(x: jax.Array, kernel: jax.Array, bias: jax.Array, transposed: bool) -> jax.Array:
    """x @ kernel (or x @ kernel.T) + bias with a float32 result cast back to x's dtype.

    XLA:CPU runs a bf16 x bf16 -> f32 dot on AMX, about 5x its float32 rate, but converts a
    bf16-output dot to float32. The custom VJP keeps both gradient dots on operands of the
    compute dtype; JAX's own rule would pair float32 cotangents with bf16 operands. The bias
    gradient is summed in float32: JAX's rule for a bias added in bf16 sums the bf16 cotangent,
    which XLA:CPU ran as a float32 conversion and a reduce-window outside its YNNPACK kernels
    (41 ms of a 0.28 s emma-small bf16 train step).
    """
    return (matmul_f32(x, kernel, transposed=transposed) + bias.astype(jnp.float32)).astype(x.dtype)


def _affine_fwd(x: jax.Array, kernel: jax.Array, bias: jax.Array, transposed: bool):
    return _affine(x, kernel, bias, transposed), (x, kernel, bias)


def _affine_bwd(transposed: bool, residuals, grad: jax.Array):
    x, kernel, bias = residuals
    grad_x = matmul_f32(grad, kernel, transposed=not transposed).astype(x.dtype)
    left, right = (grad.T, x) if transposed else (x.T, grad)
    grad_kernel = jnp.dot(left, right, preferred_element_type=jnp.float32).astype(kernel.dtype)
    grad_bias = jnp.sum(grad, axis=0, dtype=jnp.float32).astype(bias.dtype)
    return grad_x, grad_kernel, grad_bias


_affine.defvjp(_affine_fwd, _affine_bwd)


def int8_affine(x: jax.Array, matrix: jax.Array, scale: jax.Array, bias: jax.Array) -> jax.Array:
    """x (…, K) times an int8 matrix (N, K) with row scales (N) (`matmul_int8`) + bias, in x's dtype."""
    flat = matmul_int8(x.reshape(-1, x.shape[-1]), matrix, scale) + bias.astype(jnp.float32)
    return flat.astype(x.dtype).reshape(x.shape[:-1] + (-1,))


class Projection(nn.Module):
    """The last axes of x that the kernel's `in` axes name -> `features`, plus a bias.

    Kernel (*in, *features) with logical axes `kernel_axes` under the "in_out" layout, or
    (*features, *in) with the axes in that order under "out_in" (inference; see
    `Runtime.kernel_layout`); bias (*features); computed as one 2-D `flat_affine`. The torch Linear
    layers (kernel = weight.T) and the attention projections are all this; see `dense`,
    `head_projection` and `output_projection`.
    """

    features: tuple[int, ...]
    kernel_axes: tuple[str, ...]
    std: float
    runtime: Runtime

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        num_in = len(self.kernel_axes) - len(self.features)
        batch_shape, in_shape = x.shape[: x.ndim - num_in], x.shape[x.ndim - num_in :]
        transposed = self.runtime.kernel_layout == "out_in"
        in_axes, out_axes = self.kernel_axes[:num_in], self.kernel_axes[num_in:]
        if transposed:
            shape, axes = self.features + in_shape, out_axes + in_axes
        else:
            shape, axes = in_shape + self.features, in_axes + out_axes
        # The kernel is declared first: the order of `self.param` calls picks each one's init rng.
        int8 = self.runtime.weight_format == "int8"
        kernel_init = zeros_init(axes) if int8 else normal_init(self.std, axes)
        kernel = self.param("kernel", kernel_init, shape, jnp.int8 if int8 else self.runtime.param_dtype)
        bias = self.param("bias", zeros_init(out_axes), self.features, self.runtime.param_dtype)
        x = x.reshape(batch_shape + (-1,)).astype(self.runtime.dtype)
        if int8:
            scale = self.param("kernel_scale", ones_init(out_axes), self.features, jnp.float32)
            flat = int8_affine(x, kernel.reshape(bias.size, -1), scale.reshape(-1), bias.reshape(-1))
        else:
            matrix = kernel.astype(self.runtime.dtype).reshape((bias.size, -1) if transposed else (-1, bias.size))
            flat = flat_affine(x, matrix, bias.reshape(-1), transposed=transposed)
        return flat.reshape(batch_shape + self.features)


def dense(features: int, in_axis: str, out_axis: str, *, std: float, runtime: Runtime, name: str | None = None) -> Projection:
    """A Linear layer: (…, D) -> (…, features), kernel (D, features)."""
    return Projection((features,), (in_axis, out_axis), std, runtime, name=name)


def head_projection(num_heads: int, head_dim: int, *, std: float, runtime: Runtime, name: str | None = None) -> Projection:
    """D -> (heads, head_dim): a query, key or value projection, kernel (D, heads, head_dim)."""
    return Projection((num_heads, head_dim), (EMBED, HEADS, KV), std, runtime, name=name)


def output_projection(features: int, *, std: float, runtime: Runtime, name: str | None = None) -> Projection:
    """(heads, head_dim) -> D: the attention output projection, kernel (heads, head_dim, D).

    As one flat matmul: in the decoding loop XLA:CPU ran `nn.DenseGeneral`'s two-axis
    `dot_general` 1.8x slower (65 vs 35 µs at batch 16).
    """
    return Projection((features,), (HEADS, KV, EMBED), std, runtime, name=name)


def layer_norm(*, eps: float, runtime: Runtime, name: str | None = None) -> nn.LayerNorm:
    """LayerNorm with float32 statistics (eps 1e-5 as in the original, not Flax's 1e-6)."""
    return nn.LayerNorm(
        epsilon=eps,
        dtype=runtime.dtype,
        param_dtype=runtime.param_dtype,
        use_fast_variance=False,
        force_float32_reductions=True,
        scale_init=ones_init((EMBED,)),
        bias_init=zeros_init((EMBED,)),
        name=name,
    )


def read_rows_bitwise(table: jax.Array, read: Callable[[jax.Array], jax.Array]) -> jax.Array:
    """`read(table)`, a gather or slice of rows, done on the bits of a bfloat16 table.

    XLA:CPU rewrites a bfloat16 row read as a read of a float32 copy of the table, and in the
    decoding loop it hoists that copy out, converting every table once per call (emma-base's
    31 MB word embeddings: 7 ms of thread time). Not differentiable: for incremental decoding only.
    """
    if table.dtype != jnp.bfloat16:
        return read(table)
    bits = read(jax.lax.bitcast_convert_type(table, jnp.uint16))
    return jax.lax.bitcast_convert_type(bits, jnp.bfloat16)


class PositionTable(nn.Module):
    """A learned position table read as a contiguous slice, rows [start, start + length).

    A slice (not a gather) keeps the gradient a padded copy instead of a scatter into the
    whole (positions, D) table.
    """

    num_positions: int
    features: int
    std: float
    runtime: Runtime

    @nn.compact
    def __call__(self, length: int, start: jax.Array | int = 0, *, decode: bool = False) -> jax.Array:
        """Rows [start, start + length); `decode` reads them bitwise (`read_rows_bitwise`)."""
        table = self.param("embedding", normal_init(self.std, (POSITIONS, EMBED)), (self.num_positions, self.features), self.runtime.param_dtype)
        read = lambda t: jax.lax.dynamic_slice_in_dim(t, start, length, axis=0)
        return (read_rows_bitwise(table, read) if decode else read(table)).astype(self.runtime.dtype)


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
    runtime: Runtime,
) -> jax.Array:
    """fc2(gelu(fc1 x)); call inside a compact method, so `fc1`/`fc2` belong to the caller."""
    kw = dict(std=std, runtime=runtime)
    h = gelu(dense(hidden_dim, EMBED, MLP, name="fc1", **kw)(x))
    h = ExampleDropout(activation_dropout)(h, example_ids, deterministic)
    return dense(model_dim, MLP, EMBED, name="fc2", **kw)(h)
