"""Visual Grounding (VG): the frame and region of a Search target, or `no {object}`."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from emma_jax import vocabulary
from emma_jax.data.instances import Frame
from emma_jax.data.sources.simbot import (
    InvalidSimBotInstanceError,
    ObjectNames,
    SimBotAction,
    SimBotInstance,
    object_box,
)
from emma_jax.data.tasks.downstream.common import (
    GROUNDING_TASK,
    DownstreamExample,
    Tokenizer,
    draw,
    match_region,
    negative_for,
    object_mask,
    one_frame_example,
    select_frame,
    shuffled_frames,
)
from emma_jax.data.tasks.downstream.instructions import InstructionWriter
from emma_jax.data.tasks.downstream.prompts import GROUNDING_PROMPTS, MAX_TEXT_TOKENS, draw_prompt, grounding_source_text, inventory_name


def grounding_object(action: SimBotAction, rng: np.random.Generator | None, *, instance_id: str) -> tuple[str, np.ndarray | None]:
    """(object id, normalised target box or None) of a Search or object action.

    A Search holds candidate ids and one pixel box each (`mask` None: the object is absent); its
    `selected_object` picks the target, else `rng` (or the first).
    """
    obj = action.object
    if obj is None or obj.get("id") is None:
        raise InvalidSimBotInstanceError(f"instance {instance_id}: action {action.id} ({action.type}) has no object to ground")
    if action.type != "Search":
        return obj["id"], object_box(object_mask(action, instance_id=instance_id))
    ids = list(obj["id"])
    selected = action.data.get("selected_object")
    if selected is not None:
        if selected["id"] not in ids:
            raise InvalidSimBotInstanceError(
                f"instance {instance_id}: selected object {selected['id']} is not among the Search candidates {ids}"
            )
        index = ids.index(selected["id"])
    else:
        index = int(rng.integers(len(ids))) if rng is not None else 0
    boxes = obj.get("mask")
    if boxes is None:
        return ids[index], None
    if index >= len(boxes):
        raise InvalidSimBotInstanceError(
            f"instance {instance_id}: Search target {index} ({ids[index]}) has no box; the action has {len(boxes)}"
        )
    return ids[index], object_box(boxes[index])


def format_visual_grounding(
    instance: SimBotInstance,
    frames: Sequence[Frame],
    tokenizer: Tokenizer,
    names: ObjectNames,
    *,
    rng: np.random.Generator | None = None,
    shuffle_objects: bool = False,
    negative_pool: Sequence[Frame] = (),
    negative_proba: float = 0.5,
    writer: InstructionWriter | None = None,
    temporal: bool = False,
    max_text_tokens: int = MAX_TEXT_TOKENS,
    max_target_tokens: int | None = None,
) -> DownstreamExample:
    """The VG example of an instruction's last action on its target frame (Search: frame 0).

    Target: `<frame_token_1> <vis_token_n> <stop>.` or `no {object} <stop>.`. With probability
    `negative_proba` (needs `rng`) a positive becomes a negative: the frame is swapped for one
    of `negative_pool` that has no region of the object's class. `rng` draws the prompt
    (GROUNDING_PROMPTS; the first without it). With `writer` (needs `rng`) an augmented Search
    gets a new instruction and held object (`InstructionWriter.for_search`).
    """
    iid = instance.instance_id
    action = instance.actions[-1]
    object_id, box = grounding_object(action, rng, instance_id=iid)
    name = names.readable(object_id)
    frame = select_frame(frames, action.frame_index, instance_id=iid, action=action)
    if box is not None and draw(rng, negative_proba):
        negative = negative_for(object_id, names, negative_pool, rng)
        if negative is not None:
            frame, box = negative, None
    (frame,) = shuffled_frames([frame], rng, shuffle_objects)
    region = match_region(box, frame) if box is not None else None
    if writer is not None and rng is not None and action.type == "Search":
        instance = writer.for_search(instance, object_id, rng, negative=region is None)
        action = instance.actions[-1]
    if region is None:
        target = f"no {name} {vocabulary.STOP_TOKEN}."
    else:
        target = f"{vocabulary.frame_token(1)} {vocabulary.vis_token(region + 1)} {vocabulary.STOP_TOKEN}."
    target = target.lower()
    source = grounding_source_text(instance.instruction, inventory_name(action, names), draw_prompt(GROUNDING_PROMPTS, rng))
    group = "search_negative" if region is None else "search_positive"
    return one_frame_example(instance, frame, source, target, GROUNDING_TASK, tokenizer, group=group, object_name=name.lower(),
                             temporal=temporal, max_text_tokens=max_text_tokens, max_target_tokens=max_target_tokens)

