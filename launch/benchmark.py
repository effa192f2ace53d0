"""Train-step throughput, peak memory and FLOP utilisation of EMMA on this machine.

python launch/benchmark.py                       # emma-small and emma-base, float32 and bfloat16
python launch/benchmark.py --presets=emma-small --dtypes=float32 --steps=5
python launch/benchmark.py --presets=emma-base --dtypes=float32 --batch_sizes=8,32 --remat=false,true
python launch/benchmark.py --presets=emma-base --frames=2,8,32 --attention_impls=dense,banded,auto

Shape: batch 8, 2 frames x (1 scene + 36 objects) visual tokens, 40 text tokens, 20 target
tokens; --frames, --batch_sizes, --remat and --attention_impls sweep it (every combination).
Each setting runs in a fresh subprocess so that its peak memory (max RSS on CPU, the
allocator's peak on accelerators) and its page faults per step are its own. Utilisation = the
step's FLOPs (XLA cost analysis) per second / the best matmul FLOP rate measured in the same
run; "temp" = the compiled step's temporary buffers (XLA memory analysis: activations kept for
the backward pass and scratch), what remat trades for recomputation. On a GPU or TPU whose peak
is known (DEVICE_PEAK_TFLOPS), "mfu" is the step's FLOP rate against that peak. Both count the
compiled step's FLOPs, remat's recomputation included; with --scan_layers XLA's cost analysis
counts the scanned body once, so both read low there (launch/plan_scale.py counts unscanned).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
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
_STEPS = flags.DEFINE_integer("steps", 10, "Timed steps (after the warm-up steps).")
_WARMUP = flags.DEFINE_integer("warmup", 2, "Untimed calls before the timed ones (the first compiles).")
_BATCHES = flags.DEFINE_list("batch_sizes", ["8"], "Examples per step.")
_FRAMES = flags.DEFINE_list("frames", ["2"], "Frames per example (1 scene + 36 objects each).")
_REMAT = flags.DEFINE_list("remat", ["false"], "Recompute layer activations in the backward pass (true/false).")
_IMPLS = flags.DEFINE_list("attention_impls", ["auto"], "Encoder attention: dense, banded, auto.")
_SCAN = flags.DEFINE_bool("scan_layers", False, "Scan over layers.")
_RETURN_MEMORY = flags.DEFINE_bool(
    "return_compile_memory", True, "Hand compiler memory back after each long compile (host_memory), as the launchers do."
)
_ONE = flags.DEFINE_string("one", None, "Internal: run one Setting (JSON) and print the result as JSON.")

OBJECTS_PER_FRAME, TEXT, TARGET = 36, 40, 20
# Dense peak TFLOP/s per chip by compute dtype (vendor figures, no sparsity), matched against
# `device_kind` by substring, first match first ("TPU v5 lite" is v5e; v5p reports "TPU v5" or
# "TPU v5p"): MFU is reported where the device is one of these.
DEVICE_PEAK_TFLOPS = {
    "H100": {"bfloat16": 989.0, "float32": 67.0},
    "H200": {"bfloat16": 989.0, "float32": 67.0},
    "A100": {"bfloat16": 312.0, "float32": 19.5},
    "TPU v4": {"bfloat16": 275.0, "float32": 275.0},
    "TPU v5 lite": {"bfloat16": 197.0, "float32": 197.0},
    "TPU v5": {"bfloat16": 459.0, "float32": 459.0},
    "TPU v6 lite": {"bfloat16": 918.0, "float32": 918.0},
}


@dataclasses.dataclass(frozen=True)
class Setting:
    """One benchmarked configuration."""

    preset: str
    dtype: str
    batch_size: int = 8
    frames: int = 2
    remat: bool = False
    attention_impl: str = "auto"
    scan_layers: bool = False


def device_peak_flops(device_kind: str, dtype: str) -> float | None:
    """The chip's dense peak FLOP/s in `dtype`, if DEVICE_PEAK_TFLOPS knows it."""
    for name, peaks in DEVICE_PEAK_TFLOPS.items():
        if name in device_kind:
            return peaks[dtype] * 1e12
    return None


def _page_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _timed(fn, *args, steps: int, warmup: int = 2) -> list[float]:
    """Wall seconds of each call of `fn(*args)` (results blocked on), after `warmup` calls."""
    import jax

    for _ in range(warmup):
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


