"""Agent start-up: seconds from loaded weights to the first decoded action, cold and warm cache.

    python launch/benchmark_startup.py --tokenizer=heriot-watt/emma-base --presets=emma-small,emma-base

For each preset (its `-combined` vocabulary: one policy routes and acts) it starts fresh
processes that build random weights, prepare the policy (`agent.Policy.prepared`), then time
`agent.act` (Action Execution, the original API's beam search: 5 beams, up to 80 new tokens) and a
whole `agent.step` (routing, then acting or grounding) on one generated frame, then the same act
again: "start-up" is the first act less that second one, the wait that is not decoding (random
weights decode all 80 tokens, where a trained policy stops at its `</s>`). "cold" runs with an
empty persistent compilation cache (`emma_jax.compilation_cache`, what `compilation_cache_dir`
in a config switches on), "warm" with the cache the cold run filled; "cold-jit" and "warm-jit"
the same in a cache of their own without kept traced programs (`EMMA_JAX_KEEP_PROGRAMS=0`,
emma_jax.evaluation.programs: each process traces again); "none" with no cache. Each mode
`--rounds` times, interleaved, medians printed. The `act` and `step` seconds include
compiling (cold, none) or reading compiled programs back (warm): what a user waits for.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

from absl import app, flags

_PRESETS = flags.DEFINE_list("presets", ["emma-small"], "Model sizes (the combined vocabulary is used).")
_TOKENIZER = flags.DEFINE_string("tokenizer", None, "The released tokenizer folder (heriot-watt/emma-base).")
_ROUNDS = flags.DEFINE_integer("rounds", 2, "Interleaved rounds of (none, cold, warm).")
_ONE = flags.DEFINE_string("one", None, "Internal: run one start (JSON: preset, cache_dir) and print JSON.")
flags.mark_flag_as_required("tokenizer")


def one_start(preset: str, cache_dir: str | None) -> dict[str, float]:
    """In this (fresh) process: weights, policy, then the timed first act and first step."""
    started = time.perf_counter()
    from emma_jax.compilation_cache import use_compilation_cache

    use_compilation_cache(cache_dir)
    import jax
    import numpy as np
    from benchmark_decoding import random_params  # this folder is on sys.path

    from emma_jax import agent
    from emma_jax.configs import get_preset
    from emma_jax.data.tasks import downstream as ds
    from emma_jax.data.tokenizer import load_tokenizer
    from emma_jax.model import Emma

    model = Emma(get_preset(f"{preset}-combined"))
    policy = agent.Policy.prepared(model, random_params(model), "combined")
    jax.block_until_ready(policy.params)
    tokenizer = load_tokenizer(_TOKENIZER.value, "combined")
    frames = [ds.synthetic_simbot_frame([0, 1, 2], np.random.default_rng(0))]
    loaded = time.perf_counter()

    def act() -> None:
        agent.act(policy, frames, "pick up the red bowl", ds.EMPTY_INVENTORY, None, (), tokenizer, agent.AgentConfig())

    act()
    acted = time.perf_counter()
    agent.step(frames=frames, instruction="go to the fridge", router=policy, actor=policy, tokenizer=tokenizer)
    stepped = time.perf_counter()
    act()
    return {
        "import_and_load_s": loaded - started,
        "first_act_s": acted - loaded,
        "first_step_s": stepped - acted,
        "second_act_s": time.perf_counter() - stepped,
    }


def _run_one(preset: str, cache_dir: str | None, keep_programs: bool = True) -> dict[str, float]:
    spec = json.dumps({"preset": preset, "cache_dir": cache_dir})
    cmd = [sys.executable, __file__, f"--tokenizer={_TOKENIZER.value}", f"--one={spec}"]
    from emma_jax.evaluation import programs  # here: a child's timed start includes importing jax

    env = {**os.environ, programs.SWITCH: "1" if keep_programs else "0"}
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv) -> None:
    del argv
    if _ONE.value:
        spec = json.loads(_ONE.value)
        print(json.dumps(one_start(spec["preset"], spec["cache_dir"])))
        return
    print(
        f"{'preset':<11} {'cache':<8} {'load s':>7} {'first act s':>12} {'first step s':>13} {'second act s':>13}"
        f" {'start-up s':>11}  (medians of {_ROUNDS.value})"
    )
    for preset in _PRESETS.value:
        runs: dict[str, list[dict[str, float]]] = {"none": [], "cold-jit": [], "warm-jit": [], "cold": [], "warm": []}
        for _ in range(_ROUNDS.value):
            runs["none"].append(_run_one(preset, None))
            for suffix, keep in (("-jit", False), ("", True)):
                with tempfile.TemporaryDirectory(prefix="emma_jax_cache_") as cache:
                    runs[f"cold{suffix}"].append(_run_one(preset, cache, keep))
                    runs[f"warm{suffix}"].append(_run_one(preset, cache, keep))
        for mode, results in runs.items():
            median = {k: statistics.median(r[k] for r in results) for k in results[0]}
            start_up = median["first_act_s"] - median["second_act_s"]
            print(
                f"{preset:<11} {mode:<8} {median['import_and_load_s']:7.2f} {median['first_act_s']:12.2f}"
                f" {median['first_step_s']:13.2f} {median['second_act_s']:13.2f} {start_up:11.2f}"
            )
            print("  " + json.dumps({"preset": preset, "cache": mode, **median, "rounds": results}))


if __name__ == "__main__":
    app.run(main)
