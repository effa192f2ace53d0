"""The original's DTC prompts and the source texts built from them (reference §4)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from emma_jax import vocabulary
from emma_jax.data.sources.simbot import (
    ClarificationQA,
    InvalidSimBotInstanceError,
    ObjectNames,
    SimBotAction,
    SimBotInstance,
)

MAX_TEXT_TOKENS = 64  # the API tokenizer's model_max_length (reference §4)
EMPTY_INVENTORY = "empty"
# The original's TASK_TEMPLATES_MAP prompts: its training datasets draw one per example
# (random.choice), its API input builders always use the first.
ACTION_PROMPTS = (
    "Act according to the instruction: {instruction}",
    "Execute the instruction: {instruction}",
    "Follow the instruction: {instruction}",
)
GROUNDING_PROMPTS = ("Find the object: {caption}", "Locate the object: {caption}", "Pick the object: {caption}", "Select the object: {caption}")
ACTION_PROMPT, GROUNDING_PROMPT = ACTION_PROMPTS[0], GROUNDING_PROMPTS[0]
ROUTING_PROMPT = "Predict the system act: {instruction}"
ACT, SEARCH = "<act>", "<search>"
ONE_MATCH, NO_MATCH, TOO_MANY_MATCHES, MISSING_INVENTORY = vocabulary.CR_TOKENS[2:6]


def format_instruction(text: str) -> str:
    """End in a full stop unless it ends in `?` or `.`, collapse `..`, lowercase (the original's)."""
    if not text.endswith(("?", ".")):
        text = f"{text}."
    return text.replace("..", ".").lower()


def inventory_name(action: SimBotAction, names: ObjectNames) -> str:
    """Readable name of what the agent holds at an action, or `empty`."""
    return EMPTY_INVENTORY if action.inventory_object_id is None else names.readable(action.inventory_object_id)


def clarification_text(qa: ClarificationQA, *, instance_id: str) -> str:
    """`<<driver>> {question} <<commander>> {answer}` with the question lowercased."""
    if not qa.question.strip():
        raise InvalidSimBotInstanceError(f"instance {instance_id}: a clarification has no question")
    return f"<<driver>> {qa.question.lower()} <<commander>> {qa.answer}"


def draw_prompt(prompts: Sequence[str], rng: np.random.Generator | None) -> str:
    """One of `prompts` uniformly with `rng` (training), else the first (validation, the agent)."""
    return prompts[int(rng.integers(len(prompts)))] if rng is not None else prompts[0]


def action_source_text(instruction: str, inventory: str, clarification: ClarificationQA | None, *, instance_id: str,
                       prompt: str = ACTION_PROMPT) -> str:
    """The AE input: `act according to the instruction: inventory: X. <<commander>> ...` (or another of ACTION_PROMPTS)."""
    text = prompt.format(instruction=f"Inventory: {inventory}. <<commander>> {instruction}")
    if clarification is not None:
        text = f"{text}. {clarification_text(clarification, instance_id=instance_id)}"
    return format_instruction(text)


def routing_source_text(instruction: str, inventory: str) -> str:
    """The CR input; only the part after the prompt is lowercased, as in the original."""
    return ROUTING_PROMPT.format(instruction=format_instruction(f"Inventory: {inventory}. {instruction}"))


def grounding_source_text(instruction: str, inventory: str, prompt: str = GROUNDING_PROMPT) -> str:
    """The VG input: `find the object: inventory: X. <<commander>> ...` (or another of GROUNDING_PROMPTS)."""
    return format_instruction(prompt.format(caption=f"Inventory: {inventory}. <<commander>> {instruction}"))


def choose_clarification(instance: SimBotInstance, rng: np.random.Generator | None) -> ClarificationQA | None:
    """One necessary clarification (random with `rng`, else the first), or None."""
    candidates = instance.necessary_question_answers
    if not candidates:
        return None
    return candidates[int(rng.integers(len(candidates)))] if rng is not None else candidates[0]

