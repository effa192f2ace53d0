"""The native matrix-vector kernels (bf16, int8): their products, the gradient, the fallback to XLA."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emma_jax import native
from emma_jax.model import layers

needs_kernel = pytest.mark.usefixtures("native_kernel")  # tests/conftest.py: skips where it cannot run
needs_int8_kernel = pytest.mark.usefixtures("native_int8_kernel")


def bf16_operands(rows: int, n: int, k: int, seed: int = 0) -> tuple[jax.Array, jax.Array]:
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.standard_normal((rows, k)), jnp.bfloat16), jnp.asarray(rng.standard_normal((n, k)), jnp.bfloat16)


@needs_kernel
@pytest.mark.parametrize(
    "rows, n, k",
    [(1, 768, 768), (1, 37, 50), (3, 5, 33), (4, 130, 96), (5, 64, 31), (6, 10252, 40), (9, 67, 70), (1, 1, 1)],
)
def test_kernel_sums_the_exact_products_in_float32(rows, n, k):
    """Every tail (K not a multiple of 32, N not of 4 or of a thread's 64-row chunk, M not of 4)
    gives the float64 sum of the bf16 products to float32 accumulation error."""
    x, w = bf16_operands(rows, n, k)
    got = np.asarray(jax.jit(native.bf16_matvec)(x, w))
    exact = np.asarray(x, np.float64) @ np.asarray(w, np.float64).T
    assert got.shape == (rows, n) and got.dtype == np.float32
    bound = k * np.finfo(np.float32).eps * np.abs(np.asarray(x, np.float64)) @ np.abs(np.asarray(w, np.float64)).T
    assert np.all(np.abs(got - exact) <= bound + 1e-30)


@needs_kernel
def test_kernel_runs_inside_a_loop_and_agrees_with_xla():
    """The decoding loop's use: the custom call in a `lax.fori_loop` body, against XLA's dot."""
    x, w = bf16_operands(2, 300, 300)

    def chain(matmul):
        body = lambda _, h: jnp.tanh(matmul(h.astype(jnp.bfloat16), w) / 16.0)
        return jax.jit(lambda h: jax.lax.fori_loop(0, 5, body, h))(x.astype(jnp.float32))

    xla = lambda a, b: jax.lax.dot_general(a, b, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32)
    np.testing.assert_allclose(np.asarray(chain(native.bf16_matvec)), np.asarray(chain(xla)), atol=2e-2)


@needs_kernel
def test_gradient_through_the_native_path_is_xla_s(traced_with):
    """`matmul_f32` with few rows and a transposed matrix is differentiable (its custom VJP runs
    XLA's dots), with the gradients of the XLA path."""
    x, w = bf16_operands(3, 40, 24, seed=1)
    cotangent = jnp.asarray(np.random.default_rng(2).standard_normal((3, 40)), jnp.float32)
    product = lambda x, w: layers.matmul_f32(x, w, transposed=True)
    loss = lambda x, w: jnp.sum(product(x, w) * cotangent)

    def grads(native_kernel: bool):
        with traced_with(native_kernel=native_kernel):
            assert ("custom_call" in jax.jit(product).lower(x, w).as_text()) == native_kernel
            return jax.jit(jax.grad(loss, argnums=(0, 1)))(x, w)

    (native_x, native_w), (xla_x, xla_w) = grads(True), grads(False)
    np.testing.assert_array_equal(np.asarray(native_x, np.float32), np.asarray(xla_x, np.float32))
    np.testing.assert_array_equal(np.asarray(native_w, np.float32), np.asarray(xla_w, np.float32))


def int8_operands(rows: int, n: int, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = (rng.standard_normal((rows, k)) * rng.uniform(0.1, 10, (rows, 1))).astype(np.float32)
    w = rng.integers(-127, 128, (n, k)).astype(np.int8)
    return x, w, rng.uniform(1e-3, 1e-1, n).astype(np.float32)


def int8_kernel_reference(x: np.ndarray, w: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """What the kernel computes: x rounded to int16 per row in float32 arithmetic as the kernel
    does (x · (32767 / max |x|)), then in float64 times the int8 matrix's transpose and both
    scales (max |x| / 32767 and `scale`)."""
    largest = np.abs(x).max(axis=1, keepdims=True)
    inverse = np.where(largest > 0, np.float32(32767) / np.where(largest > 0, largest, 1), 0).astype(np.float32)
    rounded = np.rint(x * inverse).astype(np.float64)
    x_scale = (largest / np.float32(32767)).astype(np.float64)
    return (rounded @ w.astype(np.float64).T) * x_scale * scale.astype(np.float64)


@needs_int8_kernel
@pytest.mark.parametrize(
    "rows, n, k",
    [(1, 768, 768), (1, 37, 50), (3, 5, 33), (6, 130, 96), (7, 64, 31), (16, 10252, 40), (2, 9, 8200), (1, 1, 1)],
)
def test_int8_kernel_is_the_int16_rounded_product_scaled(rows, n, k):
    """Every tail (K not a multiple of 32 or past one 8192-long int32 span, N not of 4 or of a
    chunk, M not of the six-row group) gives the float64 value of the kernel's integer product to
    float32 rounding; the product is also within int16 rounding of x · (w · scale)ᵀ."""
    x, w, scale = int8_operands(rows, n, k)
    got = np.asarray(jax.jit(native.int8_matvec)(x, w, scale))
    assert got.shape == (rows, n) and got.dtype == np.float32
    np.testing.assert_allclose(got, int8_kernel_reference(x, w, scale), rtol=1e-5, atol=1e-6 * np.abs(got).max())
    dequantized = x.astype(np.float64) @ (w.astype(np.float64) * scale[:, None]).T
    rounding = np.abs(x).max(axis=1, keepdims=True) / 65534 * np.abs(w.astype(np.float64) * scale[:, None]).sum(axis=1)
    assert np.all(np.abs(got - dequantized) <= rounding * 1.01 + 1e-6 * np.abs(got).max())


@needs_int8_kernel
def test_int8_kernel_does_not_overflow_at_full_scale():
    """All-extreme operands over two int32 spans: each lane's sum nears 2^31, the total exceeds it."""
    k = 8192 + 96
    x, w = np.full((2, k), -3.0, np.float32), np.full((3, k), 127, np.int8)
    scale = np.ones(3, np.float32)
    got = np.asarray(jax.jit(native.int8_matvec)(x, w, scale))
    np.testing.assert_allclose(got, np.full((2, 3), -3.0 * 127 * k), rtol=1e-6)


@needs_int8_kernel
def test_int8_kernel_gives_nan_for_a_row_with_nan_or_inf_and_zeros_for_a_zero_row():
    x, w, scale = int8_operands(4, 20, 70, seed=5)
    x[1, 3], x[2, 60], x[3] = np.nan, np.inf, 0.0
    got = np.asarray(jax.jit(native.int8_matvec)(x, w, scale))
    assert np.all(np.isfinite(got[0])) and np.all(np.isnan(got[1])) and np.all(np.isnan(got[2]))
    np.testing.assert_array_equal(got[3], np.zeros(20, np.float32))


@needs_int8_kernel
def test_matmul_int8_native_and_xla_paths_agree(traced_with):
    """`layers.matmul_int8`: the kernel for few rows (bf16 activations), XLA's dot of the int8
    matrix for more or without the kernel, the same product to the rounding of x."""
    x, w, scale = int8_operands(4, 96, 200, seed=3)
    x = jnp.asarray(x, jnp.bfloat16)

    def product(native_kernel: bool):
        with traced_with(native_kernel=native_kernel):
            lowered = jax.jit(layers.matmul_int8).lower(x, w, scale).as_text()
            assert (f"custom_call @{native.INT8_TARGET}" in lowered) == native_kernel
            return np.asarray(jax.jit(layers.matmul_int8)(x, w, scale))

    many = jnp.tile(x, (native.INT8_MAX_ROWS // 4 + 1, 1))
    assert "custom_call" not in jax.jit(layers.matmul_int8).lower(many, w, scale).as_text()
    native_product, xla_product = product(True), product(False)
    np.testing.assert_allclose(native_product, xla_product, rtol=2e-3, atol=2e-3 * np.abs(xla_product).max())


def _available_in_subprocess(tmp_path, **env) -> subprocess.CompletedProcess:
    script = (
        "from emma_jax import native; "
        "print('available', native.bf16_matvec_available(), 'int8', native.int8_matvec_available())"
    )
    inherited = {k: v for k, v in os.environ.items() if k not in ("EMMA_JAX_NATIVE", "CXX")}  # only what `env` says
    environ = {**inherited, "EMMA_JAX_NATIVE_CACHE": str(tmp_path / "native"), **env}
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=environ, timeout=300)


@needs_kernel
def test_builds_into_an_empty_cache_once(tmp_path):
    """A fresh cache directory gets the compiled library (and no leftovers); a second process loads it."""
    first = _available_in_subprocess(tmp_path)
    assert "available True" in first.stdout, first.stderr
    (library,) = (tmp_path / "native").iterdir()
    assert library.suffix == ".so"
    built = library.stat().st_mtime_ns
    second = _available_in_subprocess(tmp_path)
    assert "available True" in second.stdout, second.stderr
    assert library.stat().st_mtime_ns == built


def test_switched_off_keeps_xla_and_builds_nothing(tmp_path):
    result = _available_in_subprocess(tmp_path, EMMA_JAX_NATIVE="0")
    assert "available False int8 False" in result.stdout, result.stderr
    assert not (tmp_path / "native").exists()


@pytest.mark.skipif(sys.platform != "linux", reason="uses /bin/false as the compiler")
def test_a_failed_build_warns_with_the_command_and_keeps_xla(tmp_path):
    result = _available_in_subprocess(tmp_path, CXX="/bin/false")
    assert "available False int8 False" in result.stdout, result.stderr
    assert "did not build or load" in result.stderr and "/bin/false -O3" in result.stderr
    assert not list((tmp_path / "native").glob("*.so"))  # nothing half-written left for a later load
