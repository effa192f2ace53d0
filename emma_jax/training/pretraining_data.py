"""The training loop's pretraining input: the seven tasks over instances, through the grain pipeline.

Two sources share one path (`data.source`):
- "generated": a deterministic instance dataset made from `data.seed` (no files), with a tiny
  sentencepiece tokenizer trained on its text into `<workdir>/tokenizer` unless
  `data.tokenizer` names one. The README's quick run uses it.
- "tfds": an ArrayRecord dataset written by `launch/build_dataset.py` under `data.dir`, with
  the tokenizer at `data.tokenizer` (the released BPE folder or a sentencepiece model).
Batches follow the batch contract; their position is the sampler state, stored in checkpoints.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
from pathlib import Path
from typing import Callable, Iterator, Sequence

import ml_collections
from etils import epath

from emma_jax import files
from emma_jax.data import instances as inst
from emma_jax.data import pipeline as pl
from emma_jax.data import synthetic, tfds_builder
from emma_jax.data.batch import BatchShape, EvalBatches
from emma_jax.data.tasks.pretraining import TEMPLATES, LengthLimits
from emma_jax.data.tokenizer import SENTENCEPIECE_FILE, Tokenizer, load_tokenizer, train_sentencepiece

logger = logging.getLogger(__name__)
GENERATED_TOKENIZER_PIECES = 600  # enough for the generated word list; ids stay below any EMMA vocabulary


class PipelineBatches:
    """The training stream: a `PretrainingPipeline` whose position is a plain dict."""

    def __init__(self, pipeline: pl.PretrainingPipeline):
        self.pipeline = pipeline

    def __iter__(self) -> Iterator[dict]:
        return self

    def __next__(self) -> dict:
        return next(self.pipeline)

    def state(self) -> dict:
        return self.pipeline.state.to_dict()

    def restore(self, position: dict) -> None:
        self.pipeline.restore(pl.SamplerState.from_dict(position))

    def close(self) -> None:
        self.pipeline.close()


def split_text(split: tuple[pl.RecordSource, tfds_builder.SplitIndex]) -> list[str]:
    """The task prompts and every caption, question, answer and region description of a split."""
    records, _ = split
    lines = [re.sub(r"\{[^}]*\}", "", prompt) for prompts in TEMPLATES.values() for prompt in prompts]
    for i in range(len(records)):
        x = inst.record_to_instance(records[i])
        lines += list(x.captions) + [r.caption for r in x.regions]
        lines += [q.question for q in x.qa_pairs] + [a for q in x.qa_pairs for a in q.answers]
        lines += [o.name for o in x.objects]
    return [line for line in lines if line.strip()]


def generated_tokenizer_path(workdir: files.PathLike) -> epath.Path:
    """Where a run on generated text keeps the sentencepiece model it trained."""
    return files.as_path(workdir) / "tokenizer" / SENTENCEPIECE_FILE


def workdir_tokenizer(lines: Callable[[], Sequence[str]], workdir: files.PathLike, variant: str = "base") -> Tokenizer:
    """A sentencepiece model trained on `lines()` into `<workdir>/tokenizer` (deterministic, one
    thread), or the one already there (then `lines` is not called). The workdir may be remote:
    training and loading happen in a local temporary folder.

    Every process of a multi-host run trains the same model and moves its own copy into place
    atomically, so none reads a half-written file.
    """
    model = generated_tokenizer_path(workdir)
    with tempfile.TemporaryDirectory() as local:
        local_model = Path(local) / model.name
        if model.exists():
            model.copy(local_model)
        else:
            logger.info("training a %d-piece sentencepiece tokenizer on the generated text", GENERATED_TOKENIZER_PIECES)
            text = Path(local) / "text.txt"
            text.write_text("\n".join(lines()) + "\n")
            os.replace(train_sentencepiece(text, Path(local) / "generated", vocab_size=GENERATED_TOKENIZER_PIECES), local_model)
            model.parent.mkdir(parents=True, exist_ok=True)
            own = model.parent / f".{model.name}.{os.getpid()}"
            epath.Path(local_model).copy(own, overwrite=True)
            own.replace(model)
            logger.info("tokenizer written to %s", model)
        return load_tokenizer(local_model, variant)


def run_tokenizer(config: ml_collections.ConfigDict, workdir: files.PathLike, variant: str = "base") -> Tokenizer | None:
    """The tokenizer of a run: `data.tokenizer`, else the one a generated run trained into its
    workdir; None when neither exists (a run on synthetic token ids)."""
    if config.data.tokenizer:
        return load_tokenizer(config.data.tokenizer, variant)
    generated = generated_tokenizer_path(workdir)
    if not generated.exists():
        return None
    with files.local_copy(generated) as local:  # sentencepiece reads a local file
        return load_tokenizer(local, variant)


def _splits(d: ml_collections.ConfigDict):
    """(train, validation) as (records, index) pairs of the configured source."""
    if d.source == "generated":
        kw = dict(max_regions=d.objects_per_frame, max_frames=max(d.bucket_frames))
        return (
            synthetic.synthetic_split(d.num_examples, seed=d.seed, **kw),
            synthetic.synthetic_split(d.num_validation_examples, seed=d.seed + 1, **kw),
        )
    if not d.dir:
        raise ValueError("data.source='tfds' needs data.dir, the folder launch/build_dataset.py wrote")
    builder = tfds_builder.load(d.dir)
    sources = builder.as_data_source()
    for split in (d.train_split, d.validation_split):
        if split not in sources:
            raise ValueError(f"{d.dir}: no split {split!r}; the dataset has {sorted(sources)}")
    index = builder.info.metadata
    return (sources[d.train_split], index[d.train_split]), (sources[d.validation_split], index[d.validation_split])


def _tasks(d: ml_collections.ConfigDict, index: tfds_builder.SplitIndex) -> tuple[str, ...]:
    """The configured tasks that have examples in the training split."""
    present = tuple(t for t in d.tasks if index.task_sizes.get(t, 0) > 0)
    missing = sorted(set(d.tasks) - set(present))
    if missing:
        logger.warning("tasks %s have no examples in the training split and are left out", missing)
    if not present:
        raise ValueError(f"none of the tasks {list(d.tasks)} has examples in the training split")
    return present


def pretraining_datasets(
    config: ml_collections.ConfigDict, workdir: str, process_index: int, process_count: int
) -> tuple[PipelineBatches, EvalBatches]:
    """The training stream and the validation batches (each example once, with its references) of a run."""
    d, batch_size = config.data, config.train.batch_size
    train_split, val_split = _splits(d)
    tokenizer = load_tokenizer(d.tokenizer) if d.tokenizer else None
    if tokenizer is None:
        if d.source != "generated":
            raise ValueError("data.tokenizer must name a tokenizer (the released BPE folder or a sentencepiece .model)")
        tokenizer = workdir_tokenizer(lambda: split_text(train_split), workdir)
    local_batch = batch_size // process_count
    buckets = tuple(
        BatchShape(local_batch, f, f * d.objects_per_frame, d.text_length, d.target_length) for f in sorted(set(d.bucket_frames))
    )
    limits = LengthLimits(max_text_tokens=d.text_length, max_target_tokens=d.target_length)
    tasks = _tasks(d, train_split[1])

    def example_fn(split):
        return pl.pretraining_example_fn(tokenizer, pl.negative_pool(*split), limits=limits)

    pipeline = pl.PretrainingPipeline(
        *train_split,
        example_fn(train_split),
        pl.PipelineConfig(
            global_batch_size=batch_size,
            buckets=buckets,
            tasks=tasks,
            cap_ratio=d.cap_ratio or None,
            temperature=d.temperature,
            mixing=d.mixing,
            seed=d.seed,
            num_workers=d.num_workers,
        ),
        process_index=process_index,
        process_count=process_count,
    )
    val_tasks = tuple(t for t in tasks if val_split[1].task_sizes.get(t, 0) > 0)
    validation = EvalBatches.of(
        pl.ordered_batches(
            *val_split,
            example_fn(val_split),
            buckets,
            tasks=val_tasks,
            seed=d.seed,
            process_index=process_index,
            process_count=process_count,
        )
    )
    logger.info(
        "pretraining data (%s): tasks %s, %d validation batches, tokenizer %s",
        d.source,
        {t: train_split[1].task_sizes[t] for t in tasks},
        len(validation.batches),
        os.fspath(d.tokenizer) if d.tokenizer else "generated",
    )
    return PipelineBatches(pipeline), validation
