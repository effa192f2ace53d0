"""Reader for the original's Alexa Arena (SimBot) instruction databases, and the mask rules.

A database is SQLite `dataset(data_id, example_id, data)`; `data` is JSON (xz-compressed in
some rows, sometimes JSON inside a JSON string). Each row is one instruction of a mission with
the expert actions it covers (`emma_datasets` `SimBotInstructionInstance`). Frame features are
not in the database: an action's features live in `{mission_id}_action{id}.pt`, and the frame
it acts on is its object's `colorImageIndex` (0 without one).

Object masks are run-length lists `[[start, length], ...]` over the row-major 300x300 frame, or
an `[x1, y1, x2, y2]` pixel box; `object_box` turns either into a normalised xyxy box exactly as
the original does (docs/downstream.md, "Masks to boxes").
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from emma_jax.data.instances import Frame, InvalidInstanceError
from emma_jax.data.sources.instance_db import frame_from_features, load_feature_file
from emma_jax.data.sources.sqlite_rows import decode_json_row, iter_rows

ARENA_IMAGE_SIZE = 300  # width = height of every arena frame (arena_definitions.json)

DIRECTION_ACTIONS = frozenset({"Look", "Move", "Rotate", "Turn"})
# Every action type of the arena (arena_definitions `action_list`) plus the synthetic Search.
ACTION_TYPES = frozenset(
    {
        "Break", "Burn", "CameraChange", "Clean", "Close", "Examine", "Fill", "Goto", "Look",
        "Move", "Open", "Pickup", "Place", "Pour", "Rotate", "Scan", "Throw", "Toggle", "Turn",
        "Use", "Use2", "Search",
    }
)  # fmt: skip
# Mission types as they appear in mission ids ("1090758_Break_Object_CoffeeMug_..."), the
# categories of the paper's per-mission tables.
MISSION_TYPES = (
    "Break_Object", "Clean_and_Deliver", "Color_and_Deliver", "Fill_and_Deliver",
    "Freeze_and_Deliver", "Heat_and_Deliver", "Insert_in_Device", "Pickup_and_Deliver",
    "Pour_into_Container", "Repair_and_Deliver", "Scan_Object", "Toggle",
)  # fmt: skip
# Action types the original's paraphrasers reword (emma_datasets `ParaphrasableActions`).
PARAPHRASABLE_ACTIONS = frozenset(
    {"goto", "toggle", "open", "close", "pickup", "place", "search", "pour", "fill", "clean", "scan", "break"}
)
QUESTION_LOCATION = "where is"
QUESTION_DISAMBIGUATION = "which+instruction_noun"


class InvalidSimBotInstanceError(ValueError):
    """A SimBot row breaks the schema; the message names the instance."""


@dataclasses.dataclass(frozen=True)
class ClarificationQA:
    """A clarification question of the driver and the commander's answer."""

    question: str
    answer: str
    necessary: bool
    question_type: str | None = None  # "where is", "which+instruction_noun", "what does", ...
    question_target: str | None = None


@dataclasses.dataclass(frozen=True)
class SimBotAction:
    """One expert action; `data` is the per-type payload (`action["goto"]`, `action["look"]`...)."""

    id: int
    type: str
    color_images: tuple[str, ...]
    data: Mapping[str, Any]
    inventory_object_id: str | None = None
    final: bool = False

    @property
    def object(self) -> Mapping[str, Any] | None:
        """The `object` entry of the payload (target object or room), if any."""
        return self.data.get("object")

    @property
    def object_id(self) -> str | None:
        obj = self.object
        return obj.get("id") if obj is not None else None

    @property
    def room(self) -> str | None:
        """The room of a room navigation (`{"officeRoom": "Lab1"}`), else None."""
        obj = self.object
        return obj.get("officeRoom") if obj is not None else None

    @property
    def frame_index(self) -> int:
        """Which of the action's colour images it acts on (the original's target frame)."""
        obj = self.object
        return int(obj.get("colorImageIndex", 0)) if obj is not None else 0

    @property
    def is_object_interaction(self) -> bool:
        """An action on an object (not Search/Examine/Look, not a room)."""
        return self.type not in {"Search", "Examine", "Look"} and self.object_id is not None


