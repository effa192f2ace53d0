"""The training loop's NLVR2 input (`data.source`): fine-tuning on two-image statements.

- "nlvr2": the original's NLVR2 databases (`nlvr2.train_db`, `nlvr2.valid_db`) with one feature
  file per image pair under `nlvr2.features_dir` (emma_jax.data.sources.nlvr2); rows whose
  features are absent are left out and counted.
- "generated_nlvr2": `data.num_examples` / `data.num_validation_examples` generated pairs of
  `data.seed` / `data.seed + 1` (emma_jax.data.tasks.nlvr2.generated_instances).
The tokenizer is `data.tokenizer`, else a sentencepiece model trained on the training text into
`<workdir>/tokenizer`. Every batch holds two frames of up to `data.objects_per_frame` regions and
`data.text_length` / `data.target_length` tokens. Training reads the examples in a new random
order each epoch (`data.seed`); validation reads each once, with its references.
"""

from __future__ import annotations

import dataclasses
import logging

import ml_collections
import numpy as np

from emma_jax.data import synthetic
from emma_jax.data.batch import BatchShape, EncodedExample, EvalBatches, IndexedBatches, collate
from emma_jax.data.sources import SkipReport
from emma_jax.data.sources.nlvr2 import read_nlvr2_db
from emma_jax.data.tasks import nlvr2
from emma_jax.data.tasks.pretraining import LengthLimits
from emma_jax.data.tokenizer import load_tokenizer
from emma_jax.evaluation.evaluate import batches_from_examples
from emma_jax.training.pretraining_data import split_text, workdir_tokenizer

logger = logging.getLogger(__name__)
NLVR2_SOURCES = ("nlvr2", "generated_nlvr2")
GENERATED_TEXT_INSTANCES = 256


def nlvr2_settings() -> dict:
    """The `nlvr2` section of a run config (used by data.source='nlvr2')."""
    return dict(
        train_db="",  # the original's NLVR2 databases
        valid_db="",
        features_dir="",  # {split-set-pair}.pt feature files of the image pairs
        task_prefix=False,  # the original's use_task_prefix: an ITM prompt before the statement
    )


def _instances(config: ml_collections.ConfigDict, role: str) -> list[nlvr2.Nlvr2Instance]:
    d, s = config.data, config.nlvr2
    if d.source == "generated_nlvr2":
        count, seed = (d.num_examples, d.seed) if role == "train" else (d.num_validation_examples, d.seed + 1)
        return nlvr2.generated_instances(count, seed=seed, max_regions=min(d.objects_per_frame, 8), split=role)
    db = s.train_db if role == "train" else s.valid_db
    if not db or not s.features_dir:
        raise ValueError(f"data.source='nlvr2' needs nlvr2.{role}_db and nlvr2.features_dir")
    report = SkipReport()
    instances = list(read_nlvr2_db(db, s.features_dir, report=report))
    if report.total:
        logger.warning("%s: %d rows left out %s", db, report.total, dict(report.counts))
    if not instances:
        raise ValueError(f"{db}: no NLVR2 instance has its features under {s.features_dir}")
    return instances


def _tokenizer_text(config: ml_collections.ConfigDict, train: list[nlvr2.Nlvr2Instance]) -> list[str]:
    """What a generated tokenizer learns: the statements and labels, and the text of the generated
    pretraining data of the same seed (the prompts and the objects' words, enough for its pieces)."""
    pretraining = synthetic.synthetic_split(GENERATED_TEXT_INSTANCES, seed=config.data.seed)
    return split_text(pretraining) + [x.sentence for x in train] + list(nlvr2.LABELS)


class Nlvr2Batches(IndexedBatches):
    """Global batch k = positions [kB, (k+1)B) of the epochs' orders (epoch e: a permutation drawn
    from (seed, e)); this process's `rows` of it."""

    def __init__(self, examples: list[EncodedExample], shape: BatchShape, rows: slice, seed: int):
        self._examples, self._shape, self._rows, self._seed = examples, shape, rows, seed
        self._orders: dict[int, np.ndarray] = {}

    def _order(self, epoch: int) -> np.ndarray:
        if epoch not in self._orders:
            self._orders = {epoch: np.random.default_rng([self._seed, epoch]).permutation(len(self._examples))}
        return self._orders[epoch]

    def batch(self, k: int) -> dict[str, np.ndarray]:
        n, size = len(self._examples), self._shape.batch_size
        positions = [k * size + i for i in range(size)[self._rows]]
        picked = [self._examples[self._order(p // n)[p % n]] for p in positions]
        return collate(picked, dataclasses.replace(self._shape, batch_size=len(picked)))


def nlvr2_datasets(config: ml_collections.ConfigDict, workdir: str, rows: slice) -> tuple[Nlvr2Batches, EvalBatches]:
    """The training stream (this process's `rows` of each global batch) and the validation batches."""
    d, batch_size = config.data, config.train.batch_size
    train, valid = _instances(config, "train"), _instances(config, "valid")
    if d.tokenizer:
        tokenizer = load_tokenizer(d.tokenizer)
    else:
        tokenizer = workdir_tokenizer(lambda: _tokenizer_text(config, train), workdir)
    limits = LengthLimits(max_text_tokens=d.text_length, max_target_tokens=d.target_length)
    shape = BatchShape(batch_size, 2, 2 * d.objects_per_frame, d.text_length, d.target_length)

    def encode(instances, rng):
        return [nlvr2.nlvr2_example(x, tokenizer, limits, rng, task_prefix=config.nlvr2.task_prefix) for x in instances]

    # With nlvr2.task_prefix a training example's prompt is drawn once, when it is encoded (the
    # original draws again each epoch); validation uses the first prompt.
    stream = Nlvr2Batches(encode(train, np.random.default_rng([d.seed, 1])), shape, rows, d.seed)
    examples = encode(valid, None)
    batches = [{name: array[rows] for name, array in batch.items()} for batch in batches_from_examples(examples, shape)]
    padded = [dict(e.references) for e in examples] + [{}] * (-len(examples) % batch_size)
    references = [padded[k : k + batch_size][rows] for k in range(0, len(padded), batch_size)]
    logger.info("NLVR2 data (%s): %d training and %d validation examples, %d validation batches",
                d.source, len(train), len(valid), len(batches))  # fmt: skip
    return stream, EvalBatches(batches, references)
