"""The training loop's fine-tuning input: the DTC tasks over SimBot instructions (`data.source`).

- "simbot": the original's instruction databases (`downstream.train_db`, `downstream.valid_db`)
  with the `{mission_id}_action{id}.pt` frame features under `downstream.features_dir`, object
  names from `downstream.arena_definitions`, and the tokenizer at `data.tokenizer`. Instructions
  with an absent feature file are left out and counted.
- "generated_simbot": instructions in the original's schema generated from `data.seed`
  (`synthetic_simbot_example`), frames in memory, and a sentencepiece tokenizer trained on their
  text into `<workdir>/tokenizer` unless `data.tokenizer` names one.
The tokenizer gets the model's vocabulary variant; batch shapes come from the `downstream`
settings (text and target caps, `bucket_frames` up to `max_frames`, `data.objects_per_frame`).
"""

from __future__ import annotations

import collections
import logging
from pathlib import Path
from typing import Callable, Sequence

import ml_collections

from emma_jax import vocabulary
from emma_jax.configs import EmmaConfig
from emma_jax.data import downstream_pipeline as dp
from emma_jax.data.batch import EvalBatches
from emma_jax.data.sources.arena import ArenaWords
from emma_jax.data.sources.simbot import ObjectNames, parse_instance, read_instances
from emma_jax.data.tasks import downstream as ds
from emma_jax.data.tokenizer import Tokenizer, load_tokenizer
from emma_jax.training.pretraining_data import workdir_tokenizer

logger = logging.getLogger(__name__)
DOWNSTREAM_SOURCES = ("simbot", "generated_simbot")


class _TextOnly:
    """A stand-in tokenizer that encodes nothing: formatting with it yields just the strings."""

    def encode(self, text: str, *, add_special_tokens: bool = True, max_length: int | None = None) -> list[int]:
        return []

    def token_to_id(self, token: str) -> int:
        return 0


def generated_split(count: int, seed: int) -> dp.DownstreamSplit:
    """`count` generated instructions of `seed` (synthetic_simbot_example), frames in memory."""
    rows = [ds.synthetic_simbot_example(i, seed=seed) for i in range(count)]
    instances = [parse_instance(row, f"generated{seed}:{i}") for i, (row, _) in enumerate(rows)]
    return dp.memory_split(instances, [frames for _, frames in rows], ds.synthetic_names())


def _file_split(db: str, features_dir: str, names: ObjectNames, role: str) -> dp.DownstreamSplit:
    if not db or not features_dir:
        raise ValueError(f"data.source='simbot' needs downstream.{role}_db and downstream.features_dir")
    instances = read_instances(db)
    missing = set(dp.missing_feature_files(instances, Path(features_dir)))
    if missing:
        logger.warning("%s: %d of %d instructions lack a feature file under %s and are left out",
                       db, len(missing), len(instances), features_dir)  # fmt: skip
    kept = [x for i, x in enumerate(instances) if i not in missing]
    if not kept:
        raise ValueError(f"{db}: no instruction has its feature files under {features_dir}")
    return dp.file_split(kept, Path(features_dir), names)


def _names(config: ml_collections.ConfigDict) -> ObjectNames:
    if config.downstream.arena_definitions:
        return ObjectNames.from_arena_definitions(config.downstream.arena_definitions)
    logger.warning("no downstream.arena_definitions: objects are named by their ids, and without "
                   "detector classes no positive example is turned into a negative")  # fmt: skip
    return ObjectNames()


def _split(config: ml_collections.ConfigDict, role: str) -> dp.DownstreamSplit:
    """The "train" or "valid" split of the configured source."""
    d, s = config.data, config.downstream
    if d.source == "generated_simbot":
        return generated_split(d.num_examples, d.seed) if role == "train" else generated_split(d.num_validation_examples, d.seed + 1)
    return _file_split(s[f"{role}_db"], s.features_dir, _names(config), role)


def _tokenizer(config, model_config: EmmaConfig, workdir: str, train: Callable[[], dp.DownstreamSplit]) -> Tokenizer:
    """`data.tokenizer`, or for generated data the one trained on the strings of `train()`."""
    variant = vocabulary.variant_for_size(model_config.vocab_size)
    if config.data.tokenizer:
        return load_tokenizer(config.data.tokenizer, variant)
    if config.data.source != "generated_simbot":
        raise ValueError("data.tokenizer must name a tokenizer (the released BPE folder or a sentencepiece .model)")

    def lines() -> list[str]:
        split = train()
        items = _items(config, split)
        examples = [dp.format_item(split, item, _TextOnly(), dp.FormatSettings(), None) for item in items]
        return [t for e in examples for t in (e.source_text, e.target_text)]

    return workdir_tokenizer(lines, workdir, variant)


