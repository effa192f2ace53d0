"""Transparent huge pages for the host buffers XLA:CPU allocates on every call.

XLA:CPU allocates each call's temporary buffer (282 MB for an emma-small train step, 1.3 GB for
emma-base) with `posix_memalign` from a worker thread. glibc serves a block that large with a
fresh `mmap` and unmaps it when the call ends, so every step faults the whole buffer in again, one
4 KiB page at a time: 67K page faults and 0.11 s of kernel time per emma-small step. With glibc's
`glibc.malloc.hugetlb=1` tunable those blocks are backed by 2 MiB pages (where the kernel's
transparent huge pages are in `madvise` or `always` mode): about 600 faults per step. Measured in
docs/benchmarks.md.

A tunable is read when the process starts, so the launchers re-execute themselves once with it.
Setting `GLIBC_TUNABLES` to anything that names `glibc.malloc.hugetlb` (`=0` too) opts out.
"""

from __future__ import annotations

import os
import platform
import sys

HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"
_TUNABLES = "GLIBC_TUNABLES"


def _is_glibc_linux() -> bool:
    return sys.platform == "linux" and platform.libc_ver()[0] == "glibc"


def huge_pages_env(environ: dict[str, str]) -> dict[str, str]:
    """`environ` with the huge-pages tunable added, unless it already names that tunable."""
    current = environ.get(_TUNABLES, "")
    if not _is_glibc_linux() or HUGE_PAGES_TUNABLE.split("=")[0] in current:
        return dict(environ)
    return {**environ, _TUNABLES: f"{current}:{HUGE_PAGES_TUNABLE}" if current else HUGE_PAGES_TUNABLE}


def restart_with_huge_pages() -> None:
    """Re-executes this process with the same command line and the tunable, once; else returns.

    Call it first in a launcher's main, before JAX has started: nothing done before it survives.
    """
    env = huge_pages_env(dict(os.environ))
    if env.get(_TUNABLES) == os.environ.get(_TUNABLES):
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
