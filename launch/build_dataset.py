"""Write the pretraining ArrayRecord dataset (TFDS `emma_pretraining`, no TensorFlow needed).

  python launch/build_dataset.py --data_dir=DIR --source=instance_db \
      --train=PATH/instances.db --features_root=PATH [--validation=PATH/valid.db] [--num_shards=64]
  python launch/build_dataset.py --data_dir=DIR --source=directory --train=ROOT
  python launch/build_dataset.py --data_dir=DIR --source=synthetic --num_synthetic=512

Prints, per split, the examples of each task and the instances skipped (and why).
"""

from __future__ import annotations

import functools

from absl import app, flags

from emma_jax import cli, files
from emma_jax.data import sources, synthetic, tfds_builder

_DATA_DIR = flags.DEFINE_string("data_dir", None, "Where the TFDS dataset is written.")
_SOURCE = flags.DEFINE_enum("source", "synthetic", ["synthetic", "instance_db", "directory"], "Kind of input.")
_TRAIN = flags.DEFINE_string("train", None, "Training input: an instances.db file or a directory dataset root.")
_VALIDATION = flags.DEFINE_string("validation", None, "Validation input of the same kind (optional).")
_FEATURES_ROOT = flags.DEFINE_string("features_root", ".", "What the db's `features_path` strings are relative to.")
_NUM_SHARDS = flags.DEFINE_integer("num_shards", None, "Files per split (default: TFDS sizes them, 64 MB-1 GiB).")
_NUM_SYNTHETIC = flags.DEFINE_integer("num_synthetic", 256, "Synthetic training instances (validation: 1/8).")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the synthetic dataset.")
_ON_MISSING = flags.DEFINE_enum("on_missing_features", "skip", ["skip", "raise"], "An absent feature file.")
_ON_INVALID = flags.DEFINE_enum("on_invalid", "raise", ["skip", "raise"], "A corrupt or invalid instance.")
flags.mark_flag_as_required("data_dir")


def _reader(path: str, policy: sources.ErrorPolicy, report: sources.SkipReport):
    """A callable yielding the instances of one input, counting skips in `report`."""
    if _SOURCE.value == "instance_db":
        return functools.partial(sources.read_instance_db, path, _FEATURES_ROOT.value, policy=policy, report=report)
    return functools.partial(sources.read_directory, path, policy=policy, report=report)


def main(argv) -> None:
    del argv
    cli.quiet_libraries()
    reports = {}
    if _SOURCE.value == "synthetic":
        n = _NUM_SYNTHETIC.value
        split_sources = {
            "train": functools.partial(synthetic.synthetic_instances, n, seed=_SEED.value),
            "validation": functools.partial(synthetic.synthetic_instances, max(1, n // 8), seed=_SEED.value + 1),
        }
    else:
        if not _TRAIN.value:
            raise app.UsageError(f"--source={_SOURCE.value} needs --train")
        policy = sources.ErrorPolicy(on_missing_features=_ON_MISSING.value, on_invalid=_ON_INVALID.value)
        inputs = {"train": _TRAIN.value, **({"validation": _VALIDATION.value} if _VALIDATION.value else {})}
        reports = {split: sources.SkipReport() for split in inputs}
        split_sources = {split: _reader(path, policy, reports[split]) for split, path in inputs.items()}
    with files.new_entries_removed_on_failure(files.as_path(_DATA_DIR.value)):  # no half-built dataset left
        builder = tfds_builder.build(_DATA_DIR.value, split_sources, num_shards=_NUM_SHARDS.value)
    for split, index in builder.info.metadata.items():
        skipped = dict(reports[split].counts) if split in reports else {}
        print(f"{split}: {len(index.num_frames)} instances, examples per task {index.task_sizes}, skipped {skipped}")
    print(f"written to {builder.data_dir}")


if __name__ == "__main__":
    cli.run(main)
