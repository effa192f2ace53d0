"""A TFDS dataset of pretraining instances in ArrayRecord files (no TensorFlow needed).

Each record is one `Instance` in the flat form of `instances.instance_to_record`, plus its
`record_index`. Records keep the order in which the source yields them (`disable_shuffling`),
so record i of a split is the i-th instance; the sampler shuffles. Splits are written in
`num_shards` files so many hosts read different files; any host can read any record by index
(`as_data_source`).

Beside the records, the builder stores a `TaskIndex` in the dataset folder: per split, each
record's frame and region counts (to pick a `BatchShape` bucket without reading the record) and,
per task, its examples as (record, item) pairs of `tasks.pretraining.task_items`. The sampler's
task sizes are the lengths of these lists.
"""

from __future__ import annotations

import array
import dataclasses
import json
import logging
import sys
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np
import tensorflow_datasets as tfds

from emma_jax.data import instances as inst
from emma_jax.data.tasks.pretraining import PRETRAINING_TASKS, task_items

logger = logging.getLogger(__name__)

_INDEX_FILE = "task_index.npz"


@dataclasses.dataclass(frozen=True)
class SplitIndex:
    """What the sampler and the bucketing need of one split, without reading its records.

    `task_examples[task]` lists the task's examples as (record, item) rows, item being the
    index `tasks.pretraining.task_items` gives (which caption, which QA pair, ...).
    """

    num_frames: np.ndarray  # (num_records,) int32
    num_regions: np.ndarray  # (num_records,) int32, all frames together
    task_examples: Mapping[str, np.ndarray]  # task -> (n_task, 2) int64

    @property
    def task_sizes(self) -> dict[str, int]:
        return {task: len(rows) for task, rows in self.task_examples.items()}

    @classmethod
    def from_instances(cls, instances: Iterable[inst.Instance]) -> "SplitIndex":
        """The index of a split whose record i is the i-th of `instances`."""
        accumulator = SplitIndexAccumulator()
        for instance in instances:
            accumulator.add(instance)
        return accumulator.index()


class SplitIndexAccumulator:
    """Builds a `SplitIndex` one instance at a time, in compact arrays (no instance is kept)."""

    def __init__(self):
        self._examples = {task: array.array("q") for task in PRETRAINING_TASKS}  # flat (record, item) pairs
        self._num_frames = array.array("i")
        self._num_regions = array.array("i")

    def add(self, instance: inst.Instance) -> None:
        record = len(self._num_frames)
        for task, item in task_items(instance):
            self._examples[task].extend((record, item))
        self._num_frames.append(len(instance.frames))
        self._num_regions.append(sum(f.num_regions for f in instance.frames))

    def index(self) -> SplitIndex:
        examples = {task: np.frombuffer(pairs, np.int64).reshape(-1, 2).copy() for task, pairs in self._examples.items()}
        return SplitIndex(np.array(self._num_frames, np.int32), np.array(self._num_regions, np.int32), examples)


class TaskIndex(tfds.core.Metadata):
    """`SplitIndex` per split, saved as `task_index.npz` beside TFDS's `metadata.json`."""

    def save_metadata(self, data_dir):
        arrays = {}
        for split, index in self.items():
            arrays[f"{split}/num_frames"] = index.num_frames
            arrays[f"{split}/num_regions"] = index.num_regions
            arrays.update({f"{split}/task/{t}": r for t, r in index.task_examples.items()})
        with (Path(data_dir) / _INDEX_FILE).open("wb") as f:
            np.savez(f, **arrays)
        summary = {split: index.task_sizes for split, index in self.items()}
        (Path(data_dir) / "metadata.json").write_text(json.dumps({"task_sizes": summary}))

    def load_metadata(self, data_dir):
        self.clear()
        path = Path(data_dir) / _INDEX_FILE
        if not path.exists():
            raise FileNotFoundError(f"{path} is missing: the dataset was not written by EmmaPretraining")
        with np.load(path) as arrays:
            splits = {key.split("/")[0] for key in arrays.files}
            for split in sorted(splits):
                tasks = {k.split("/")[2]: arrays[k] for k in arrays.files if k.startswith(f"{split}/task/")}
                self[split] = SplitIndex(arrays[f"{split}/num_frames"], arrays[f"{split}/num_regions"], tasks)


InstanceSource = Callable[[], Iterable[inst.Instance]]


class EmmaPretraining(tfds.core.GeneratorBasedBuilder):
    """Pretraining instances as ArrayRecord; give `split_sources` to build, nothing to read."""

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "Instances of emma_jax.data.instances, one record each, with a task index."}

    def __init__(self, *, split_sources: Mapping[str, InstanceSource] | None = None, **kwargs):
        self._split_sources = dict(split_sources or {})
        kwargs.setdefault("file_format", "array_record")
        super().__init__(**kwargs)

    def _info(self) -> tfds.core.DatasetInfo:
        features = {name: tfds.features.Tensor(shape=shape, dtype=dtype) for name, (shape, dtype) in inst.RECORD_ARRAY_FIELDS.items()}
        features.update({name: tfds.features.Tensor(shape=(), dtype=np.object_) for name in inst.RECORD_BYTES_FIELDS})
        features["record_index"] = tfds.features.Tensor(shape=(), dtype=np.int64)
        return self.dataset_info_from_configs(
            features=tfds.features.FeaturesDict(features),
            disable_shuffling=True,
            metadata=TaskIndex(),
        )

    # TFDS prints these two to stdout in bold, worded for downloads; we build from local instances.
    def _log_download_bytes(self) -> None:
        logger.info("writing the dataset to %s", self.data_dir)

    def _log_download_done(self) -> None:
        logger.info("dataset written to %s", self.data_dir)

    def _split_generators(self, dl_manager):
        if not self._split_sources:
            raise ValueError("EmmaPretraining needs split_sources (split -> callable yielding instances) to build")
        return {split: self._generate_examples(split, source) for split, source in self._split_sources.items()}

    def _generate_examples(self, split: str, source: InstanceSource):
        accumulator = SplitIndexAccumulator()
        for index, instance in enumerate(source()):
            accumulator.add(inst.validate_instance(instance))
            yield index, {**inst.instance_to_record(instance), "record_index": index}
        self.info.metadata[split] = accumulator.index()


def build(
    data_dir: str | Path,
    split_sources: Mapping[str, InstanceSource],
    *,
    num_shards: int | None = None,
) -> EmmaPretraining:
    """Write the dataset under `data_dir` (in `num_shards` files per split) and return its builder."""
    builder = EmmaPretraining(data_dir=str(data_dir), split_sources=split_sources)
    if builder.is_prepared():
        raise FileExistsError(f"{builder.data_dir} already holds a dataset; remove it or choose another data_dir")
    tfds.display_progress_bar(sys.stderr.isatty())  # progress bars only where \r redraws them
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(num_shards=num_shards))
    return builder


def load(data_dir: str | Path) -> EmmaPretraining:
    """The builder of a dataset written by `build` (for `as_data_source` and `info.metadata`)."""
    builder = EmmaPretraining(data_dir=str(data_dir))
    if not builder.is_prepared():
        raise FileNotFoundError(f"no EmmaPretraining dataset under {data_dir} (run launch/build_dataset.py)")
    return builder