def _items(config: ml_collections.ConfigDict, split: dp.DownstreamSplit) -> list[dp.DownstreamItem]:
    return dp.split_items(split.instances, split.names, config.downstream.tasks, config.downstream.max_frames)


def instruction_writer(config: ml_collections.ConfigDict) -> ds.InstructionWriter | None:
    """The paraphraser of `downstream.asset_synonyms` + `object_manifest`, or None without them."""
    s = config.downstream
    if not s.asset_synonyms and not s.object_manifest:
        return None
    if not (s.asset_synonyms and s.object_manifest and s.arena_definitions):
        raise ValueError("paraphrasing needs downstream.asset_synonyms, downstream.object_manifest and "
                         "downstream.arena_definitions together (emma_datasets' constants/simbot files)")
    words = ArenaWords.from_files(s.asset_synonyms, s.object_manifest)
    return ds.InstructionWriter(ds.Paraphraser(ObjectNames.from_arena_definitions(s.arena_definitions), words))


def warn_unparaphrased(split: dp.DownstreamSplit, writer: ds.InstructionWriter | None) -> None:
    """Say so when augmented instances keep their stored text for want of the arena's word tables."""
    count = sum(x.paraphrasable for x in split.instances)
    if writer is None and count:
        logger.warning("%d instructions are augmentations the original rewords in training; without "
                       "downstream.asset_synonyms and downstream.object_manifest they keep their stored text", count)


def format_settings(config: ml_collections.ConfigDict, writer: ds.InstructionWriter | None = None) -> dp.FormatSettings:
    s = config.downstream
    return dp.FormatSettings(
        max_text_tokens=s.max_text_tokens,
        max_target_tokens=s.max_target_tokens,
        shuffle_objects=s.shuffle_objects,
        negative_proba=s.negative_proba,
        missing_inventory_proba=tuple(s.missing_inventory_proba),
        temporal_masks=s.temporal_masks,
        writer=writer,
    )


def _buckets(config: ml_collections.ConfigDict, batch_size: int):
    s = config.downstream
    return dp.frame_buckets(s.bucket_frames, s.max_frames, batch_size, objects_per_frame=config.data.objects_per_frame,
                            text_length=s.max_text_tokens, target_length=s.max_target_tokens)  # fmt: skip


def downstream_datasets(
    config: ml_collections.ConfigDict, model_config: EmmaConfig, workdir: str, rows: slice, process_index: int, process_count: int
) -> tuple[dp.DownstreamBatches, EvalBatches]:
    """The training stream (this process's `rows` of each global batch) and the validation batches."""
    s, batch_size = config.downstream, config.train.batch_size
    train_split, valid_split = _split(config, "train"), _split(config, "valid")
    train_items, valid_items = _items(config, train_split), _items(config, valid_split)
    tokenizer = _tokenizer(config, model_config, workdir, lambda: train_split)
    writer = instruction_writer(config)
    warn_unparaphrased(train_split, writer)
    settings = format_settings(config, writer)  # the writer acts on the training stream only (it needs a random stream)
    weights = dp.sampling_weights(train_items, s.weight_temperature) if s.weighted_sampling else None
    train = dp.DownstreamBatches(
        train_split, train_items, tokenizer, settings, _buckets(config, batch_size),
        global_batch_size=batch_size, rows=rows, weights=weights, seed=config.data.seed,
    )  # fmt: skip
    validation = EvalBatches.unreferenced([
        batch
        for batch, _ in dp.ordered_batches(valid_split, valid_items, tokenizer, settings, _buckets(config, batch_size // process_count),
                                           process_index=process_index, process_count=process_count)  # fmt: skip
    ])
    logger.info(
        "downstream data (%s, %s vocabulary): %d training examples %s, %d validation examples in %d batches",
        config.data.source, tokenizer.variant, len(train_items), dict(collections.Counter(i.group for i in train_items)),
        len(valid_items), len(validation.batches),
    )  # fmt: skip
    return train, validation


def validation_examples(
    config: ml_collections.ConfigDict, model_config: EmmaConfig, workdir: str
) -> tuple[list[ds.DownstreamExample], Tokenizer, Callable[[Sequence[ds.DownstreamExample]], dict]]:
    """The validation examples of a run (unaugmented), its tokenizer, and a function collating a
    chunk of them into the smallest bucket of `train.batch_size` rows that holds it."""
    split = _split(config, "valid")
    items = _items(config, split)
    tokenizer = _tokenizer(config, model_config, workdir, lambda: _split(config, "train"))
    settings = format_settings(config)
    examples = [dp.format_item(split, item, tokenizer, settings, None) for item in items]
    buckets = _buckets(config, config.train.batch_size)

    def collate_chunk(chunk: Sequence[ds.DownstreamExample]) -> dict:
        shape = dp.bucket_for(buckets, max(len(e.encoded.scene_features) for e in chunk))
        return dp.collated(chunk, shape)

    return examples, tokenizer, collate_chunk
