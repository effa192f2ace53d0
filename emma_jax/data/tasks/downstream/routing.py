"""Contextual Routing (CR): the system act of an instruction, `<act>` or `<search>` × match."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from emma_jax.data.instances import Frame
from emma_jax.data.sources.simbot import (
    QUESTION_DISAMBIGUATION,
    QUESTION_LOCATION,
    ObjectNames,
    SimBotInstance,
)
from emma_jax.data.tasks.downstream.common import (
    ROUTING_TASK,
    DownstreamExample,
    Tokenizer,
    draw,
    negative_for,
    one_frame_example,
    select_frame,
    shuffled_frames,
)
from emma_jax.data.tasks.downstream.grounding import grounding_object
from emma_jax.data.tasks.downstream.instructions import InstructionWriter
from emma_jax.data.tasks.downstream.prompts import (
    ACT,
    EMPTY_INVENTORY,
    MAX_TEXT_TOKENS,
    MISSING_INVENTORY,
    NO_MATCH,
    ONE_MATCH,
    SEARCH,
    TOO_MANY_MATCHES,
    inventory_name,
    routing_source_text,
)

# Question targets the original never turns into a clarification label.
UNROUTED_QUESTION_TARGETS = frozenset({"water", "door", "office", "room"})
# The actions the original's paraphraser always gives a held object (`requires_inventory`): the
# ones its CR data turns into `<missing_inventory>` examples.
INVENTORY_ACTIONS = frozenset({"Break", "Clean", "Fill", "Place", "Pour"})
QUESTION_ROUTES = {QUESTION_LOCATION: ACT + NO_MATCH, QUESTION_DISAMBIGUATION: ACT + TOO_MANY_MATCHES}


def can_miss_inventory(instance: SimBotInstance, *, negative: bool) -> bool:
    """May the example become `<missing_inventory>`? A synthetic, unambiguous one-action
    instruction whose action needs the object the agent holds, or a CDF instance holding one in
    a positive example (the original's rules)."""
    (first, *rest) = instance.actions
    if first.inventory_object_id is None:
        return False
    if instance.cdf_augmentation:
        return not negative
    return instance.synthetic and not instance.ambiguous and not rest and first.type in INVENTORY_ACTIONS


def routing_target(instance: SimBotInstance, names: ObjectNames) -> str:
    """The CR label of an instruction, before lowercasing (rules in docs/downstream.md)."""
    first = instance.actions[0]
    if first.type == "Search":
        object_id, box = grounding_object(first, None, instance_id=instance.instance_id)
        return f"{SEARCH}{NO_MATCH if box is None else ONE_MATCH} {names.readable(object_id)}"
    if instance.synthetic and instance.ambiguous:
        return _with_object(ACT + TOO_MANY_MATCHES, names.label(first.object_id) if first.object_id else None)
    questions = instance.necessary_question_answers
    if questions:
        qa = questions[0]
        route = QUESTION_ROUTES.get(qa.question_type)
        if route is not None and qa.question_target not in UNROUTED_QUESTION_TARGETS:
            return _with_object(route, qa.question_target)
    return _with_object(ACT + ONE_MATCH, names.readable(first.object_id) if first.object_id else None)


def _with_object(intent: str, object_name: str | None) -> str:
    return f"{intent} {object_name}" if object_name else intent


def routing_intent(target: str) -> str:
    """The intent tokens of a CR label: `<act><one_match>` of `<act><one_match> apple`."""
    return target.split(" ", 1)[0]


def format_contextual_routing(
    instance: SimBotInstance,
    frames: Sequence[Frame],
    tokenizer: Tokenizer,
    names: ObjectNames,
    *,
    rng: np.random.Generator | None = None,
    shuffle_objects: bool = False,
    negative_pool: Sequence[Frame] = (),
    negative_proba: float = 0.5,
    missing_inventory_proba: tuple[float, float] = (0.0, 0.0),
    writer: InstructionWriter | None = None,
    temporal: bool = False,
    max_text_tokens: int = MAX_TEXT_TOKENS,
    max_target_tokens: int | None = None,
) -> DownstreamExample:
    """The CR example of an instruction on one frame of its first action.

    `frames` are the first action's colour images; the example sees its target frame, or frame 0
    for a `<no_match>` label. With probability `negative_proba` (needs `rng`) an
    `<act><one_match> X` object interaction becomes `<act><no_match> X` on a frame of
    `negative_pool` with no region of X's class. A synthetic instance whose first action needs
    a held object (`INVENTORY_ACTIONS`) and holds one then becomes, with probability
    `missing_inventory_proba[0]` after a positive and `[1]` after a negative,
    `<act><missing_inventory> {held object}` with `Inventory: empty.` in the source. The target
    is cut at `max_target_tokens` (default `max_text_tokens`, the original's one tokenizer limit).
    With `writer` (needs `rng`) augmented instances get a new instruction and held object first
    (`InstructionWriter`).
    """
    iid = instance.instance_id
    first = instance.actions[0]
    target = routing_target(instance, names)
    frame_index = 0 if NO_MATCH in target else first.frame_index
    frame = select_frame(frames, frame_index, instance_id=iid, action=first)
    if target.startswith(ACT + ONE_MATCH) and first.is_object_interaction and draw(rng, negative_proba):
        negative_frame = negative_for(first.object_id, names, negative_pool, rng)
        if negative_frame is not None:
            frame, target = negative_frame, _with_object(ACT + NO_MATCH, names.readable(first.object_id))
    negative = NO_MATCH in target
    if writer is not None and rng is not None:
        if first.type == "Search":
            instance = writer.for_search(instance, grounding_object(first, None, instance_id=iid)[0], rng, negative=negative)
        else:
            instance = writer.for_routing(instance, rng, negative=negative)
        first = instance.actions[0]
    inventory = inventory_name(first, names)
    if target.startswith((ACT + ONE_MATCH, ACT + NO_MATCH)) and can_miss_inventory(instance, negative=negative):
        if draw(rng, missing_inventory_proba[negative]):
            target, inventory = f"{ACT}{MISSING_INVENTORY} {inventory}", EMPTY_INVENTORY
    (frame,) = shuffled_frames([frame], rng, shuffle_objects)
    target = target.lower()
    source = routing_source_text(instance.instruction, inventory)
    object_name = target.split(" ", 1)[1] if " " in target else None
    return one_frame_example(instance, frame, source, target, ROUTING_TASK, tokenizer, group=routing_intent(target),
                             object_name=object_name, temporal=temporal, max_text_tokens=max_text_tokens,
                             max_target_tokens=max_target_tokens)