@dataclasses.dataclass(frozen=True)
class SimBotInstance:
    """One instruction of a mission with the actions it covers."""

    instance_id: str
    mission_id: str
    annotation_id: str
    instruction_id: str
    instruction: str
    actions: tuple[SimBotAction, ...]
    question_answers: tuple[ClarificationQA, ...] = ()
    synthetic: bool = False
    ambiguous: bool = False
    vision_augmentation: bool = False
    cdf_augmentation: bool = False
    cdf_highlevel_key: str | None = None  # the CDF mission's high-level key (a CDF instance's only text source)

    @property
    def paraphrasable(self) -> bool:
        """The original's `paraphrasable`: a CDF instance, or a synthetic one-action instruction
        of a paraphrasable type that is not a room navigation."""
        if self.cdf_augmentation:
            return True
        (first, *rest) = self.actions
        return (not rest and self.synthetic and first.type.lower() in PARAPHRASABLE_ACTIONS
                and not (first.object is not None and "id" not in first.object))

    @property
    def necessary_question_answers(self) -> tuple[ClarificationQA, ...]:
        return tuple(qa for qa in self.question_answers if qa.necessary)

    @property
    def mission_type(self) -> str | None:
        return mission_type(self.mission_id)


def mission_type(mission_id: str) -> str | None:
    """The mission type named in a mission id, e.g. `Pickup_and_Deliver`; None if unknown."""
    body = re.sub(r"^\d+_", "", mission_id)
    matches = [t for t in MISSION_TYPES if body == t or body.startswith(f"{t}_")]
    return max(matches, key=len) if matches else None


def feature_paths(instance: SimBotInstance, features_dir: Path) -> list[Path]:
    """The original's feature file of each action: `{mission_id}_action{id}.pt`; augmentation
    instances name theirs by image (`{stem of the first colour image}.pt`: vision augmentations
    for their one action, CDF augmentations for each action)."""
    if instance.vision_augmentation or instance.cdf_augmentation:
        for action in instance.actions:
            if not action.color_images:
                raise InvalidSimBotInstanceError(f"instance {instance.instance_id}: action {action.id} has no colour "
                                                 "image to name its feature file by")
        return [Path(features_dir) / f"{Path(a.color_images[0]).stem}.pt" for a in instance.actions]
    return [Path(features_dir) / f"{instance.mission_id}_action{a.id}.pt" for a in instance.actions]


def read_action_frames(path: Path, *, item: str, expected: int | None = None) -> list[Frame]:
    """The frames of one action's feature file: `{"frames": [{"image", "features": {...}}, ...]}`,
    one entry per colour image (the original reads `["frames"][i]["features"]`).

    `expected`: the action's number of colour images; a file with another count is refused.
    Errors name `item` and the file.
    """
    content = load_feature_file(Path(path), item=item)
    frames = content.get("frames") if isinstance(content, Mapping) else None
    if not isinstance(frames, (list, tuple)) or not frames:
        raise InvalidInstanceError(f"{item}: {path} has no 'frames' list (a SimBot action feature file)")
    if expected is not None and len(frames) != expected:
        raise InvalidInstanceError(f"{item}: {path} has {len(frames)} frames, the action has {expected} colour images")
    return [
        frame_from_features(f.get("features") if isinstance(f, Mapping) else None, item=f"{item} ({path} frame {k})")
        for k, f in enumerate(frames)
    ]


