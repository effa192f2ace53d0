"""A run's inputs: the training stream and the validation batches of its `data.source`."""

from __future__ import annotations

import dataclasses
from typing import Iterator

import jax
import ml_collections

from emma_jax.configs import EmmaConfig
from emma_jax.data.batch import BatchShape, EvalBatches, IndexedBatches, collate, synthetic_examples
from emma_jax.data.pipeline import Batch
from emma_jax.evaluation import evaluate
from emma_jax.training import parallel
from emma_jax.training.downstream_data import DOWNSTREAM_SOURCES, downstream_datasets
from emma_jax.training.nlvr2_data import NLVR2_SOURCES, nlvr2_datasets
from emma_jax.training.pretraining_data import pretraining_datasets


class SyntheticBatches(IndexedBatches):
    """Global batch k = examples [kB, (k+1)B) of a fixed generated pool (cycled); this process's rows."""

    def __init__(self, examples, shape: BatchShape, rows: slice):
        self._examples, self._shape, self._rows = examples, shape, rows

    def batch(self, k: int) -> Batch:
        size = self._shape.batch_size
        picked = [self._examples[(k * size + i) % len(self._examples)] for i in range(size)[self._rows]]
        return collate(picked, dataclasses.replace(self._shape, batch_size=len(picked)))


def make_datasets(
    config: ml_collections.ConfigDict, model_cfg: EmmaConfig, workdir: str | None = None
) -> tuple[Iterator[Batch], EvalBatches]:
    """The training stream (with `state()` / `restore()`) and the validation batches of a run."""
    d = config.data
    if d.source != "synthetic" and workdir is None:
        raise ValueError(f"data.source {d.source!r} needs the run's workdir")
    if d.source in DOWNSTREAM_SOURCES:
        rows = parallel.process_rows(config.train.batch_size)
        return downstream_datasets(config, model_cfg, workdir, rows, jax.process_index(), jax.process_count())
    if d.source in NLVR2_SOURCES:
        return nlvr2_datasets(config, workdir, parallel.process_rows(config.train.batch_size))
    if d.source != "synthetic":
        return pretraining_datasets(config, workdir, jax.process_index(), jax.process_count())
    shape = BatchShape(config.train.batch_size, d.num_frames, d.num_objects, d.text_length, d.target_length)
    kw = dict(
        vocab_size=model_cfg.vocab_size,
        scene_features_dim=model_cfg.scene_features_dim,
        object_features_dim=model_cfg.object_features_dim,
    )
    rows = parallel.process_rows(shape.batch_size)
    train = SyntheticBatches(synthetic_examples(d.num_examples, shape, seed=d.seed, **kw), shape, rows)
    val = evaluate.batches_from_examples(synthetic_examples(d.num_validation_examples, shape, seed=d.seed + 1, **kw), shape)
    return train, EvalBatches.unreferenced([{name: array[rows] for name, array in batch.items()} for batch in val])

