"""Native CPU kernels, compiled from source on first use and called through XLA's FFI.

Two kernels for the decoding loop's projections, a few rows times a matrix's transpose (see
matvec.cc and docs/benchmarks.md): `bf16_matvec` (bfloat16 by bfloat16), which
`layers.matmul_f32` uses, and `int8_matvec` (float32 by int8 with a scale per matrix row),
which `layers.matmul_int8` uses for int8 weights. The shared library is built with the C++
compiler found on the machine (`CXX`, else `c++`) against jaxlib's FFI headers, once per source and jaxlib version, into
`EMMA_JAX_NATIVE_CACHE` (default ~/.cache/emma_jax/native). Where there is no compiler, no x86-64
CPU with AVX512-BF16 (AVX512-VNNI for int8), or `EMMA_JAX_NATIVE=0`, `bf16_matvec_available()`
(`int8_matvec_available()`) is False and callers keep XLA's own dots.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib

_SOURCE = Path(__file__).with_name("matvec.cc")
TARGET = "emma_bf16_matvec"  # the FFI targets; jax.export must be told to allow them
INT8_TARGET = "emma_int8_matvec"
MAX_ROWS = 6  # rows of x up to which the bf16 kernel beats XLA:CPU's bf16 dot (6: 1.2x; 8: 0.82x)
INT8_MAX_ROWS = 16  # rows the int8 kernel takes (at 16, 2.6x faster than XLA's dot of the converted matrix)
_BUILD_TIMEOUT_S = 300
logger = logging.getLogger(__name__)


def _cache_dir() -> Path:
    default = Path.home() / ".cache" / "emma_jax" / "native"
    return Path(os.environ.get("EMMA_JAX_NATIVE_CACHE", default))


def _build(source: Path, out_dir: Path) -> Path:
    """The shared library of `source` in `out_dir`, compiled unless there already (atomically)."""
    digest = hashlib.sha256(source.read_bytes() + jaxlib.__version__.encode()).hexdigest()[:16]
    library = out_dir / f"{source.stem}-{digest}.so"
    if library.exists():
        return library
    compiler = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if compiler is None:
        raise OSError("no C++ compiler (set CXX)")
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir) as tmp:
        partial = Path(tmp) / library.name
        command = [compiler, "-O3", "-std=c++17", "-shared", "-fPIC", "-isystem", jax.ffi.include_dir(),
                   str(source), "-o", str(partial)]  # fmt: skip
        try:
            result = subprocess.run(command, capture_output=True, text=True, timeout=_BUILD_TIMEOUT_S)
        except subprocess.TimeoutExpired as error:
            raise OSError(f"{' '.join(command)} ran past {_BUILD_TIMEOUT_S} s") from error
        if result.returncode:
            raise OSError(f"{' '.join(command)} failed:\n{result.stderr[-2000:]}")
        os.replace(partial, library)
    return library


@functools.cache
def _library() -> ctypes.CDLL | None:
    """The kernels' shared library, built if need be and its FFI targets registered; None where it cannot run."""
    if os.environ.get("EMMA_JAX_NATIVE", "1") == "0" or platform.machine() not in ("x86_64", "AMD64"):
        return None
    try:
        library = ctypes.CDLL(str(_build(_SOURCE, _cache_dir())))
    except OSError as error:
        logger.warning("emma_jax.native: keeping XLA's dots, the kernel did not build or load: %s", error)
        return None
    for target, handler in ((TARGET, library.EmmaBf16MatVec), (INT8_TARGET, library.EmmaInt8MatVec)):
        jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(handler), platform="cpu")
    return library


@functools.cache
def bf16_matvec_available() -> bool:
    """Whether the bf16 kernel is built, loaded and registered with XLA:CPU, on a CPU with AVX512-BF16."""
    library = _library()
    return library is not None and bool(library.EmmaCpuHasAvx512Bf16())


@functools.cache
def int8_matvec_available() -> bool:
    """Whether the int8 kernel is built, loaded and registered with XLA:CPU, on a CPU with AVX512-VNNI."""
    library = _library()
    return library is not None and bool(library.EmmaCpuHasAvx512Vnni())


def bf16_matvec(x: jax.Array, w: jax.Array) -> jax.Array:
    """x (M, K) · w (N, K)ᵀ, both bfloat16, accumulated and returned in float32 (M, N).

    Call only where `bf16_matvec_available()`; the FFI target has no gradient of its own.
    """
    out = jax.ShapeDtypeStruct((x.shape[0], w.shape[0]), jnp.float32)
    return jax.ffi.ffi_call(TARGET, out)(x, w)


def int8_matvec(x: jax.Array, w: jax.Array, scale: jax.Array) -> jax.Array:
    """(x (M, K) · w (N, K)ᵀ) · scale (N) in float32, for int8 `w` and float32 `x` and `scale`.

    Call only where `int8_matvec_available()`; not differentiable.
    """
    out = jax.ShapeDtypeStruct((x.shape[0], w.shape[0]), jnp.float32)
    return jax.ffi.ffi_call(INT8_TARGET, out)(x, w, scale)
