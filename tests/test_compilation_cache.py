"""The persistent compilation cache a config's `compilation_cache_dir` switches on: a second
process reads what the first compiled (fresh processes: the cache is a process setting)."""

import subprocess
import sys

PROGRAM = """
import sys, jax
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
from emma_jax.compilation_cache import use_compilation_cache
use_compilation_cache(sys.argv[1] or None)
jax.jit(lambda x: x * 2 + 1)(jax.numpy.ones(3)).block_until_ready()
print(events.count("/jax/compilation_cache/cache_hits"), events.count("/jax/compilation_cache/cache_misses"))
"""


def hits_and_misses(directory: str) -> tuple[int, int]:
    env = {"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"}  # no JAX_COMPILATION_CACHE_DIR of the test session
    out = subprocess.run([sys.executable, "-c", PROGRAM, directory], capture_output=True, text=True, env=env, check=True).stdout
    hits, misses = map(int, out.split())
    return hits, misses


def test_second_process_reads_the_first_ones_programs(tmp_path):
    directory = tmp_path / "cache" / "xla"  # created on use
    first = hits_and_misses(str(directory))
    entries = sorted(p.name for p in directory.iterdir())
    assert first[0] == 0 and first[1] >= 1 and entries
    second = hits_and_misses(str(directory))
    assert second == (first[1], 0) and sorted(p.name for p in directory.iterdir()) == entries


def test_empty_directory_setting_leaves_the_cache_off(tmp_path):
    assert hits_and_misses("") == (0, 0)
