"""Host memory: glibc's heap tunables for XLA:CPU, and compiler memory handed back.

XLA:CPU allocates each call's temporary buffer (282 MB for an emma-small train step, 1.3 GB for
emma-base) with `posix_memalign` from a worker thread. glibc serves a block that large with a
fresh `mmap` and unmaps it when the call ends, so every step faults the whole buffer in again, one
4 KiB page at a time: 67K page faults and 0.11 s of kernel time per emma-small step. With glibc's
`glibc.malloc.hugetlb=1` tunable those blocks are backed by 2 MiB pages (where the kernel's
transparent huge pages are in `madvise` or `always` mode): about 600 faults per step.

glibc gives threads up to eight heaps ("arenas") per core. The buffers XLA's worker threads free
stay on the heap of the thread that allocated them, where the others cannot reuse them, so the
process grows by a few tens of MB each step until every heap holds its own high-water mark.
`glibc.malloc.arena_max` set to the usable cores caps that: peak RSS of a train step 0.98 → 0.91
GiB (emma-small) and 3.29 → 3.18 GiB (emma-base), float32, at the same step time. Measured in
docs/benchmarks.md.

A tunable is read when the process starts, so the launchers re-execute themselves once with them.
A `GLIBC_TUNABLES` that already names a tunable (`glibc.malloc.hugetlb=0` too) keeps its value.

Compiling a train step leaves hundreds of MB that XLA has freed on glibc's heaps (0.3 GB for
emma-small, 0.4 GB for emma-base, measured); glibc keeps them mapped, and the step's own buffers
come on top of them, so the process's peak is compiler garbage plus the step. With
`return_memory_after_compiles`, glibc's `malloc_trim` hands the free pages back to the kernel
after each long compile, before the program first runs.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import sys

_TUNABLES = "GLIBC_TUNABLES"
BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # jax.monitoring, after each XLA compile
_trim_listener_registered = False


def _is_glibc_linux() -> bool:
    return sys.platform == "linux" and platform.libc_ver()[0] == "glibc"


def malloc_tunables() -> dict[str, str]:
    """The glibc tunables the launchers run with: huge pages, one heap per usable core."""
    return {"glibc.malloc.hugetlb": "1", "glibc.malloc.arena_max": str(len(os.sched_getaffinity(0)))}


def malloc_tunables_env(environ: dict[str, str]) -> dict[str, str]:
    """`environ` with each of `malloc_tunables` added to `GLIBC_TUNABLES` unless it names it already."""
    if not _is_glibc_linux():
        return dict(environ)
    current = [t for t in environ.get(_TUNABLES, "").split(":") if t]
    named = {t.split("=")[0] for t in current}
    added = [f"{name}={value}" for name, value in malloc_tunables().items() if name not in named]
    return {**environ, _TUNABLES: ":".join(current + added)} if added else dict(environ)


def restart_with_malloc_tunables() -> None:
    """Re-executes this process with the same command line and the tunables, once; else returns.

    Call it first in a launcher's main, before JAX has started: nothing done before it survives.
    """
    env = malloc_tunables_env(dict(os.environ))
    if env.get(_TUNABLES) == os.environ.get(_TUNABLES):
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


def malloc_trim() -> None:
    """Hand glibc's free heap pages (every arena's) back to the kernel."""
    ctypes.CDLL(None).malloc_trim(0)


def _trim_after_compile(event: str, duration_s: float, *, min_compile_s: float, **metadata) -> None:
    if event == BACKEND_COMPILE_EVENT and duration_s >= min_compile_s:
        malloc_trim()


def return_memory_after_compiles(min_compile_s: float = 0.5) -> None:
    """From now on, trim glibc's heaps after every XLA compile of at least `min_compile_s`.

    Short compiles (eager ops, small helpers) leave little behind and are skipped. Idempotent; a
    no-op off glibc Linux.
    """
    global _trim_listener_registered
    if _trim_listener_registered or not _is_glibc_linux():
        return
    import jax

    jax.monitoring.register_event_duration_secs_listener(functools.partial(_trim_after_compile, min_compile_s=min_compile_s))
    _trim_listener_registered = True
