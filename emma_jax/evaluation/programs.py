"""Traced decoding programs kept across processes, beside the persistent compilation cache.

A fresh process's first decode spends seconds tracing beam search and the Flax modules before
the compilation cache (emma_jax.compilation_cache) is consulted. With that cache on, each traced
program (one per model, settings and argument shapes) is also exported (`jax.export`) into
`<cache>/exported/`; later processes deserialize it instead of tracing, and its executable comes
from the compilation cache. The program is the one `jax.jit` would build, so its outputs are the
same. Single-device processes only (an exported program here targets one device); elsewhere,
with the cache off, or with `EMMA_JAX_KEEP_PROGRAMS=0` in the environment, calls go to
`jax.jit` as before.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path
from typing import Any, Callable

import jax

from emma_jax import files, native

logger = logging.getLogger(__name__)
SUBDIRECTORY = "exported"
SWITCH = "EMMA_JAX_KEEP_PROGRAMS"  # "0": trace in every process even with the cache on
_NATIVE_CALLS = [jax.export.DisabledSafetyCheck.custom_call(t) for t in (native.TARGET, native.INT8_TARGET)]  # emma_jax.native's kernels


def store_directory() -> Path | None:
    """`<compilation cache>/exported`, or None when programs are not kept (no local cache, the
    switch off, several devices)."""
    cache = jax.config.jax_compilation_cache_dir
    if not cache or files.is_url(cache) or os.environ.get(SWITCH) == "0" or jax.device_count() != 1:
        return None
    return Path(cache) / SUBDIRECTORY


def program_key(name: str, static: str, args: tuple) -> str:
    """A digest of everything the traced program depends on: its name and static settings, the
    arguments' tree, shapes and dtypes, the JAX version and the device."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    shapes = [str(jax.typeof(x)) for x in leaves]  # shape, dtype and weak type
    device = jax.devices()[0]
    kernels = (native.bf16_matvec_available(), native.int8_matvec_available())  # a program with a native kernel runs only where it is registered
    text = repr((name, static, str(tree), shapes, jax.__version__, jax.lib.__version__, device.platform, device.device_kind, kernels))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


class ProgramStore:
    """Runs programs kept in a store directory, exporting them there on first use."""

    def __init__(self) -> None:
        self._programs: dict[str, Callable] = {}
        self.sources: dict[str, str] = {}  # key -> "exported" (traced here) or "loaded" (read back)

    def call(self, directory: Path, name: str, static: str, jitted: Callable, args: tuple) -> Any:
        """`jitted(*args)`, through the program kept under `directory` (exported from `jitted`
        when absent); `static` names the settings `jitted` closes over."""
        key = program_key(name, static, args)
        program = self._programs.get(key)
        if program is None:
            program = self._programs[key] = self._load_or_export(directory / f"{name}-{key}.bin", key, jitted, args)
        return program(*args)

    def _load_or_export(self, path: Path, key: str, jitted: Callable, args: tuple) -> Callable:
        if path.is_file():
            try:
                exported = jax.export.deserialize(bytearray(path.read_bytes()))
                self.sources[key] = "loaded"
                return jax.jit(exported.call)
            except Exception as error:  # an unreadable entry is remade, never fatal
                logger.warning("%s: cannot read the kept program (%s); tracing it again", path, error)
        exported = jax.export.export(jitted, disabled_checks=_NATIVE_CALLS)(*args)
        try:
            data = exported.serialize()
        except Exception as error:  # e.g. an argument tree with unregistered nodes
            logger.warning("decoding program %s cannot be kept (%s); it is traced in each process", path.name, error)
            return jax.jit(exported.call)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
        partial.write_bytes(data)
        os.replace(partial, path)  # atomic: a reader sees the whole program or none
        self.sources[key] = "exported"
        return jax.jit(exported.call)
