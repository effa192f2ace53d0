"""JAX's persistent compilation cache, switched on from a directory in the config.

A process that compiles a program it compiled before (same program, shapes, JAX and XLA
versions, devices) reads the executable from the directory instead; every entry is kept, however
quick its compile was. `JAX_COMPILATION_CACHE_DIR` in the environment does the same without code.
"""

from __future__ import annotations

import os

import jax

from emma_jax import files


def use_compilation_cache(directory: files.PathLike | None) -> None:
    """Persist compiled programs under `directory` (created if absent); None or "" leaves JAX as it is."""
    if not directory:
        return
    path = os.fspath(directory)
    if not files.is_url(path):
        os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