# --- object names ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class ObjectNames:
    """The arena's asset tables (`arena_definitions.json` of emma_datasets), for object names.

    `asset_to_label`: asset id -> detector label ("Desk_01" -> "Desk"); `special_names`: assets
    with their own readable name ("V_Monitor_Laser" -> "Laser Monitor"); `label_to_index`: label
    -> detector class index. Without a table entry an id names itself, as in the original.
    """

    asset_to_label: Mapping[str, str] = dataclasses.field(default_factory=dict)
    special_names: Mapping[str, str] = dataclasses.field(default_factory=dict)
    label_to_index: Mapping[str, int] = dataclasses.field(default_factory=dict)

    @classmethod
    def from_arena_definitions(cls, path: str | Path) -> "ObjectNames":
        """Load the tables from the original's `arena_definitions.json`; a bad file is named."""
        keys = {"asset_to_label": str, "special_asset_to_readable_name": str, "label_to_idx": int}
        try:
            table = json.loads(Path(path).read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as error:
            raise ValueError(f"{path}: not a JSON arena definitions file ({error})") from None
        for key, value_type in keys.items():
            entries = table.get(key) if isinstance(table, dict) else None
            if not isinstance(entries, dict) or not all(isinstance(v, value_type) for v in entries.values()):
                raise ValueError(f"{path}: arena definitions need {key!r}, an object of {value_type.__name__} "
                                 "values (emma_datasets' arena_definitions.json)")
        return cls(
            asset_to_label=table["asset_to_label"],
            special_names=table["special_asset_to_readable_name"],
            label_to_index=table["label_to_idx"],
        )

    def asset(self, object_id: str) -> str:
        """The longest `_`-prefix of the id that is a known asset ("Desk_01_10000" -> "Desk_01")."""
        parts = object_id.split("_")
        for end in range(len(parts), 0, -1):
            if "_".join(parts[:end]) in self.asset_to_label:
                return "_".join(parts[:end])
        return object_id

    def label(self, object_id: str) -> str:
        """The detector label of an object id (the class the region boxes carry)."""
        return self.asset_to_label.get(self.asset(object_id), object_id)

    def readable(self, object_id: str) -> str:
        """The name the targets use: a special readable name, else the detector label."""
        asset = self.asset(object_id)
        return self.special_names.get(asset, self.asset_to_label.get(asset, asset))

    def class_index(self, object_id: str) -> int | None:
        """Detector class index of an object id's label; None when the table lacks it."""
        return self.label_to_index.get(self.label(object_id))


# --- rows -> instances ----------------------------------------------------------------------

def decode_row(data: bytes | str) -> dict:
    """Decompress (xz) and JSON-decode one `data` cell until a dict remains."""
    try:
        value = decode_json_row(data)
    except ValueError as error:
        raise InvalidSimBotInstanceError(f"cannot decode the row's data ({error})") from None
    if not isinstance(value, dict):
        raise InvalidSimBotInstanceError(f"row decodes to {type(value).__name__}, not an object")
    return value


def _parse_qa(raw: Mapping[str, Any], instance_id: str) -> ClarificationQA:
    question = (raw.get("question") or "").strip()
    if not question:
        raise InvalidSimBotInstanceError(f"instance {instance_id}: a clarification has an answer but no question")
    return ClarificationQA(
        question=question,
        answer=str(raw.get("answer", "")).strip(),
        necessary=bool(raw.get("question_necessary", False)),
        question_type=raw.get("question_type"),
        question_target=raw.get("question_target"),
    )


def _parse_action(raw: Mapping[str, Any], instance_id: str, is_last: bool) -> SimBotAction:
    action_type = raw.get("type")
    if action_type not in ACTION_TYPES:
        raise InvalidSimBotInstanceError(
            f"instance {instance_id}: action {raw.get('id')} has unknown type {action_type!r}; "
            f"expected one of {sorted(ACTION_TYPES)}"
        )
    payload = raw.get(action_type.lower())
    if not isinstance(payload, Mapping):
        raise InvalidSimBotInstanceError(
            f"instance {instance_id}: action {raw['id']} ({action_type}) has no `{action_type.lower()}` field"
        )
    return SimBotAction(
        id=int(raw["id"]),
        type=action_type,
        color_images=tuple(raw.get("colorImages", ())),
        data=payload,
        inventory_object_id=raw.get("inventory_object_id"),
        # The original's database builder marks the last action of every instruction final;
        # rows without the flag (the fixtures) get that default.
        final=bool(raw.get("final", is_last)),
    )


def parse_instance(raw: Mapping[str, Any], instance_id: str) -> SimBotInstance:
    """Validate one decoded row into a `SimBotInstance`."""
    try:
        instruction = raw["instruction"]
        raw_actions = raw["actions"]
        mission_id = raw["mission_id"]
    except KeyError as err:
        raise InvalidSimBotInstanceError(f"instance {instance_id}: missing field {err}") from None
    if not raw_actions:
        raise InvalidSimBotInstanceError(f"instance {instance_id}: no actions")
    actions = tuple(_parse_action(a, instance_id, i == len(raw_actions) - 1) for i, a in enumerate(raw_actions))
    if list(instruction.get("actions", [a.id for a in actions])) != [a.id for a in actions]:
        raise InvalidSimBotInstanceError(
            f"instance {instance_id}: instruction covers actions {instruction['actions']} "
            f"but the row holds {[a.id for a in actions]}"
        )
    cdf_key = raw.get("cdf_highlevel_key")
    if raw.get("cdf_augmentation") and not (isinstance(cdf_key, str) and cdf_key):
        raise InvalidSimBotInstanceError(f"instance {instance_id}: a CDF augmentation needs its cdf_highlevel_key, got {cdf_key!r}")
    return SimBotInstance(
        instance_id=instance_id,
        mission_id=mission_id,
        annotation_id=str(raw.get("annotation_id", raw.get("human_id", ""))),
        instruction_id=str(raw.get("instruction_id", "")),
        instruction=instruction["instruction"],
        actions=actions,
        question_answers=tuple(_parse_qa(qa, instance_id) for qa in instruction.get("question_answers") or ()),
        synthetic=bool(raw.get("synthetic", False)),
        ambiguous=bool(raw.get("ambiguous", False)),
        vision_augmentation=bool(raw.get("vision_augmentation", False)),
        cdf_augmentation=bool(raw.get("cdf_augmentation", False)),
        cdf_highlevel_key=cdf_key,
    )


def iter_instances(db_path: str | Path) -> Iterator[SimBotInstance]:
    """Every instance of a SimBot instruction database, in `data_id` order.

    A row that breaks the schema raises `InvalidSimBotInstanceError` naming it; a file that is
    not such a database raises `DatabaseFileError` naming the file.
    """
    db_path = Path(db_path)
    for data_id, example_id, data in iter_rows(db_path, "SimBot database"):
        instance_id = f"{db_path.name}:{data_id}"
        try:
            yield parse_instance(decode_row(data), instance_id)
        except InvalidSimBotInstanceError as err:
            raise InvalidSimBotInstanceError(f"instance {instance_id} ({example_id}): {err}") from None
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as err:
            raise InvalidSimBotInstanceError(f"instance {instance_id} ({example_id}): malformed row ({err!r})") from None


def read_instances(db_path: str | Path) -> list[SimBotInstance]:
    """All instances of a SimBot instruction database."""
    return list(iter_instances(db_path))


# --- masks -> boxes -------------------------------------------------------------------------

def is_box(mask: Sequence) -> bool:
    """The original's test for a mask given as a box: exactly four numbers."""
    return len(mask) == 4 and not any(isinstance(v, (list, tuple)) for v in mask)


def decompress_mask(runs: Sequence[Sequence[int]], size: int = ARENA_IMAGE_SIZE) -> np.ndarray:
    """(size, size) bool mask from `[start, length]` runs over the row-major flattened frame."""
    flat = np.zeros(size * size, bool)
    for start, length in runs:
        if start < 0 or start + length > size * size:
            raise ValueError(f"mask run [{start}, {length}] leaves the {size}x{size} frame")
        flat[start : start + length] = True
    return flat.reshape(size, size)


def mask_to_box(mask: np.ndarray) -> np.ndarray:
    """Pixel xyxy box of a bool mask: min/max column and row *indices* (torchvision masks_to_boxes)."""
    rows, cols = np.nonzero(mask)
    if not rows.size:
        raise ValueError("empty mask has no box")
    return np.array([cols.min(), rows.min(), cols.max(), rows.max()], np.float32)


def object_box(mask: Sequence, size: int = ARENA_IMAGE_SIZE) -> np.ndarray:
    """Normalised xyxy box of an action's object mask (runs or a pixel box), divided by `size`."""
    box = np.asarray(mask, np.float32) if is_box(mask) else mask_to_box(decompress_mask(mask, size))
    return box / np.float32(size)


__all__ = [
    "ACTION_TYPES",
    "ARENA_IMAGE_SIZE",
    "DIRECTION_ACTIONS",
    "MISSION_TYPES",
    "ObjectNames",
    "ClarificationQA",
    "InvalidSimBotInstanceError",
    "SimBotAction",
    "SimBotInstance",
    "decode_row",
    "decompress_mask",
    "feature_paths",
    "is_box",
    "iter_instances",
    "mask_to_box",
    "mission_type",
    "object_box",
    "parse_instance",
    "read_action_frames",
    "read_instances",
]
