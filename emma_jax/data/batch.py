"""The batch contract: what every producer of batches emits and every consumer reads.

A batch is a dict of fixed-shape numpy arrays (fixed per `BatchShape`, so jit compiles once
per bucket). Names are the model's keyword arguments plus training fields:

| key | shape | dtype | padding |
|---|---|---|---|
| scene_features | (B, F, scene_features_dim) | float32 | 0 |
| scene_coordinates | (B, F, 4) | float32 | 0 |
| scene_frame_tokens | (B, F) | int32 | PAD_ID |
| object_features | (B, N, object_features_dim) | float32 | 0 |
| object_coordinates | (B, N, 4) | float32 | 0 |
| object_frame_tokens | (B, N) | int32 | PAD_ID |
| visual_token_ids | (B, N) | int32 | PAD_ID |
| language_token_ids | (B, L) | int32 | PAD_ID |
| attention_mask | (B, S) or (B, S, S) | int32 | 0 |
| global_attention_mask | (B, S) | int32 | 0 |
| decoder_input_ids | (B, T) | int32 | PAD_ID |
| decoder_attention_mask | (B, T) | int32 | 0 |
| labels | (B, T) | int32 | IGNORE_LABEL (-100) |
| task_id | (B,) | int32 | -1 (a filler example with no labels) |
| decoder_encoder_attention_mask | (B, T, S) | int32 | 0; only with 3-D (temporal) masks |

Padding layout. S = F + N + L and the encoder sequence is the concatenation
[scene block (F) | object block (N) | text block (L)], each block padded on its own right, as the
original's collate pads each field to the batch maximum. Pads therefore sit *between* blocks,
and the Longformer window (±window/2 positions) is measured over this padded index: the same
example in a bucket with larger F or N sees a different neighbourhood, so buckets are chosen by
frame count (N = F × objects-per-frame) to keep inter-block padding small.

Masks, as the original builds them (reference §4): `attention_mask` is the concatenation of the
scene, object and text masks (1 = real); `global_attention_mask` is 1 exactly on real text
tokens. Targets are the tokenizer ids of `<s> … </s>`; `decoder_input_ids` is the target shifted
right with `decoder_start_token_id` (2) in front, as `shift_right(labels)`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from emma_jax import vocabulary

IGNORE_LABEL = -100
FILLER_TASK_ID = -1

# Every task a batch can hold, in the order of `task_id`: the pretraining tasks (paper §3), then
# the Dialog-guided Task Completion tasks.
PRETRAINING_TASK_NAMES: tuple[str, ...] = (
    "mlm",
    "itm",
    "captioning",
    "dense_captioning",
    "visual_grounding",
    "vqa",
    "relation_detection",
)
DOWNSTREAM_TASK_NAMES: tuple[str, ...] = (
    "contextual_routing",
    "action_execution",
    "downstream_visual_grounding",
)
TASK_NAMES: tuple[str, ...] = PRETRAINING_TASK_NAMES + DOWNSTREAM_TASK_NAMES + ("nlvr2",)  # ids: positions here

FLOAT_FIELDS = ("scene_features", "scene_coordinates", "object_features", "object_coordinates")


def task_id(name: str) -> int:
    """The `task_id` of a task name."""
    try:
        return TASK_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown task {name!r}; expected one of {TASK_NAMES}") from None


@dataclasses.dataclass(frozen=True)
class BatchShape:
    """Fixed array sizes of one bucket: examples, frames, objects, text and target tokens."""

    batch_size: int
    num_frames: int
    num_objects: int
    text_length: int
    target_length: int

    @property
    def encoder_length(self) -> int:
        return self.num_frames + self.num_objects + self.text_length


@dataclasses.dataclass(frozen=True)
class EncodedExample:
    """One tokenized example before padding: the unit between task functions and `collate`.

    Arrays are unpadded: f frames, n objects (all frames concatenated), l text and t target
    tokens. `target_token_ids` holds `<s> … </s>`. Temporal ids (0 pad, -1 text/history,
    k >= 1 future frame k) are set only for 3-D masks. `references` travel to evaluation, not
    into batches (see `pretraining.TaskOutput`).
    """

    scene_features: np.ndarray  # (f, scene_dim) float32
    scene_coordinates: np.ndarray  # (f, 4) float32
    scene_frame_tokens: np.ndarray  # (f,) int
    object_features: np.ndarray  # (n, object_dim) float32
    object_coordinates: np.ndarray  # (n, 4) float32
    object_frame_tokens: np.ndarray  # (n,) int
    visual_token_ids: np.ndarray  # (n,) int
    language_token_ids: np.ndarray  # (l,) int
    target_token_ids: np.ndarray  # (t,) int
    task: str
    scene_temporal_ids: np.ndarray | None = None  # (f,) int
    object_temporal_ids: np.ndarray | None = None  # (n,) int
    target_temporal_ids: np.ndarray | None = None  # (t,) int
    references: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def uses_temporal_masks(self) -> bool:
        return self.scene_temporal_ids is not None


def temporal_attention_mask(query_ids: np.ndarray, key_ids: np.ndarray) -> np.ndarray:
    """M[i, j] = 1 iff tid_j <= tid_i and both non-zero (reference §3.7)."""
    allowed = (key_ids[None, :] <= query_ids[:, None]) & (query_ids[:, None] != 0) & (key_ids[None, :] != 0)
    return allowed.astype(np.int32)


def _empty_batch(
    shape: BatchShape, *, scene_dim: int, object_dim: int, use_3d: bool, start_id: int
) -> dict[str, np.ndarray]:
    """A batch of filler rows: no real tokens, pad ids, ignored labels, task_id FILLER_TASK_ID."""
    b, f, n, l, t, s = (shape.batch_size, shape.num_frames, shape.num_objects, shape.text_length,
                        shape.target_length, shape.encoder_length)
    pad = vocabulary.PAD_ID
    batch = {
        "scene_features": np.zeros((b, f, scene_dim), np.float32),
        "scene_coordinates": np.zeros((b, f, 4), np.float32),
        "scene_frame_tokens": np.full((b, f), pad, np.int32),
        "object_features": np.zeros((b, n, object_dim), np.float32),
        "object_coordinates": np.zeros((b, n, 4), np.float32),
        "object_frame_tokens": np.full((b, n), pad, np.int32),
        "visual_token_ids": np.full((b, n), pad, np.int32),
        "language_token_ids": np.full((b, l), pad, np.int32),
        "attention_mask": np.zeros((b, s, s) if use_3d else (b, s), np.int32),
        "global_attention_mask": np.zeros((b, s), np.int32),
        "decoder_input_ids": np.full((b, t), pad, np.int32),
        "decoder_attention_mask": np.zeros((b, t), np.int32),
        "labels": np.full((b, t), IGNORE_LABEL, np.int32),
        "task_id": np.full((b,), FILLER_TASK_ID, np.int32),
    }
    batch["decoder_input_ids"][:, 0] = start_id
    if use_3d:
        batch["decoder_encoder_attention_mask"] = np.zeros((b, t, s), np.int32)
    return batch


def _check_fits(ex: EncodedExample, shape: BatchShape, index: int) -> None:
    sizes = {
        "scene_features": (len(ex.scene_features), shape.num_frames),
        "object_features": (len(ex.object_features), shape.num_objects),
        "language_token_ids": (len(ex.language_token_ids), shape.text_length),
        "target_token_ids": (len(ex.target_token_ids), shape.target_length),
    }
    for field, (size, limit) in sizes.items():
        if size > limit:
            raise ValueError(f"example {index} ({ex.task}): {field} has {size} entries, more than the bucket's {limit}")


def _fill_row(batch: dict[str, np.ndarray], i: int, ex: EncodedExample, shape: BatchShape, use_3d: bool) -> None:
    """Write example `ex` into row i of `batch`, each block left-aligned in its slot."""
    _check_fits(ex, shape, i)
    f, n, l, t = len(ex.scene_features), len(ex.object_features), len(ex.language_token_ids), len(ex.target_token_ids)
    for key in ("scene_features", "scene_coordinates", "scene_frame_tokens"):
        batch[key][i, :f] = getattr(ex, key)
    for key in ("object_features", "object_coordinates", "object_frame_tokens", "visual_token_ids"):
        batch[key][i, :n] = getattr(ex, key)
    batch["language_token_ids"][i, :l] = ex.language_token_ids
    text_start = shape.num_frames + shape.num_objects
    batch["global_attention_mask"][i, text_start : text_start + l] = 1

    batch["labels"][i, :t] = ex.target_token_ids
    shifted = ex.target_token_ids[: shape.target_length - 1]  # shift_right(labels)
    batch["decoder_input_ids"][i, 1 : 1 + len(shifted)] = shifted
    batch["decoder_attention_mask"][i, :t] = 1
    batch["task_id"][i] = task_id(ex.task)

    if not use_3d:
        batch["attention_mask"][i, :f] = 1
        batch["attention_mask"][i, shape.num_frames : shape.num_frames + n] = 1
        batch["attention_mask"][i, text_start : text_start + l] = 1
        return
    encoder_ids = np.zeros(shape.encoder_length, np.int64)
    encoder_ids[:f] = ex.scene_temporal_ids
    encoder_ids[shape.num_frames : shape.num_frames + n] = ex.object_temporal_ids
    encoder_ids[text_start : text_start + l] = -1  # real text tokens have temporal id -1
    target_ids = np.zeros(shape.target_length, np.int64)
    target_ids[:t] = ex.target_temporal_ids
    batch["attention_mask"][i] = temporal_attention_mask(encoder_ids, encoder_ids)
    batch["decoder_encoder_attention_mask"][i] = temporal_attention_mask(target_ids, encoder_ids)


def collate(
    examples: Sequence[EncodedExample],
    shape: BatchShape,
    *,
    decoder_start_token_id: int = vocabulary.EOS_ID,
) -> dict[str, np.ndarray]:
    """Pad `examples` into one batch of `shape`; missing rows become filler examples.

    Filler rows have no real tokens, labels all IGNORE_LABEL and task_id FILLER_TASK_ID, so they
    add nothing to the loss; they keep the batch size fixed at the end of an epoch.
    """
    if not examples:
        raise ValueError("cannot collate an empty list of examples")
    if len(examples) > shape.batch_size:
        raise ValueError(f"{len(examples)} examples do not fit a batch of {shape.batch_size}")
    temporal = {ex.uses_temporal_masks for ex in examples}
    if len(temporal) > 1:
        raise ValueError("a batch mixes examples with and without temporal ids")
    use_3d = temporal == {True}
    batch = filler_batch(examples[0], shape, decoder_start_token_id=decoder_start_token_id)
    for i, ex in enumerate(examples):
        _fill_row(batch, i, ex, shape, use_3d)
    return batch


def filler_batch(
    template: EncodedExample,
    shape: BatchShape,
    *,
    decoder_start_token_id: int = vocabulary.EOS_ID,
) -> dict[str, np.ndarray]:
    """A batch of filler rows only, with the keys and shapes `collate([template], shape)` has.

    For a process with nothing left to read while others still have examples (evaluation).
    """
    return _empty_batch(
        shape,
        scene_dim=template.scene_features.shape[-1],
        object_dim=template.object_features.shape[-1],
        use_3d=template.uses_temporal_masks,
        start_id=decoder_start_token_id,
    )


class IndexedBatches:
    """A stream whose k-th batch is `batch(k)`, a function of k alone; its position, stored in
    checkpoints, is {"next_batch": k}, so a resumed run reads on exactly."""

    next_batch: int = 0

    def batch(self, k: int) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def __iter__(self) -> "IndexedBatches":
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        batch = self.batch(self.next_batch)
        self.next_batch += 1
        return batch

    def state(self) -> dict[str, int]:
        return {"next_batch": self.next_batch}

    def restore(self, position: dict[str, int]) -> None:
        self.next_batch = int(position["next_batch"])

    def close(self) -> None:
        """Nothing runs in the background."""


@dataclasses.dataclass(frozen=True)
class EvalBatches:
    """A split read once for evaluation: its batches and, per batch and row, the references its
    generation metrics score against (`EncodedExample.references`; {} for filler rows and for
    tasks scored on their labels alone)."""

    batches: list[dict[str, np.ndarray]]
    references: list[list[Mapping[str, Any]]]

    @classmethod
    def of(cls, pairs: Iterable[tuple[dict[str, np.ndarray], list[Mapping[str, Any]]]]) -> "EvalBatches":
        """From `ordered_batches`' (batch, references) pairs."""
        batches, references = [], []
        for batch, refs in pairs:
            batches.append(batch)
            references.append(refs)
        return cls(batches, references)

    @classmethod
    def unreferenced(cls, batches: Sequence[dict[str, np.ndarray]]) -> "EvalBatches":
        """Batches scored on their labels alone."""
        return cls(list(batches), [[{}] * len(b["task_id"]) for b in batches])


