"""Test setup: 8 fake CPU devices (set before jax is imported) and the shared reference data."""

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One persistent compilation cache for the session, shared with the launcher subprocesses (they
# inherit the environment): the same programs compile again and again across tests, and a tiny
# model's launch spends most of its time compiling (measured: 63 s cold, 29 s warm).
_OWN_XLA_CACHE = None if "JAX_COMPILATION_CACHE_DIR" in os.environ else tempfile.mkdtemp(prefix="emma_jax_tests_xla_cache_")
if _OWN_XLA_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_XLA_CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import pytest  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = Path(os.environ.get("EMMA_SHARED_DIR", REPO_ROOT.parent / "shared"))
GOLDEN_DIR = SHARED_DIR / "golden"
FIXTURES_DIR = SHARED_DIR / "fixtures" / "emma-policy"


def pytest_sessionfinish(session, exitstatus):
    if _OWN_XLA_CACHE:
        shutil.rmtree(_OWN_XLA_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED_DIR.is_dir():
        raise FileNotFoundError(f"reference data not found at {SHARED_DIR}; set EMMA_SHARED_DIR")
    return SHARED_DIR


@pytest.fixture(scope="session")
def golden_dir(shared_dir) -> Path:
    return GOLDEN_DIR


@pytest.fixture(scope="session")
def fixtures_dir(shared_dir) -> Path:
    return FIXTURES_DIR


@pytest.fixture
def native_kernel() -> None:
    """Skips the test where emma_jax.native's bf16 kernel cannot run (no C++ compiler, or a CPU
    without AVX512-BF16); everything else there runs on XLA's dots."""
    from emma_jax import native

    if not native.bf16_matvec_available():
        pytest.skip("the native kernel is not available here (no C++ compiler, or no AVX512-BF16)")


@pytest.fixture
def native_int8_kernel() -> None:
    """Skips the test where emma_jax.native's int8 kernel cannot run (no C++ compiler, or a CPU
    without AVX512-VNNI)."""
    from emma_jax import native

    if not native.int8_matvec_available():
        pytest.skip("the native int8 kernel is not available here (no C++ compiler, or no AVX512-VNNI)")


@pytest.fixture
def traced_with(monkeypatch):
    """`with traced_with(native_kernel=False):` traces inside it on XLA's dots instead of the native
    kernels. The choice is made when tracing, so JAX's trace caches are emptied on entry and exit."""
    import jax

    from emma_jax import native

    @contextlib.contextmanager
    def choice(*, native_kernel: bool):
        with monkeypatch.context() as patch:
            if not native_kernel:
                patch.setattr(native, "bf16_matvec_available", lambda: False)
                patch.setattr(native, "int8_matvec_available", lambda: False)
            jax.clear_caches()
            try:
                yield
            finally:
                jax.clear_caches()

    return choice
