"""Action Execution (AE): the actions of an instruction as text, one frame per action."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from emma_jax import vocabulary
from emma_jax.data.batch import IGNORE_LABEL
from emma_jax.data.instances import Frame
from emma_jax.data.sources.simbot import (
    ACTION_TYPES,
    DIRECTION_ACTIONS,
    InvalidSimBotInstanceError,
    ObjectNames,
    SimBotAction,
    SimBotInstance,
    object_box,
)
from emma_jax.data.tasks.downstream.common import (
    ACTION_TASK,
    DownstreamExample,
    Tokenizer,
    encoded_example,
    match_region,
    object_mask,
    past_actions_end,
    select_frame,
    shuffled_frames,
    visual_arrays,
)
from emma_jax.data.tasks.downstream.instructions import InstructionWriter
from emma_jax.data.tasks.downstream.prompts import (
    ACTION_PROMPTS,
    MAX_TEXT_TOKENS,
    action_source_text,
    choose_clarification,
    draw_prompt,
    inventory_name,
)


def action_phrase(action: SimBotAction, frame_number: int, frame: Frame, names: ObjectNames, *, instance_id: str) -> str:
    """One action of the target, before lowercasing: `Pickup Apple <frame_token_2> <vis_token_5>.`"""
    if action.type not in ACTION_TYPES:
        raise InvalidSimBotInstanceError(f"instance {instance_id}: action {action.id} has unknown type {action.type!r}")
    if action.type in DIRECTION_ACTIONS:
        if "direction" not in action.data:
            raise InvalidSimBotInstanceError(f"instance {instance_id}: action {action.id} ({action.type}) has no direction")
        return f"{action.type} {action.data['direction']}."
    if action.object is None:
        raise InvalidSimBotInstanceError(
            f"instance {instance_id}: action {action.id} ({action.type}) has neither a direction nor an object"
        )
    if action.object_id is None:  # a room: {"officeRoom": "Lab1"}
        return f"{action.type} {next(iter(action.object.values()))}."
    tokens = f"{names.readable(action.object_id)} {vocabulary.frame_token(frame_number)}"
    region = match_region(object_box(object_mask(action, instance_id=instance_id)), frame)
    if region is not None:
        tokens = f"{tokens} {vocabulary.vis_token(region + 1)}"
    return f"{action.type} {tokens}."


def action_target_text(instance: SimBotInstance, frames: Sequence[Frame], names: ObjectNames) -> str:
    """All actions joined by spaces, the final one ending in ` <stop>.`, lowercased."""
    phrases = [
        action_phrase(a, k, f, names, instance_id=instance.instance_id)
        for k, (a, f) in enumerate(zip(instance.actions, frames), 1)
    ]
    if instance.actions[-1].final:
        phrases[-1] = f"{phrases[-1][:-1]} {vocabulary.STOP_TOKEN}."
    return " ".join(phrases).lower()


def action_group(action: SimBotAction) -> str:
    """The weighted sampler's group of an AE example: its last action's type, Goto split."""
    if action.type != "Goto":
        return action.type
    return "Goto-Room" if action.room is not None else "Goto-Object"


def action_prefixes(instance: SimBotInstance) -> list[SimBotInstance]:
    """One instance per action: actions[:k] for k = 1..K (the loss falls on action k)."""
    return [
        dataclasses.replace(instance, instance_id=f"{instance.instance_id}#{k}", actions=instance.actions[:k])
        for k in range(1, len(instance.actions) + 1)
    ]


def format_action_execution(
    instance: SimBotInstance,
    action_frames: Sequence[Sequence[Frame]],
    tokenizer: Tokenizer,
    names: ObjectNames,
    *,
    rng: np.random.Generator | None = None,
    shuffle_objects: bool = False,
    writer: InstructionWriter | None = None,
    temporal: bool = False,
    max_text_tokens: int = MAX_TEXT_TOKENS,
    max_target_tokens: int | None = None,
) -> DownstreamExample:
    """The AE example of an instruction: one frame per action (its `colorImageIndex` frame).

    `action_frames[i]` are the frames (colour images) of action i. With `shuffle_objects` the
    regions of every frame are permuted before numbering, and the target names the region's new
    visual token. `rng` also picks among several necessary clarifications and draws the prompt
    (ACTION_PROMPTS; the first without it). With `writer` an augmented instance first gets a new
    instruction and held object (`InstructionWriter.for_action_execution`).
    """
    iid = instance.instance_id
    if len(action_frames) != len(instance.actions):
        raise InvalidSimBotInstanceError(
            f"instance {iid}: {len(instance.actions)} actions but frames for {len(action_frames)}"
        )
    frames = [
        select_frame(fs, a.frame_index, instance_id=iid, action=a) for a, fs in zip(instance.actions, action_frames)
    ]
    frames = shuffled_frames(frames, rng, shuffle_objects)
    if writer is not None and rng is not None:
        instance = writer.for_action_execution(instance, rng)
    last = instance.actions[-1]
    clarification = choose_clarification(instance, rng)
    prompt = draw_prompt(ACTION_PROMPTS, rng)  # the last draw: the example's other draws stay as they were
    source = action_source_text(instance.instruction, inventory_name(last, names), clarification, instance_id=iid, prompt=prompt)
    target = action_target_text(instance, frames, names)
    separator_id = tokenizer.token_to_id(".")
    target_ids = tokenizer.encode(target, max_length=max_target_tokens)
    encoded = encoded_example(
        visual_arrays(frames, instance_id=iid),
        tokenizer.encode(source, max_length=max_text_tokens),
        target_ids,
        ACTION_TASK,
        temporal=temporal,
        separator_id=separator_id,
    )
    return DownstreamExample(
        encoded=encoded,
        source_text=source,
        target_text=target,
        instance_id=iid,
        group=action_group(last),
        label_start=past_actions_end(target_ids, separator_id),
        mission_type=instance.mission_type,
        object_name=names.readable(last.object_id) if last.object_id else last.room,
    )


def mask_past_action_labels(batch: dict[str, np.ndarray], label_starts: Sequence[int]) -> dict[str, np.ndarray]:
    """A copy of a collated batch with `labels[i, :label_starts[i]]` set to IGNORE_LABEL."""
    labels = batch["labels"].copy()
    for row, start in enumerate(label_starts):
        labels[row, :start] = IGNORE_LABEL
    return {**batch, "labels": labels}

