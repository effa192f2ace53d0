"""Throughput of the input pipelines (examples/s on this machine's CPUs).

  python launch/benchmark_data.py --tokenizer=DIR [--data_dir=DIR] [--batch_size=32] \
      [--num_threads=1 --num_threads=2] [--num_workers=0 --num_workers=2]
  python launch/benchmark_data.py --tokenizer=DIR --downstream [--batch_size=64]

Pretraining: without --data_dir it writes a synthetic ArrayRecord dataset of --num_instances
instances with --regions regions each (COCO-like: 36) to a temporary folder and reads it back
from disk. --downstream: the DTC fine-tuning stream (CR, AE, VG formatted on the fly in the
training process, weighted sampling, shuffled objects) over --num_instances generated
instructions held in memory, with the combined vocabulary, 15 frames and 128-token caps.
"""

from __future__ import annotations

import json
import tempfile

from absl import app, flags

from emma_jax.data import downstream_pipeline as dp
from emma_jax.data import pipeline as pl
from emma_jax.data import synthetic, tfds_builder
from emma_jax.data.batch import BatchShape
from emma_jax.data.tasks.pretraining import PRETRAINING_TASKS, LengthLimits
from emma_jax.data.tokenizer import load_tokenizer

_TOKENIZER = flags.DEFINE_string("tokenizer", None, "Tokenizer path (load_tokenizer).")
_DATA_DIR = flags.DEFINE_string("data_dir", None, "A dataset of build_dataset.py; default: a synthetic one.")
_SPLIT = flags.DEFINE_string("split", "train", "Split to read.")
_NUM_INSTANCES = flags.DEFINE_integer("num_instances", 512, "Synthetic instances (without --data_dir).")
_REGIONS = flags.DEFINE_integer("regions", 36, "Regions per synthetic image.")
_BATCH = flags.DEFINE_integer("batch_size", 32, "Examples per batch (one process).")
_TEXT = flags.DEFINE_integer("text_length", 128, "Bucket text length.")
_TARGET = flags.DEFINE_integer("target_length", 64, "Bucket target length.")
_STEPS = flags.DEFINE_integer("steps", 30, "Timed batches.")
_THREADS = flags.DEFINE_multi_integer("num_threads", [1, 2], "Prefetch threads; one measurement per value.")
_WORKERS = flags.DEFINE_multi_integer("num_workers", [0], "grain worker processes; one measurement per value.")
_DOWNSTREAM = flags.DEFINE_bool("downstream", False, "Time the DTC fine-tuning stream instead.")
flags.mark_flag_as_required("tokenizer")


def downstream_throughput() -> dict:
    """examples/s of `DownstreamBatches` on generated instructions (frames in memory)."""
    from emma_jax.data.tasks.downstream import ACTION_TASK, GROUNDING_TASK, ROUTING_TASK
    from emma_jax.training.downstream_data import generated_split

    split = generated_split(_NUM_INSTANCES.value, seed=0)
    items = dp.split_items(split.instances, split.names, (ROUTING_TASK, ACTION_TASK, GROUNDING_TASK), max_frames=15)
    settings = dp.FormatSettings(max_text_tokens=128, max_target_tokens=128, shuffle_objects=True)
    buckets = dp.frame_buckets((1, 2, 4, 8), 15, _BATCH.value, objects_per_frame=36, text_length=128, target_length=128)
    stream = dp.DownstreamBatches(
        split, items, load_tokenizer(_TOKENIZER.value, "combined"), settings, buckets, global_batch_size=_BATCH.value,
        rows=slice(0, _BATCH.value), weights=dp.sampling_weights(items, 1.3), seed=0,
    )  # fmt: skip
    return {"downstream": True, "batch_size": _BATCH.value, **pl.measure_throughput(stream, num_steps=_STEPS.value)}


def _dataset(data_dir: str | None, scratch: str):
    if data_dir is None:
        data_dir = scratch
        make = lambda: synthetic.synthetic_instances(_NUM_INSTANCES.value, seed=0, max_regions=_REGIONS.value)  # noqa: E731
        tfds_builder.build(data_dir, {_SPLIT.value: make})
    builder = tfds_builder.load(data_dir)
    return builder.as_data_source()[_SPLIT.value], builder.info.metadata[_SPLIT.value]


def main(argv) -> None:
    del argv
    if _DOWNSTREAM.value:
        print(json.dumps(downstream_throughput()))
        return
    with tempfile.TemporaryDirectory() as scratch:
        source, index = _dataset(_DATA_DIR.value, scratch)
        regions = int(index.num_regions.max())
        bucket = BatchShape(_BATCH.value, 1, regions, _TEXT.value, _TARGET.value)
        example_fn = pl.pretraining_example_fn(
            load_tokenizer(_TOKENIZER.value), pl.negative_pool(source, index), limits=LengthLimits(_TEXT.value, _TARGET.value)
        )
        tasks = tuple(t for t in PRETRAINING_TASKS if index.task_sizes[t] > 0)
        for workers in _WORKERS.value:
            for threads in _THREADS.value:
                config = pl.PipelineConfig(
                    _BATCH.value, (bucket,), tasks=tasks, num_threads=threads, prefetch=max(2, threads), num_workers=workers
                )
                pipe = pl.PretrainingPipeline(source, index, example_fn, config)
                result = pl.measure_throughput(pipe, num_steps=_STEPS.value, warmup_steps=2 + 2 * workers)
                pipe.close()
                print(json.dumps({"num_workers": workers, "num_threads": threads, "batch_size": _BATCH.value, **result}))


if __name__ == "__main__":
    app.run(main)