def synthetic_examples(
    num_examples: int,
    shape: BatchShape,
    *,
    vocab_size: int = vocabulary.BASE_VOCAB_SIZE,
    scene_features_dim: int = 1024,
    object_features_dim: int = 2048,
    objects_per_frame: int | None = None,
    seed: int = 0,
) -> list[EncodedExample]:
    """Deterministic random examples that follow the contract (for tests and benchmarks)."""
    rng = np.random.default_rng(seed)
    per_frame = objects_per_frame or max(1, shape.num_objects // max(1, shape.num_frames))
    examples = []
    for i in range(num_examples):
        f = int(rng.integers(1, shape.num_frames + 1))
        n_per = [int(rng.integers(1, per_frame + 1)) for _ in range(f)]
        while sum(n_per) > shape.num_objects:
            n_per[int(np.argmax(n_per))] -= 1
        n = sum(n_per)
        boxes = np.sort(rng.uniform(0, 1, size=(n, 2, 2)), axis=1)  # (n, [min,max], [x,y])
        examples.append(
            EncodedExample(
                scene_features=rng.uniform(0, 2, size=(f, scene_features_dim)).astype(np.float32),
                scene_coordinates=np.tile(np.array([0, 0, 1, 1], np.float32), (f, 1)),
                scene_frame_tokens=np.array([vocabulary.frame_token_id(k + 1) for k in range(f)]),
                object_features=rng.uniform(0, 2, size=(n, object_features_dim)).astype(np.float32),
                object_coordinates=boxes.reshape(n, 4).astype(np.float32),
                object_frame_tokens=np.concatenate(
                    [np.full(c, vocabulary.frame_token_id(k + 1)) for k, c in enumerate(n_per)]
                ),
                visual_token_ids=np.concatenate([vocabulary.FIRST_VIS_TOKEN_ID + np.arange(c) for c in n_per]),
                language_token_ids=_random_sentence(rng, shape.text_length, vocab_size),
                target_token_ids=_random_sentence(rng, shape.target_length, vocab_size),
                task=PRETRAINING_TASK_NAMES[i % len(PRETRAINING_TASK_NAMES)],
            )
        )
    return examples


def _random_sentence(rng: np.random.Generator, max_length: int, vocab_size: int) -> np.ndarray:
    """`<s> w1 … wk </s>` with ordinary (non-special) token ids, 3 <= length <= max_length."""
    length = int(rng.integers(min(3, max_length), max_length + 1))
    words = rng.integers(vocabulary.NUM_SPECIAL_TOKENS, vocab_size, size=length - 2)
    return np.concatenate([[vocabulary.BOS_ID], words, [vocabulary.EOS_ID]])


def synthetic_batch(shape: BatchShape, *, seed: int = 0, **kwargs) -> dict[str, np.ndarray]:
    """One collated batch of `synthetic_examples`."""
    return collate(synthetic_examples(shape.batch_size, shape, seed=seed, **kwargs), shape)
