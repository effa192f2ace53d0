"""The persistent compilation cache a config's `compilation_cache_dir` switches on: a second
process reads what the first compiled (fresh processes: the cache is a process setting)."""

import json
import subprocess
import sys

import pytest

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


DECODE = """
import json, sys
import jax, numpy as np
from emma_jax.compilation_cache import use_compilation_cache
use_compilation_cache(sys.argv[1] or None)
from flax.core import meta
from emma_jax.configs import EMMA_TINY
from emma_jax.data.batch import BatchShape, synthetic_batch
from emma_jax.evaluation import decoding
from emma_jax.model import Emma, init_variables
model = Emma(EMMA_TINY)
params = meta.unbox(init_variables(model, jax.random.key(0))["params"])
model, params = decoding.prepare(model, params)
batch = synthetic_batch(BatchShape(2, 1, 4, 8, 4), vocab_size=EMMA_TINY.vocab_size)
constraint = decoding.disjunctive_constraint([[5, 6], [7]], EMMA_TINY.vocab_size)
runs = [decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=8)),
        decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=8, num_beams=3), constraint=constraint)]
print(json.dumps({"tokens": [np.asarray(r.tokens).tolist() for r in runs], "scores": [np.asarray(r.scores).tolist() for r in runs],
                  "sources": sorted(decoding._PROGRAMS.sources.values())}))
"""


def decode_in_a_fresh_process(directory: str, **env) -> tuple[dict, str]:
    result = subprocess.run([sys.executable, "-c", DECODE, directory], capture_output=True, text=True, check=True,
                            env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin", **env})  # fmt: skip
    return json.loads(result.stdout.strip().splitlines()[-1]), result.stderr


@pytest.mark.slow
def test_decoding_programs_are_kept_and_read_back_with_the_same_outputs(tmp_path):
    """With the cache on, the first process exports its traced decoding programs (greedy; beam with
    a constraint) and a second reads them back instead of tracing; both decode what plain
    `jax.jit` decodes. A damaged entry is traced again, not fatal; several devices, or
    EMMA_JAX_KEEP_PROGRAMS=0, keep none."""
    directory = tmp_path / "cache"
    plain, _ = decode_in_a_fresh_process("")
    first, _ = decode_in_a_fresh_process(str(directory))
    second, _ = decode_in_a_fresh_process(str(directory))
    assert plain["sources"] == [] and first["sources"] == ["exported", "exported"] and second["sources"] == ["loaded", "loaded"]
    assert first["tokens"] == plain["tokens"] == second["tokens"] and first["scores"] == plain["scores"] == second["scores"]
    kept = sorted((directory / "exported").iterdir())
    assert len(kept) == 2 and all(p.name.startswith("generate-") for p in kept)
    kept[0].write_bytes(b"not a program")
    repaired, stderr = decode_in_a_fresh_process(str(directory))
    assert repaired["sources"] == ["exported", "loaded"] and repaired["tokens"] == plain["tokens"]
    assert f"{kept[0]}: cannot read the kept program" in stderr
    several, _ = decode_in_a_fresh_process(str(tmp_path / "other"), XLA_FLAGS="--xla_force_host_platform_device_count=2")
    assert several["sources"] == [] and several["tokens"] == plain["tokens"]
    switched_off, _ = decode_in_a_fresh_process(str(directory), EMMA_JAX_KEEP_PROGRAMS="0")
    assert switched_off["sources"] == [] and switched_off["tokens"] == plain["tokens"]
