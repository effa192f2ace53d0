"""Instructions for CDF missions, written from their high-level keys as the original does.

A CDF (challenge definition format) instance has no human instruction; its mission carries a
key such as `action--pickup_target-object--Apple_01_from-receptacle--Fridge_01_from-receptacle-is-container-x7d2`.
The rules follow emma_datasets' `high_level_key_processor.py` (read, then written anew):

- Decoding: the last `-`-separated piece (a random suffix) is dropped; `target-object-is-ambiguous`
  is a flag wherever it stands; `--` separates a field name from its value, and `_` ends a value
  and starts the next field's name (asset ids keep their own `_`). A receptacle flagged
  `-is-container` becomes the `from-`/`to-container` instead.
- Wording: the action's templates (`interact`: the machine's), keeping those whose every slot has
  a value; an ambiguous target keeps only templates naming its colour. One template is drawn
  uniformly among those kept (the original formats them all and draws one: the same law); each
  object slot gets a synonym of its asset, and with probability 0.2 one of PREFIXES leads.

The templates are verb x phrase grids with the original's slots and verbs; their wording is ours.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Mapping

import numpy as np

from emma_jax.data.sources.simbot import InvalidSimBotInstanceError
from emma_jax.data.tasks.downstream.paraphrase import Paraphraser, choice

PREFIX_PROBA = 0.2
PREFIXES = ("i would like to", "i need to", "i need you to", "i am telling you to", "you should", "we need to",
            "let's", "can you", "could you", "okay", "okay now", "now", "please")  # fmt: skip
AMBIGUOUS_FLAG = "target-object-is-ambiguous"
FIELDS = (
    "action", "interaction-object", "target-object", "target-object-color", AMBIGUOUS_FLAG, "stacked-object",
    "stacked-object-color", "from-receptacle", "from-receptacle-color", "from-receptacle-is-container",
    "from-container", "to-receptacle", "to-receptacle-color", "to-receptacle-is-container", "to-container",
    "converted-object", "converted-object-color",
)  # fmt: skip
# Fields holding an object id: a template gets a synonym of its asset.
OBJECT_FIELDS = frozenset({"interaction-object", "target-object", "from-receptacle", "to-receptacle", "from-container",
                           "to-container", "converted-object", "stacked-object"})  # fmt: skip
ARENA_OBJECT_FIELDS = ("interaction-object", "target-object", "converted-object", "stacked-object")


def decode_key(key: str) -> dict[str, str | bool]:
    """The fields of a high-level key (FIELDS; flags are True; unknown fields are dropped)."""
    body = key.rsplit("-", 1)[0]
    fields: dict[str, str | bool] = {}
    if AMBIGUOUS_FLAG in body:
        fields[AMBIGUOUS_FLAG] = True
        body = body.replace(AMBIGUOUS_FLAG, "").replace("__", "_")
    parts = body.split("--")
    for index, part in enumerate(parts[1:], 1):  # parts[0] names the first field
        previous = parts[index - 1].rsplit("_", 1)[-1]  # the field this part's value belongs to
        if index < len(parts) - 1:
            value, _, name = part.rpartition("_")
            if value:
                fields[previous] = value
            fields[name] = True  # a flag, or a field whose value follows
        elif "-" in part:  # the last part: a value then a flag, or a flag alone
            value, _, name = part.rpartition("_")
            if value:
                fields[previous] = value
            fields[name] = True
        else:
            fields[previous] = part.rstrip("_")  # the ambiguity flag's removal can leave a trailing "_"
    if not isinstance(fields.get("action"), str):
        raise InvalidSimBotInstanceError(f"high-level key {key!r} has no action (expected 'action--<name>_...')")
    for side in ("from", "to"):
        if fields.get(f"{side}-receptacle-is-container") is True and isinstance(fields.get(f"{side}-receptacle"), str):
            fields[f"{side}-container"] = fields.pop(f"{side}-receptacle")
    return {k: v for k, v in fields.items() if k in FIELDS}


def _grid(verbs: tuple[str, ...], phrases: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(f"{verb} {phrase}" for verb in verbs for phrase in phrases)


def _both(*phrases: str) -> tuple[str, ...]:
    """Each phrase with the target as `{target}` and as `{target_color} {target}`."""
    return tuple(p.replace("{obj}", o) for p in phrases for o in ("{target_object}", "{target_object_color} {target_object}"))


_REPAIR = _grid(("fix", "repair", "restore"), _both("the {obj}", "the broken {obj}", "the {obj} using the {machine}",
                                                    "the broken {obj} using the {machine}"))  # fmt: skip
_CONVERT = _grid(("change", "convert", "turn"), _both(
    "the {obj} into a {converted_object}", "the {obj} back into a {converted_object}",
    "the {obj} to a {converted_object_color} {converted_object} using the {machine}",
    "the {obj} into a {converted_object} using the {machine}"))  # fmt: skip
TEMPLATES: Mapping[str, tuple[str, ...]] = {
    "pickup": _grid(("collect", "fetch", "get", "grab", "pick", "retrieve"), _both(
        "the {obj} from inside the {from_container}", "the {obj} from the {from_container}",
        "the {obj} from the {from_receptacle}") + (
        "the {target_object} with a {stacked_object} on it",
        "the {target_object} with a {stacked_object_color} {stacked_object} on it",
        "the {target_object} that has a {stacked_object} on it", "the {stacked_object} on a {target_object}")),
    "place": _grid(("leave", "place", "put", "set"), _both(
        "the {obj} in the {to_container}", "the {obj} inside the {to_container}",
        "the {obj} inside the {to_receptacle_color} {to_container}", "the {obj} on the {to_receptacle}",
        "the {obj} on the {to_receptacle_color} {to_receptacle}")) + (
        "return the {target_object} to the {to_receptacle}",
        "return the {target_object} to the {to_receptacle_color} {to_receptacle}"),
    "pour": _grid(("pour", "put"), tuple(f"{article}{{target_object}}{where}" for article in ("", "the ")
                                         for where in ("", " in the {to_receptacle}", " into the {to_receptacle}",
                                                       " on the {to_receptacle}"))),
    "fill": _grid(("fill", "fill up"), _both("the {obj}", "the {obj} in the {interaction_object}", "the {obj} with water",
                                             "the {obj} with water from the {interaction_object}")) + _both(
        "put water from the {interaction_object} into the {obj}", "use the {interaction_object} to fill the {obj}"),
    "clean": _grid(("clean", "rinse", "rinse off", "wash", "wash off"), _both(
        "the {obj} in the {interaction_object}", "the dirty {obj} in the {interaction_object}")) + _both(
        "make the dirty {obj} clean", "use the {interaction_object} to clean up the {obj}"),
    "break": _grid(("break", "smash", "destroy", "crush", "shatter"), _both(
        "the {obj}", "the {obj} into pieces", "the {obj} with the hammer")) + _both(
        "hit the {obj} with the hammer", "use the hammer to break the {obj}", "use the hammer to smash the {obj}"),
}  # fmt: skip
INTERACT_TEMPLATES: Mapping[str, tuple[str, ...]] = {
    "YesterdayMachine_01": _REPAIR + _both("use the {machine} to repair the {obj}"),
    "YesterdayMachine_01_from_Carrot": _CONVERT + ("use the {machine} to turn the {target_object} into a {converted_object}",),
    "CoffeeUnMaker_01": _grid(("use the {machine} to", "activate the {machine} to"), _grid(
        ("turn", "change"), ("the coffee into {coffee_beans}", "the {target_object} into {coffee_beans}"))) + (
        "turn the coffee into {coffee_beans} by using the {machine}",),
    "EAC_Machine": _grid(("turn", "convert", "change"), ("the {target_object} into a carrot",)) + _grid(
        ("activate the {machine} to", "operate the {machine} to"),
        ("turn the {target_object} into a carrot", "create a carrot from the {target_object}")) + (
        "make a carrot using the {machine}", "operate the {machine} on the {target_object}"),
    "Microwave_01": _grid(("heat", "warm", "defrost"), ("the {target_object} using the {machine}",)) + _grid(
        ("use the {machine} to", "activate the {machine} to"), ("heat the {target_object}", "warm the {target_object}")),
    "Printer_3D": _grid(("make", "create", "print"), ("a {target_object} using the {machine}",)) + _grid(
        ("use the {machine} to", "activate the {machine} to"), ("print the {target_object}", "make the {target_object}")),
    "ColorChangerStation": _grid(("paint", "make", "turn"), (
        "the {target_object} {converted_object_color}", "the {target_object} {converted_object_color} using the {machine}")) + (
        "change the color of the {target_object} to {converted_object_color}",
        "use the {machine} to change the color of the {target_object} to {converted_object_color}"),
}  # fmt: skip
# Slots filled from fixed assets' synonyms rather than from the key.
FIXED_SLOTS = {"coffee_beans": "CoffeeBeans_01"}
_SLOT = re.compile(r"\{(\w+)\}")


@dataclasses.dataclass(frozen=True)
class HighLevelInstructions:
    """Writes instructions for CDF keys with the arena's synonyms (`paraphraser`'s tables)."""

    paraphraser: Paraphraser

    def templates(self, fields: Mapping[str, str | bool], *, key: str) -> tuple[str, ...]:
        action = fields["action"]
        if action == "interact":
            machine = fields.get("interaction-object")
            if machine == "YesterdayMachine_01" and fields.get("target-object") == "Carrot_01":
                machine = "YesterdayMachine_01_from_Carrot"
            found = INTERACT_TEMPLATES.get(machine)
            if found is None:
                raise InvalidSimBotInstanceError(f"high-level key {key!r}: no templates for machine {machine!r}; "
                                                 f"expected one of {sorted(INTERACT_TEMPLATES)}")
            return found
        if action not in TEMPLATES:
            raise InvalidSimBotInstanceError(f"high-level key {key!r}: no templates for action {action!r}; "
                                             f"expected one of {sorted(TEMPLATES) + ['interact']}")
        return TEMPLATES[action]

    def slot_options(self, fields: Mapping[str, str | bool], *, key: str) -> dict[str, tuple[str, ...]]:
        """Slot name -> the words it may take (object slots: their synonyms; colours: the value)."""
        names = self.paraphraser.names
        for field in ARENA_OBJECT_FIELDS:
            value = fields.get(field)
            if isinstance(value, str) and value not in names.asset_to_label:
                raise InvalidSimBotInstanceError(f"high-level key {key!r}: {field} {value!r} is not an arena asset "
                                                 "(downstream.arena_definitions)")
        options = {
            field.replace("-", "_"): self.paraphraser.synonyms(value) if field in OBJECT_FIELDS else (value,)
            for field, value in fields.items() if isinstance(value, str) and field != "action"
        }  # fmt: skip
        known = self.paraphraser.words.synonyms
        options.update({slot: known[asset] for slot, asset in FIXED_SLOTS.items() if asset in known})
        if isinstance(fields.get("interaction-object"), str):
            options["machine"] = options["interaction_object"]
        return options

    def usable_templates(self, key: str) -> tuple[tuple[str, ...], dict[str, tuple[str, ...]]]:
        """The templates a key may be worded by, and the options of their slots."""
        fields = decode_key(key)
        options = self.slot_options(fields, key=key)
        usable = tuple(
            t for t in self.templates(fields, key=key)
            if all(slot in options for slot in _SLOT.findall(t))
            and not (fields.get(AMBIGUOUS_FLAG) and "{target_object_color}" not in t)
        )  # fmt: skip
        if not usable:
            raise InvalidSimBotInstanceError(f"high-level key {key!r}: no template of action {fields['action']!r} "
                                             f"has all its slots among {sorted(options)}")
        return usable, options

    def __call__(self, key: str, rng: np.random.Generator) -> str:
        """One instruction for `key`."""
        usable, options = self.usable_templates(key)
        template = choice(rng, usable)
        text = _SLOT.sub(lambda m: choice(rng, options[m.group(1)]), template).lower()
        return f"{choice(rng, PREFIXES)} {text}" if rng.random() < PREFIX_PROBA else text
