"""The native bf16 matrix-vector kernel: its products, its gradient, and the fallback to XLA."""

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


def _available_in_subprocess(tmp_path, **env) -> subprocess.CompletedProcess:
    script = "from emma_jax import native; print('available', native.bf16_matvec_available())"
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
    assert "available False" in result.stdout, result.stderr
    assert not (tmp_path / "native").exists()


@pytest.mark.skipif(sys.platform != "linux", reason="uses /bin/false as the compiler")
def test_a_failed_build_warns_with_the_command_and_keeps_xla(tmp_path):
    result = _available_in_subprocess(tmp_path, CXX="/bin/false")
    assert "available False" in result.stdout, result.stderr
    assert "did not build or load" in result.stderr and "/bin/false -O3" in result.stderr
    assert not list((tmp_path / "native").glob("*.so"))  # nothing half-written left for a later load
