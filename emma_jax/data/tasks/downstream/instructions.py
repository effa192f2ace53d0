"""Which instruction an augmented instance shows, per task, as the original's DTC datasets choose.

Human instructions keep their text. For the others (the original's `paraphrasable` instances):

- CDF instances: an instruction written from the mission's high-level key (every task).
- AE: a vision-augmentation instance's one action reworded, with a freshly drawn held object.
- CR: a synthetic unambiguous instruction reworded, with a freshly drawn held object; for a
  `<no_match>` example the object's location is left out (the object is not in the frame). An
  ambiguous one keeps its text and draws a held object.
- CR and VG on Search: the chosen Search object reworded as a search, location left out for a
  negative, the held object drawn as for a search.

Each rewrite returns a new instance (instruction, and the acting action's `inventory_object_id`);
validation and the agent never rewrite (no random stream), as our prompts.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from emma_jax.data.sources.simbot import SimBotAction, SimBotInstance
from emma_jax.data.tasks.downstream.high_level import HighLevelInstructions
from emma_jax.data.tasks.downstream.paraphrase import ObjectAttributes, Paraphraser


def _with_action(instance: SimBotInstance, index: int, action: SimBotAction, instruction: str) -> SimBotInstance:
    actions = list(instance.actions)
    actions[index] = action
    return dataclasses.replace(instance, instruction=instruction, actions=tuple(actions))


def _attributes(raw: Mapping | None, fallback_name: str, *, include_location: bool) -> ObjectAttributes:
    attributes = ObjectAttributes.from_payload(raw)
    if attributes.readable_name is None:
        attributes = dataclasses.replace(attributes, readable_name=fallback_name)
    return attributes if include_location else dataclasses.replace(attributes, location=None)


def search_attributes(action: SimBotAction, object_id: str) -> Mapping | None:
    """The attributes a Search gives its object: `selected_object`'s, else the candidate's own."""
    selected = action.data.get("selected_object")
    if selected is not None:
        return selected.get("attributes")
    candidates, attributes = list(action.object.get("id", ())), action.object.get("attributes")
    if isinstance(attributes, list) and object_id in candidates and candidates.index(object_id) < len(attributes):
        return attributes[candidates.index(object_id)]
    return None


@dataclasses.dataclass(frozen=True)
class InstructionWriter:
    """The original's instruction augmentations for training examples."""

    paraphraser: Paraphraser

    @property
    def high_level(self) -> HighLevelInstructions:
        return HighLevelInstructions(self.paraphraser)

    def _cdf(self, instance: SimBotInstance, rng: np.random.Generator) -> SimBotInstance:
        return dataclasses.replace(instance, instruction=self.high_level(instance.cdf_highlevel_key, rng))

    def _reworded(self, instance: SimBotInstance, index: int, rng: np.random.Generator, *, include_location: bool) -> SimBotInstance:
        """Action `index` reworded, the agent holding a freshly drawn object (no object: unchanged)."""
        action = instance.actions[index]
        if action.object_id is None:
            return instance
        names = self.paraphraser.names
        held = self.paraphraser.sample_held_object(action.type, rng)
        attributes = _attributes(action.object.get("attributes"), names.label(action.object_id), include_location=include_location)
        text = self.paraphraser(action.type, action.object_id, attributes, held, rng)
        return _with_action(instance, index, dataclasses.replace(action, inventory_object_id=held), text)

    def for_action_execution(self, instance: SimBotInstance, rng: np.random.Generator) -> SimBotInstance:
        if not instance.paraphrasable:
            return instance
        if instance.cdf_augmentation:
            return self._cdf(instance, rng)
        if instance.vision_augmentation:
            return self._reworded(instance, len(instance.actions) - 1, rng, include_location=True)
        return instance

    def for_routing(self, instance: SimBotInstance, rng: np.random.Generator, *, negative: bool) -> SimBotInstance:
        """CR on an object action; `negative`: the example became `<no_match>`."""
        if not instance.paraphrasable:
            return instance
        if instance.cdf_augmentation:
            return self._cdf(instance, rng)
        first = instance.actions[0]
        if instance.ambiguous:  # `<too_many_matches>`: the stored text, a freshly drawn held object
            held = self.paraphraser.sample_held_object(first.type, rng)
            return _with_action(instance, 0, dataclasses.replace(first, inventory_object_id=held), instance.instruction)
        return self._reworded(instance, 0, rng, include_location=not negative)

    def for_search(self, instance: SimBotInstance, object_id: str, rng: np.random.Generator, *, negative: bool) -> SimBotInstance:
        """CR or VG on a Search for `object_id`; `negative`: the object is not in the frame."""
        if instance.cdf_augmentation:
            return self._cdf(instance, rng)
        if not instance.paraphrasable:
            return instance
        index = len(instance.actions) - 1
        action = instance.actions[index]
        names = self.paraphraser.names
        attributes = _attributes(search_attributes(action, object_id), names.label(object_id), include_location=not negative)
        held = self.paraphraser.sample_held_object("search", rng)
        text = self.paraphraser("search", object_id, attributes, held, rng)
        return _with_action(instance, index, dataclasses.replace(action, inventory_object_id=held), text)
