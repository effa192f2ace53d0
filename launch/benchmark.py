"""Train-step throughput, peak memory and FLOP utilisation of EMMA on this machine.

python launch/benchmark.py                       # emma-small and emma-base, float32 and bfloat16
python launch/benchmark.py --presets=emma-small --dtypes=float32 --steps=5

Shape (the issue's): batch 8, 2 frames x (1 scene + 36 objects) visual tokens, 40 text tokens,
20 target tokens. Each (preset, dtype) runs in a fresh subprocess so that its peak memory (max
RSS on CPU, the allocator's peak on accelerators) and its page faults per step are its own.
Utilisation = the step's FLOPs (XLA cost analysis) per second / the best matmul FLOP rate
measured in the same run.
"""

from __future__ import annotations

import functools
import json
import resource
import statistics
import subprocess
import sys
import time

from absl import app, flags

from emma_jax import host_memory

_PRESETS = flags.DEFINE_list("presets", ["emma-small", "emma-base"], "Model sizes.")
_DTYPES = flags.DEFINE_list("dtypes", ["float32", "bfloat16"], "Compute dtypes (parameters stay float32).")
_STEPS = flags.DEFINE_integer("steps", 10, "Timed steps (after 2 warm-up steps).")
_BATCH = flags.DEFINE_integer("batch_size", 8, "Examples per step.")
_SCAN = flags.DEFINE_bool("scan_layers", False, "Scan over layers.")
_ONE = flags.DEFINE_string("one", None, "Internal: run one 'preset,dtype' and print JSON.")

FRAMES, OBJECTS_PER_FRAME, TEXT, TARGET = 2, 36, 40, 20


def _page_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _timed(fn, *args, steps: int) -> list[float]:
    """Wall seconds of each call of `fn(*args)` (results blocked on), after 2 warm-up calls."""
    import jax

    for _ in range(2):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return times


def matmul_peak(dtype: str, size: int = 2048, steps: int = 5) -> float:
    """Best FLOP/s of a square matmul in `dtype` (float32 accumulation)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.dtype(dtype))
    matmul = jax.jit(lambda x, y: jnp.matmul(x, y, preferred_element_type=jnp.float32))
    return 2 * size**3 / min(_timed(matmul, a, a, steps=steps))


def _peak_memory_bytes() -> int:
    import jax

    stats = jax.devices()[0].memory_stats() if jax.devices()[0].platform != "cpu" else None
    if stats and "peak_bytes_in_use" in stats:
        return int(stats["peak_bytes_in_use"])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def run_one(preset: str, dtype: str, *, batch_size: int, steps: int, scan_layers: bool) -> dict:
    """Time the train step and the eval forward of one model size and compute dtype."""
    import jax
    import jax.numpy as jnp

    from emma_jax.configs import get_preset
    from emma_jax.data.batch import BatchShape, synthetic_batch
    from emma_jax.model import Emma
    from emma_jax.training.optimizer import OptimizerConfig, make_optimizer
    from emma_jax.training.state import create_train_state, init_params, model_inputs
    from emma_jax.training.step import train_step

    config = get_preset(preset)
    shape = BatchShape(batch_size, FRAMES, FRAMES * OBJECTS_PER_FRAME, TEXT, TARGET)
    batch = synthetic_batch(shape, objects_per_frame=OBJECTS_PER_FRAME, vocab_size=config.vocab_size)
    model = Emma(config, dtype=jnp.dtype(dtype), scan_layers=scan_layers)
    optimizer = make_optimizer(OptimizerConfig(total_steps=1000, warmup_steps=10, vocab_size=config.vocab_size))
    state = create_train_state(init_params(model, batch, jax.random.PRNGKey(0)), optimizer.tx, jax.random.PRNGKey(1))
    batch = jax.device_put(batch)

    step = jax.jit(functools.partial(train_step, model=model, optimizer=optimizer), donate_argnums=(0,))
    compile_start = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - compile_start
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", 0.0))

    holder = [state]

    def one_step(b):
        holder[0], metrics = compiled(holder[0], b)
        return metrics["loss"]

    faults_before = _page_faults()
    train_times = _timed(one_step, batch, steps=steps)
    faults_per_step = (_page_faults() - faults_before) / (steps + 2)
    forward = jax.jit(lambda p, b: model.apply({"params": p}, **model_inputs(b)).logits)
    forward_times = _timed(forward, holder[0].params, batch, steps=steps)
    train_s = statistics.median(train_times)
    peak = matmul_peak(dtype)
    return {
        "preset": preset,
        "dtype": dtype,
        "device": jax.devices()[0].device_kind,
        "batch_size": batch_size,
        "train_step_s": train_s,
        "train_step_s_min": min(train_times),
        "examples_per_s": batch_size / train_s,
        "tokens_per_s": batch_size * (shape.encoder_length + TARGET) / train_s,
        "eval_forward_s": statistics.median(forward_times),
        "compile_s": compile_s,
        "step_gflops": flops / 1e9,
        "matmul_peak_gflops": peak / 1e9,
        "flop_utilisation": flops / train_s / peak,
        "peak_memory_gib": _peak_memory_bytes() / 2**30,
        "page_faults_per_step": faults_per_step,
    }


def main(argv) -> None:
    del argv
    if _ONE.value:
        preset, dtype = _ONE.value.split(",")
        result = run_one(preset, dtype, batch_size=_BATCH.value, steps=_STEPS.value, scan_layers=_SCAN.value)
        print("RESULT " + json.dumps(result))
        return
    header = f"{'preset':<11} {'dtype':<9} {'step s':>7} {'ex/s':>6} {'tok/s':>7} {'fwd s':>7} {'GFLOP':>7} {'peak GF/s':>9} {'util':>5} {'mem GiB':>7} {'faults/step':>11}"
    print(header)
    for preset in _PRESETS.value:
        for dtype in _DTYPES.value:
            args = [sys.executable, __file__, f"--one={preset},{dtype}", f"--steps={_STEPS.value}",
                    f"--batch_size={_BATCH.value}", f"--scan_layers={_SCAN.value}"]
            out = subprocess.run(args, capture_output=True, text=True)
            lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
            if out.returncode or not lines:
                print(f"{preset} {dtype}: failed\n{out.stderr[-2000:]}")
                continue
            r = json.loads(lines[0][len("RESULT "):])
            print(f"{preset:<11} {dtype:<9} {r['train_step_s']:7.3f} {r['examples_per_s']:6.1f} {r['tokens_per_s']:7.0f} "
                  f"{r['eval_forward_s']:7.3f} {r['step_gflops']:7.1f} {r['matmul_peak_gflops']:9.1f} "
                  f"{r['flop_utilisation']:5.0%} {r['peak_memory_gib']:7.2f} {r['page_faults_per_step']:11.0f}")
            print("  " + json.dumps(r))


if __name__ == "__main__":
    host_memory.restart_with_huge_pages()
    app.run(main)
