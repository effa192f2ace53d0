"""What the paper's pretraining recipe costs: FLOPs per step from XLA's cost analysis, tokens per
step, and the wall time it implies on accelerator slices at a stated MFU.

    python launch/plan_scale.py                                   # configs/pretrain_base.py
    python launch/plan_scale.py --config=configs/pretrain_base.py --compile_batch=4 --mfu=0.35

The recipe's train step (its model and dtype) is compiled, not run, for each of its frame
buckets at --compile_batch examples, unscanned and without remat: XLA's cost analysis counts a
scanned loop's body once, and MFU counts the model's FLOPs, not remat's recomputation. The FLOPs
scale linearly with the batch, so the recipe's batch costs `flops / compile_batch *
train.batch_size` per step. --bucket_share gives the fraction of steps in each bucket (default:
all in the largest, an upper bound).
"""

from __future__ import annotations

from absl import app, flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", "configs/pretrain_base.py", "Run config file.", lock_config=True)
_COMPILE_BATCH = flags.DEFINE_integer("compile_batch", 4, "Examples in the compiled step (FLOPs scale linearly).")
_MFU = flags.DEFINE_float("mfu", 0.35, "Model FLOP utilisation assumed for the wall-time estimates.")
_SHARE = flags.DEFINE_list("bucket_share", None, "Fraction of steps per bucket, in bucket_frames order.")

# (slice, chips, dense bf16 peak TFLOP/s per chip): vendor figures.
SLICES = (
    ("8x H100", 8, 989.0),
    ("64x H100", 64, 989.0),
    ("TPU v4-128 (64 chips)", 64, 275.0),
    ("TPU v5p-128 (64 chips)", 64, 459.0),
    ("TPU v5e-256 (256 chips)", 256, 197.0),
)


def step_flops(config, frames: int, batch_size: int) -> float:
    """FLOPs of one compiled train step of the run config at `frames` frames and `batch_size`."""
    from emma_jax.data.batch import BatchShape, synthetic_batch
    from emma_jax.training import components

    config = config.copy_and_resolve_references()
    with config.unlocked():
        config.train.batch_size = batch_size
        config.parallel.update(data=1, model=1)
        config.model.update(scan_layers=False, remat=False)
    setup = components.build(config)
    d = config.data
    shape = BatchShape(batch_size, frames, frames * d.objects_per_frame, d.text_length, d.target_length)
    batch = setup.to_device(synthetic_batch(shape, objects_per_frame=d.objects_per_frame, vocab_size=setup.model_config.vocab_size))
    compiled = setup.step_fn.lower(setup.abstract_state, batch).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost["flops"])


def main(argv) -> None:
    del argv
    config = _CONFIG.value
    d, t = config.data, config.train
    buckets = sorted(set(d.bucket_frames))
    share = [float(s) for s in _SHARE.value] if _SHARE.value else [0.0] * (len(buckets) - 1) + [1.0]
    if len(share) != len(buckets) or abs(sum(share) - 1) > 1e-6:
        raise app.UsageError(f"--bucket_share needs {len(buckets)} fractions summing to 1, got {share}")
    print(f"{config.model.preset}, {config.model.dtype}, scan {config.model.scan_layers}, remat {config.model.remat}; "
          f"batch {t.batch_size}, {t.num_steps} steps; text {d.text_length}, target {d.target_length} tokens")  # fmt: skip
    per_step = 0.0
    for frames, fraction in zip(buckets, share):
        flops = step_flops(config, frames, _COMPILE_BATCH.value) / _COMPILE_BATCH.value * t.batch_size
        encoder = frames * (1 + d.objects_per_frame) + d.text_length
        tokens = t.batch_size * (encoder + d.target_length)
        print(f"  bucket {frames} frames: encoder {encoder} + target {d.target_length} tokens; "
              f"{tokens / 1e6:.2f}M tokens and {flops / 1e15:.2f} PFLOP per step ({flops / tokens / 1e9:.2f} GFLOP/token)")  # fmt: skip
        per_step += fraction * flops
    total = per_step * t.num_steps
    print(f"per step (bucket shares {share}): {per_step / 1e15:.2f} PFLOP; the run: {total / 1e18:.1f} EFLOP")
    print(f"wall time at {_MFU.value:.0%} MFU:")
    for name, chips, peak in SLICES:
        seconds = total / (chips * peak * 1e12 * _MFU.value)
        print(f"  {name:<26} {seconds / 3600:8.1f} h   ({seconds / t.num_steps:.3f} s/step)")


if __name__ == "__main__":
    app.run(main)
