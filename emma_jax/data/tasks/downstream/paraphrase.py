"""Rewording synthetic one-action instructions, as the original's low-level paraphrasers do.

The rules follow emma_datasets' `simbot_utils/paraphrasers.py` (read, then written anew; its
behaviour is summarised in docs/downstream.md, "Paraphrasing"):

1. What the agent holds: actions that need a held object (break, clean, fill, place, pour) always
   get one, the others with probability 1/2, pickup never; each action draws from its own list
   (break: the hammer; clean: the plate; fill and pour: vessels; the rest: any pickable object).
2. A template family among those the object's attributes allow (plain; colour; location; colour
   and location, each only for the actions that use it), a template of the family, a verb.
3. The object's word: a synonym of its asset, except that an object with its own readable name
   ("Laser Monitor") keeps that name in the plain family.
4. Unless the verb takes no prefix ("where is"): "go " with probability 1/2 (never for goto),
   then "robot" or "now" with probability 0.05.
5. Per-action extras (below), then lowercase.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np

from emma_jax.data.sources.arena import ArenaWords
from emma_jax.data.sources.simbot import InvalidSimBotInstanceError, ObjectNames

PLAIN, COLOR, LOCATION, COLOR_LOCATION = "plain", "color", "location", "color_location"
FAMILY_TEMPLATES = {
    PLAIN: ("{verb} the {object}.",),
    COLOR: ("{verb} the {color} {object}.",),
    LOCATION: ("{verb} the {location} {object}.", "{verb} the {object} on your {location}."),
    COLOR_LOCATION: (
        "{verb} the {color} {location} {object}.",
        "{verb} the {location} {color} {object}.",
        "{verb} the {object} on your {location}.",
    ),
}
GO_PREFIX_PROBA, RARE_PREFIX_PROBA = 0.5, 0.05
RARE_PREFIXES = ("robot", "now")
ANY_PICKABLE = None  # a `Wording.held_choices` value: any pickable object of the manifest


@dataclasses.dataclass(frozen=True)
class Wording:
    """How one action type is reworded."""

    verbs: tuple[str, ...]
    families: frozenset[str] = frozenset({PLAIN, COLOR, LOCATION})
    unprefixed_verbs: tuple[str, ...] = ()  # verbs no prefix may precede
    needs_held_object: bool = False
    held_choices: tuple[str, ...] | None = ANY_PICKABLE  # () : the action never holds one


VESSELS = ("CoffeeMug_Yellow", "CoffeeMug_Boss", "CoffeePot_01", "Bowl_01")
WORDINGS = {
    "goto": Wording(
        ("go to", "go back to", "go towards", "move to", "move closer to", "navigate to", "get closer to",
         "move towards", "head to", "head towards", "approach"),
        families=frozenset({PLAIN, COLOR, LOCATION, COLOR_LOCATION}),
    ),
    "toggle": Wording(("toggle", "start", "activate", "fire", "turn on", "switch on", "turn off", "switch off",
                       "power up", "shut down", "power off")),
    "open": Wording(("open",)),
    "close": Wording(("close", "shut")),
    "pickup": Wording(("collect", "fetch", "get", "grab", "pick up", "take"), held_choices=()),
    "place": Wording(
        tuple(f"{verb} the {{held}} {preposition}" for verb, preposition in (
            ("leave", "in"), ("leave", "on"), ("place", "on"), ("place", "in"), ("put", "in"), ("put", "on"),
            ("put down", "on"), ("insert", "in"), ("set", "at"), ("set", "on"), ("deliver", "to"), ("deliver", "in"),
            ("deliver", "on"))) + ("put the {held} down on", "deliver it to", "deliver it in", "deliver it on", "deliver to"),
        needs_held_object=True,
    ),
    "break": Wording(("break", "break into pieces", "break to pieces", "crash", "crack", "shatter", "smash"),
                     needs_held_object=True, held_choices=("Hammer",)),
    "clean": Wording(("clean", "cleanse", "rinse", "soak", "sponge", "wash", "wipe"), families=frozenset({PLAIN}),
                     needs_held_object=True, held_choices=("FoodPlate_01",)),
    "pour": Wording(
        tuple(f"{verb} {article}{{pourable}}{source} {{preposition}}" for verb in ("pour", "put")
              for source in ("", " from the {held}") for article in ("", "the ", "some ")) + ("fill", "fill up"),
        needs_held_object=True,
        held_choices=VESSELS + ("MilkCarton_01", "CoffeeBeans_01", "Cereal_Box_01"),
    ),
    "fill": Wording(("fill", "fill up"), families=frozenset({PLAIN}), needs_held_object=True, held_choices=VESSELS),
    "scan": Wording(("scan", "examine", "survey", "study", "eye", "inspect")),
    "search": Wording(("find", "locate", "search for", "look for", "seek", "trace", "investigate the room for",
                       "explore the room for"), families=frozenset({PLAIN, COLOR}),
                      unprefixed_verbs=("where is", "do you see")),
}  # fmt: skip

# Per-action extras.
SINK, WATER, SINK_TO_WATER_PROBA = "KitchenCounterSink_01", "Water", 0.2  # toggle: "turn on the water"
PUT_DOWN_PROBA = 0.1  # place on one of PUT_DOWN_LABELS: a template without the receptacle
PUT_DOWN_LABELS = frozenset({
    "Counter Top", "Color Changer", "Counter", "Desk", "Everything's A Carrot Machine", "Embiggenator", "Gravity Pad",
    "Laser Shelf", "Freeze Ray Shelf", "Packing Box", "Table", "Cabinet", "Drawer", "Fridge", "Freezer",
})  # fmt: skip
PUT_DOWN_TEMPLATES = tuple(f"{verb}." for verb in (
    "leave the {held}", "leave down the {held}", "place the {held}", "put down the {held}", "put the {held} down",
    "set down the {held}", "set the {held} down"))  # fmt: skip
HAMMER_SUFFIX_PROBA, HAMMER_SUFFIX = 1 / 3, "with the hammer"
SINK_SUFFIX_PROBA = 0.5  # clean: "in the sink"; fill: one of FILL_SUFFIXES
FILL_SUFFIXES = ("with water", "with water from the sink", "in the sink")
POURABLES = {
    "Bowl_01": ("water", "milk", "cereal"),
    "Cereal_Box_01": ("cereal", "cereal", "cereal box"),
    "CoffeeMug_Boss": ("water", "coffee"),
    "CoffeeMug_Yellow": ("water", "coffee"),
    "CoffeePot_01": ("water", "coffee"),
    "CoffeeBeans_01": ("coffee beans", "beans"),
    "MilkCarton_01": ("milk",),
}
POUR_PREPOSITIONS = ("in", "into")


@dataclasses.dataclass(frozen=True)
class ObjectAttributes:
    """What an augmentation instance says about its target object (`object.attributes`)."""

    readable_name: str | None = None
    color: str | None = None
    location: str | None = None  # "left", "middle" or "right"

    @classmethod
    def from_payload(cls, raw: Mapping[str, Any] | None) -> "ObjectAttributes":
        raw = raw or {}
        return cls(raw.get("readable_name"), raw.get("color"), raw.get("location"))


def choice(rng: np.random.Generator, options: Sequence[Any]) -> Any:
    """One of `options`, uniformly."""
    return options[int(rng.integers(len(options)))]


def with_suffix(text: str, suffix: str) -> str:
    """`text` without its final full stop, then ` suffix`."""
    return f"{text.removesuffix('.')} {suffix}"


class Paraphraser:
    """Rewords one action of an instruction; `names` and `words` are the arena's tables."""

    def __init__(self, names: ObjectNames, words: ArenaWords):
        self.names, self.words = names, words

    def synonyms(self, object_id: str) -> tuple[str, ...]:
        """The synonyms of an object's asset; an asset the table lacks is an error naming it."""
        asset = self.names.asset(object_id)
        found = self.words.synonyms.get(asset)
        if found is None:
            raise InvalidSimBotInstanceError(f"asset {asset!r} (object {object_id!r}) has no entry in the asset synonyms "
                                             "(downstream.asset_synonyms)")
        return found

    def needs_held_object(self, action_type: str) -> bool:
        wording = WORDINGS.get(action_type.lower())
        return wording is not None and wording.needs_held_object

    def sample_held_object(self, action_type: str, rng: np.random.Generator) -> str | None:
        """What the agent holds for a reworded `action_type` (rule 1); None: nothing."""
        wording = WORDINGS.get(action_type.lower())
        if wording is None or not (wording.needs_held_object or rng.random() < 1 / 2):
            return None
        options = self.words.pickable if wording.held_choices is ANY_PICKABLE else wording.held_choices
        return choice(rng, options) if options else None

    def __call__(self, action_type: str, object_id: str, attributes: ObjectAttributes, held: str | None,
                 rng: np.random.Generator) -> str:  # fmt: skip
        """A new instruction for one action on `object_id`, the agent holding `held`."""
        kind = action_type.lower()
        if kind not in WORDINGS:
            raise InvalidSimBotInstanceError(f"action type {action_type!r} cannot be paraphrased; expected one of {sorted(WORDINGS)}")
        if WORDINGS[kind].needs_held_object and held is None:
            raise InvalidSimBotInstanceError(f"a {kind} paraphrase needs the object the agent holds")
        if kind in ("clean", "fill"):  # these name the held object, not the target
            object_id, attributes = held, ObjectAttributes(self.names.readable(held))
        if kind == "toggle" and object_id == SINK and rng.random() < SINK_TO_WATER_PROBA:
            object_id = WATER
        if kind == "place" and rng.random() < PUT_DOWN_PROBA and self.names.readable(object_id) in PUT_DOWN_LABELS:
            text = choice(rng, PUT_DOWN_TEMPLATES)
        else:
            text = self._templated(kind, object_id, attributes, rng)
        return self._extras(kind, text, held, rng).lower()

    def _templated(self, kind: str, object_id: str, attributes: ObjectAttributes, rng: np.random.Generator) -> str:
        """Rules 2-4."""
        wording = WORDINGS[kind]
        available = [PLAIN] + [
            family for family, present in ((COLOR, attributes.color), (LOCATION, attributes.location),
                                           (COLOR_LOCATION, attributes.color and attributes.location))
            if present and family in wording.families
        ]  # fmt: skip
        family = choice(rng, available)
        template = choice(rng, FAMILY_TEMPLATES[family])
        verb = choice(rng, wording.verbs + wording.unprefixed_verbs)
        text = template.format(verb=verb, object=self._object_word(object_id, family, rng), color=attributes.color,
                               location=attributes.location)  # fmt: skip
        if verb in wording.unprefixed_verbs:
            return text
        if kind != "goto" and rng.random() < GO_PREFIX_PROBA:
            text = f"go {text}"
        if rng.random() < RARE_PREFIX_PROBA:
            prefixes = RARE_PREFIXES + tuple(f"{p} use the hammer to" for p in RARE_PREFIXES) if kind == "break" else RARE_PREFIXES
            text = f"{choice(rng, prefixes)} {text}"
        return text

    def _object_word(self, object_id: str, family: str, rng: np.random.Generator) -> str:
        """Rule 3: a synonym, or in the plain family the object's own readable name if it has one."""
        readable = self.names.readable(object_id)
        if family == PLAIN and readable != self.names.label(object_id):
            return readable
        return choice(rng, self.synonyms(object_id))

    def _extras(self, kind: str, text: str, held: str | None, rng: np.random.Generator) -> str:
        if kind == "place":
            return text.format(held=choice(rng, self.synonyms(held)).lower())
        if kind == "break" and rng.random() < HAMMER_SUFFIX_PROBA and "hammer" not in text:
            return with_suffix(text, f"{HAMMER_SUFFIX}.")
        if kind == "clean" and rng.random() < SINK_SUFFIX_PROBA:
            return with_suffix(text, "in the sink.")
        if kind == "fill" and rng.random() < SINK_SUFFIX_PROBA:
            return with_suffix(text, choice(rng, FILL_SUFFIXES))
        if kind == "pour":
            if held not in POURABLES:
                raise InvalidSimBotInstanceError(f"a pour paraphrase needs a held vessel among {sorted(POURABLES)}, got {held!r}")
            pourable = choice(rng, POURABLES[held])
            text = text.format(pourable=pourable, held=choice(rng, self.synonyms(held)), preposition=choice(rng, POUR_PREPOSITIONS))
            return with_suffix(text, f"with {pourable}") if "fill " in text else text
        return text