def run_one(setting: Setting, *, steps: int, warmup: int) -> dict:
    """Time the train step, the eval forward and the encoder forward of one setting."""
    import jax

    from emma_jax.configs import get_preset
    from emma_jax.data.batch import BatchShape, synthetic_batch
    from emma_jax.model import Emma, Runtime
    from emma_jax.model.attention import resolve_impl
    from emma_jax.model_inputs import ENCODER_INPUT_FIELDS
    from emma_jax.training.optimizer import OptimizerConfig, make_optimizer
    from emma_jax.training.state import create_train_state, init_params, model_inputs
    from emma_jax.training.step import train_step

    config = get_preset(setting.preset)
    shape = BatchShape(setting.batch_size, setting.frames, setting.frames * OBJECTS_PER_FRAME, TEXT, TARGET)
    batch = synthetic_batch(shape, objects_per_frame=OBJECTS_PER_FRAME, vocab_size=config.vocab_size)
    runtime = Runtime(setting.dtype, scan_layers=setting.scan_layers, remat=setting.remat, attention_impl=setting.attention_impl)
    model = Emma(config, runtime)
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
    temp_bytes = compiled.memory_analysis().temp_size_in_bytes  # the step's activations and scratch

    holder = [state]

    def one_step(b):
        holder[0], metrics = compiled(holder[0], b)
        return metrics["loss"]

    faults_before = _page_faults()
    train_times = _timed(one_step, batch, steps=steps, warmup=warmup)
    faults_per_step = (_page_faults() - faults_before) / (steps + warmup)
    forward = jax.jit(lambda p, b: model.apply({"params": p}, **model_inputs(b)).logits)
    forward_times = _timed(forward, holder[0].params, batch, steps=steps, warmup=warmup)
    encoder_inputs = {k: batch[k] for k in ENCODER_INPUT_FIELDS}
    encode = jax.jit(lambda p, x: model.apply({"params": p}, **x, method=Emma.encode)[0])
    encode_times = _timed(encode, holder[0].params, encoder_inputs, steps=steps, warmup=warmup)
    train_s = statistics.median(train_times)
    peak = matmul_peak(setting.dtype)
    device_kind = jax.devices()[0].device_kind
    device_peak = device_peak_flops(device_kind, setting.dtype) if jax.devices()[0].platform != "cpu" else None
    return {
        **dataclasses.asdict(setting),
        "attention_resolved": resolve_impl(
            setting.attention_impl, shape.encoder_length, config.attention_window, scanned=setting.scan_layers
        ),
        "device": device_kind,
        "encoder_length": shape.encoder_length,
        "train_step_s": train_s,
        "train_step_s_min": min(train_times),
        "examples_per_s": setting.batch_size / train_s,
        "tokens_per_s": setting.batch_size * (shape.encoder_length + TARGET) / train_s,
        "train_us_per_encoder_token": 1e6 * train_s / (setting.batch_size * shape.encoder_length),
        "eval_forward_s": statistics.median(forward_times),
        "encoder_forward_s": statistics.median(encode_times),
        "encoder_us_per_token": 1e6 * statistics.median(encode_times) / (setting.batch_size * shape.encoder_length),
        "compile_s": compile_s,
        "step_gflops": flops / 1e9,
        "matmul_peak_gflops": peak / 1e9,
        "flop_utilisation": flops / train_s / peak,
        "mfu": flops / train_s / device_peak if device_peak else None,
        "peak_memory_gib": _peak_memory_bytes() / 2**30,
        "step_temp_gib": temp_bytes / 2**30,
        "page_faults_per_step": faults_per_step,
    }


def settings() -> list[Setting]:
    """Every combination of the flags' values."""
    return [
        Setting(preset, dtype, int(batch), int(frames), remat.lower() == "true", impl, _SCAN.value)
        for preset, dtype, batch, frames, remat, impl in itertools.product(
            _PRESETS.value, _DTYPES.value, _BATCHES.value, _FRAMES.value, _REMAT.value, _IMPLS.value
        )
    ]


def _row(r: dict) -> str:
    mfu = "-" if r["mfu"] is None else f"{r['mfu']:.0%}"
    attention = r["attention_impl"] if r["attention_impl"] != "auto" else f"auto:{r['attention_resolved']}"
    return (
        f"{r['preset']:<11} {r['dtype']:<9} {r['batch_size']:>5} {r['frames']:>6} {r['encoder_length']:>5} {attention:<12} "
        f"{str(r['remat']).lower():<5} {r['train_step_s']:7.3f} {r['examples_per_s']:6.1f} {r['tokens_per_s']:7.0f} "
        f"{r['train_us_per_encoder_token']:8.1f} {r['encoder_forward_s']:7.3f} {r['eval_forward_s']:7.3f} {r['step_gflops']:8.1f} "
        f"{r['flop_utilisation']:5.0%} {mfu:>4} {r['peak_memory_gib']:7.2f} {r['step_temp_gib']:8.2f} {r['page_faults_per_step']:11.0f}"
    )


def main(argv) -> None:
    del argv
    if _ONE.value:
        if _RETURN_MEMORY.value:
            host_memory.return_memory_after_compiles()
        result = run_one(Setting(**json.loads(_ONE.value)), steps=_STEPS.value, warmup=_WARMUP.value)
        print("RESULT " + json.dumps(result))
        return
    print(
        f"{'preset':<11} {'dtype':<9} {'batch':>5} {'frames':>6} {'S':>5} {'attention':<12} {'remat':<5} {'step s':>7} "
        f"{'ex/s':>6} {'tok/s':>7} {'us/enc tok':>8} {'enc s':>7} {'fwd s':>7} {'GFLOP':>8} {'util':>5} {'mfu':>4} "
        f"{'mem GiB':>7} {'temp GiB':>8} {'faults/step':>11}"
    )
    for setting in settings():
        args = [sys.executable, __file__, "--one=" + json.dumps(dataclasses.asdict(setting)), f"--steps={_STEPS.value}",
                f"--warmup={_WARMUP.value}", f"--return_compile_memory={_RETURN_MEMORY.value}"]
        out = subprocess.run(args, capture_output=True, text=True)
        lines = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
        if out.returncode or not lines:
            print(f"{setting}: failed\n{out.stderr[-2000:]}")
            continue
        result = json.loads(lines[0][len("RESULT "):])
        print(_row(result))
        print("  " + json.dumps(result), flush=True)


if __name__ == "__main__":
    host_memory.restart_with_malloc_tunables()
    app.run(main)
