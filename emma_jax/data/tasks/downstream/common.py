"""What the three DTC formatters share: the example type, the task names, frames -> arrays,
region matching and negatives, and the encoded tail every formatter ends with."""

from __future__ import annotations

import dataclasses
from typing import Protocol, Sequence

import numpy as np

from emma_jax import vocabulary
from emma_jax.data.batch import EncodedExample
from emma_jax.data.instances import Frame
from emma_jax.data.sources.simbot import InvalidSimBotInstanceError, ObjectNames, SimBotAction, SimBotInstance
from emma_jax.data.tasks.regions import match_boxes, visual_inputs

IOU_THRESHOLD = 0.5  # a region matches an object box when IoU > 0.5 (strictly)
NEGATIVE_TRIES = 64  # draws from the negative pool before an example stays positive
ROUTING_TASK = "contextual_routing"
ACTION_TASK = "action_execution"
GROUNDING_TASK = "downstream_visual_grounding"


class Tokenizer(Protocol):
    """The part of `emma_jax.data.tokenizer.Tokenizer` the formatters use."""

    def encode(self, text: str, *, add_special_tokens: bool = True, max_length: int | None = None) -> list[int]: ...

    def token_to_id(self, token: str) -> int: ...


@dataclasses.dataclass(frozen=True)
class DownstreamExample:
    """One formatted example: the encoded arrays plus the strings and groups around them.

    `label_start`: target positions before it carry no loss (the actions already taken, as
    the original's `mask_past_target_actions`); apply it with `mask_past_action_labels`.
    `group`: the weighted sampler's group (AE: last action type with Goto split into
    Goto-Room/Goto-Object; CR: the intent; VG: positive/negative).
    """

    encoded: EncodedExample
    source_text: str
    target_text: str
    instance_id: str
    group: str
    label_start: int = 0
    mission_type: str | None = None
    object_name: str | None = None


def match_region(box: np.ndarray, frame: Frame, threshold: float = IOU_THRESHOLD) -> int | None:
    """Index of the frame's region with the highest IoU with `box` if that IoU > threshold."""
    (best,), (matched,) = match_boxes(box, frame.boxes, threshold)
    return int(best) if matched else None


def shuffle_regions(frame: Frame, rng: np.random.Generator) -> Frame:
    """The frame with its regions permuted, so `<vis_token_n>` names a different region."""
    order = rng.permutation(frame.num_regions)
    return dataclasses.replace(
        frame,
        region_features=frame.region_features[order],
        boxes=frame.boxes[order],
        region_classes=frame.region_classes[order],
    )


def sample_negative_frame(
    pool: Sequence[Frame], class_index: int, rng: np.random.Generator, tries: int = NEGATIVE_TRIES
) -> Frame | None:
    """A frame of `pool` with no region of class `class_index`, or None after `tries` draws.

    Uniform draws until one lacks the class: uniform over such frames, and only the frames drawn
    are read, so `pool` may load its frames lazily (a split's feature files).
    """
    for _ in range(tries if len(pool) else 0):
        frame = pool[int(rng.integers(len(pool)))]
        if class_index not in set(np.asarray(frame.region_classes).tolist()):
            return frame
    return None


def visual_arrays(frames: Sequence[Frame], *, instance_id: str) -> dict[str, np.ndarray]:
    """Scene and object arrays of `frames` (`regions.visual_inputs`); bad frames name the instance."""
    try:
        return visual_inputs(frames, item=f"instance {instance_id}").arrays()
    except ValueError as error:
        raise InvalidSimBotInstanceError(str(error)) from None


def select_frame(frames: Sequence[Frame], index: int, *, instance_id: str, action: SimBotAction) -> Frame:
    if not 0 <= index < len(frames):
        raise InvalidSimBotInstanceError(
            f"instance {instance_id}: action {action.id} ({action.type}) targets colour image {index} "
            f"but has {len(frames)} frames"
        )
    return frames[index]


def past_actions_end(target_ids: Sequence[int], separator_id: int) -> int:
    """Target positions before this index belong to past actions (through the second-last `.`)."""
    positions = [i for i, t in enumerate(target_ids) if t == separator_id]
    return positions[-2] + 1 if len(positions) > 1 else 0


def _temporal_target_ids(target_ids: Sequence[int], separator_id: int, num_frames: int) -> np.ndarray:
    """Temporal id of each target token: 1 + the actions completed before it, at most F."""
    done = np.cumsum([0] + [int(t == separator_id) for t in target_ids[:-1]])
    return np.minimum(done + 1, num_frames).astype(np.int32)


def encoded_example(
    visual: dict[str, np.ndarray],
    text_ids: Sequence[int],
    target_ids: Sequence[int],
    task: str,
    *,
    temporal: bool,
    separator_id: int,
) -> EncodedExample:
    """Assemble an `EncodedExample`; with `temporal`, frame k has temporal id k (reference §3.7)."""
    extra = {}
    if temporal:
        frame_number = visual["object_frame_tokens"] - vocabulary.FIRST_FRAME_TOKEN_ID + 1
        extra = {
            "scene_temporal_ids": np.arange(1, len(visual["scene_frame_tokens"]) + 1, dtype=np.int32),
            "object_temporal_ids": frame_number.astype(np.int32),
            "target_temporal_ids": _temporal_target_ids(target_ids, separator_id, len(visual["scene_frame_tokens"])),
        }
    return EncodedExample(
        **visual,
        language_token_ids=np.asarray(text_ids, np.int32),
        target_token_ids=np.asarray(target_ids, np.int32),
        task=task,
        **extra,
    )


def shuffled_frames(frames: Sequence[Frame], rng: np.random.Generator | None, shuffle: bool) -> list[Frame]:
    if shuffle and rng is None:
        raise ValueError("shuffling regions needs an rng")
    return [shuffle_regions(f, rng) for f in frames] if shuffle else list(frames)


def draw(rng: np.random.Generator | None, proba: float) -> bool:
    return rng is not None and proba > 0 and float(rng.random()) < proba


def negative_for(object_id: str, names: ObjectNames, pool: Sequence[Frame], rng: np.random.Generator) -> Frame | None:
    class_index = names.class_index(object_id)
    return sample_negative_frame(pool, class_index, rng) if class_index is not None else None


def object_mask(action: SimBotAction, *, instance_id: str):
    obj = action.object or {}
    if obj.get("mask") is None:
        raise InvalidSimBotInstanceError(
            f"instance {instance_id}: action {action.id} ({action.type}) on {action.object_id} has no mask"
        )
    return obj["mask"]


def one_frame_example(
    instance: SimBotInstance,
    frame: Frame,
    source: str,
    target: str,
    task: str,
    tokenizer: Tokenizer,
    *,
    group: str,
    object_name: str | None,
    temporal: bool,
    max_text_tokens: int,
    max_target_tokens: int | None,
) -> DownstreamExample:
    """CR's and VG's tail: one frame, both texts tokenized (the target capped at
    `max_target_tokens`, default `max_text_tokens`), the example with its sampler group."""
    encoded = encoded_example(
        visual_arrays([frame], instance_id=instance.instance_id),
        tokenizer.encode(source, max_length=max_text_tokens),
        tokenizer.encode(target, max_length=max_target_tokens or max_text_tokens),
        task,
        temporal=temporal,
        separator_id=tokenizer.token_to_id("."),
    )
    return DownstreamExample(
        encoded=encoded,
        source_text=source,
        target_text=target,
        instance_id=instance.instance_id,
        group=group,
        mission_type=instance.mission_type,
        object_name=object_name,
    )
