"""Dialog-guided Task Completion examples: Contextual Routing, Action Execution, Visual Grounding.

Each formatter turns one `SimBotInstance` (emma_jax.data.sources.simbot) and the features of
its frames into a `DownstreamExample`: an `EncodedExample` for `collate`, the source and target
strings (byte-for-byte the original's, reference §4/§6), and what the sampler and evaluator
need. The rules that the reference leaves open (CR labels, mask -> box -> visual token) follow
the original's dataset code and are written down in docs/downstream.md.

Frames are numbered as the original numbers them: `<frame_token_k>`, k = 1.. over the frames
of the example in order (AE: one frame per action, the action's target frame), and
`<vis_token_n>`, n = 1.. restarting in every frame.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, Sequence

import numpy as np

from emma_jax import vocabulary
from emma_jax.data.batch import IGNORE_LABEL, EncodedExample
from emma_jax.data.instances import Frame
from emma_jax.data.sources.simbot import (
    ACTION_TYPES,
    DIRECTION_ACTIONS,
    QUESTION_DISAMBIGUATION,
    QUESTION_LOCATION,
    ClarificationQA,
    InvalidSimBotInstanceError,
    ObjectNames,
    SimBotAction,
    SimBotInstance,
    object_box,
)
from emma_jax.data.tasks.regions import match_boxes, visual_inputs

IOU_THRESHOLD = 0.5  # a region matches an object box when IoU > 0.5 (strictly)
MAX_TEXT_TOKENS = 64  # the API tokenizer's model_max_length (reference §4)
EMPTY_INVENTORY = "empty"
NEGATIVE_TRIES = 64  # draws from the negative pool before an example stays positive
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
ONE_MATCH, NO_MATCH, TOO_MANY_MATCHES = vocabulary.CR_TOKENS[2:5]
# Question targets the original never turns into a clarification label.
UNROUTED_QUESTION_TARGETS = frozenset({"water", "door", "office", "room"})
QUESTION_ROUTES = {QUESTION_LOCATION: ACT + NO_MATCH, QUESTION_DISAMBIGUATION: ACT + TOO_MANY_MATCHES}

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


# --- text ---------------------------------------------------------------------------------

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


# --- regions ------------------------------------------------------------------------------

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


def _select_frame(frames: Sequence[Frame], index: int, *, instance_id: str, action: SimBotAction) -> Frame:
    if not 0 <= index < len(frames):
        raise InvalidSimBotInstanceError(
            f"instance {instance_id}: action {action.id} ({action.type}) targets colour image {index} "
            f"but has {len(frames)} frames"
        )
    return frames[index]


# --- action execution ---------------------------------------------------------------------

def _object_mask(action: SimBotAction, *, instance_id: str):
    obj = action.object or {}
    if obj.get("mask") is None:
        raise InvalidSimBotInstanceError(
            f"instance {instance_id}: action {action.id} ({action.type}) on {action.object_id} has no mask"
        )
    return obj["mask"]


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
    region = match_region(object_box(_object_mask(action, instance_id=instance_id)), frame)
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


def past_actions_end(target_ids: Sequence[int], separator_id: int) -> int:
    """Target positions before this index belong to past actions (through the second-last `.`)."""
    positions = [i for i, t in enumerate(target_ids) if t == separator_id]
    return positions[-2] + 1 if len(positions) > 1 else 0


def action_prefixes(instance: SimBotInstance) -> list[SimBotInstance]:
    """One instance per action: actions[:k] for k = 1..K (the loss falls on action k)."""
    return [
        dataclasses.replace(instance, instance_id=f"{instance.instance_id}#{k}", actions=instance.actions[:k])
        for k in range(1, len(instance.actions) + 1)
    ]


def _temporal_target_ids(target_ids: Sequence[int], separator_id: int, num_frames: int) -> np.ndarray:
    """Temporal id of each target token: 1 + the actions completed before it, at most F."""
    done = np.cumsum([0] + [int(t == separator_id) for t in target_ids[:-1]])
    return np.minimum(done + 1, num_frames).astype(np.int32)


def _encoded(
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


def _shuffled(frames: Sequence[Frame], rng: np.random.Generator | None, shuffle: bool) -> list[Frame]:
    if shuffle and rng is None:
        raise ValueError("shuffling regions needs an rng")
    return [shuffle_regions(f, rng) for f in frames] if shuffle else list(frames)


def format_action_execution(
    instance: SimBotInstance,
    action_frames: Sequence[Sequence[Frame]],
    tokenizer: Tokenizer,
    names: ObjectNames,
    *,
    rng: np.random.Generator | None = None,
    shuffle_objects: bool = False,
    temporal: bool = False,
    max_text_tokens: int = MAX_TEXT_TOKENS,
    max_target_tokens: int | None = None,
) -> DownstreamExample:
    """The AE example of an instruction: one frame per action (its `colorImageIndex` frame).

    `action_frames[i]` are the frames (colour images) of action i. With `shuffle_objects` the
    regions of every frame are permuted before numbering, and the target names the region's new
    visual token. `rng` also picks among several necessary clarifications and draws the prompt
    (ACTION_PROMPTS; the first without it).
    """
    iid = instance.instance_id
    if len(action_frames) != len(instance.actions):
        raise InvalidSimBotInstanceError(
            f"instance {iid}: {len(instance.actions)} actions but frames for {len(action_frames)}"
        )
    frames = [
        _select_frame(fs, a.frame_index, instance_id=iid, action=a) for a, fs in zip(instance.actions, action_frames)
    ]
    frames = _shuffled(frames, rng, shuffle_objects)
    last = instance.actions[-1]
    clarification = choose_clarification(instance, rng)
    prompt = draw_prompt(ACTION_PROMPTS, rng)  # the last draw: the example's other draws stay as they were
    source = action_source_text(instance.instruction, inventory_name(last, names), clarification, instance_id=iid, prompt=prompt)
    target = action_target_text(instance, frames, names)
    separator_id = tokenizer.token_to_id(".")
    target_ids = tokenizer.encode(target, max_length=max_target_tokens)
    encoded = _encoded(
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


# --- visual grounding ---------------------------------------------------------------------

def grounding_object(action: SimBotAction, rng: np.random.Generator | None, *, instance_id: str) -> tuple[str, np.ndarray | None]:
    """(object id, normalised target box or None) of a Search or object action.

    A Search holds candidate ids and one pixel box each (`mask` None: the object is absent); its
    `selected_object` picks the target, else `rng` (or the first).
    """
    obj = action.object
    if obj is None or obj.get("id") is None:
        raise InvalidSimBotInstanceError(f"instance {instance_id}: action {action.id} ({action.type}) has no object to ground")
    if action.type != "Search":
        return obj["id"], object_box(_object_mask(action, instance_id=instance_id))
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
    temporal: bool = False,
    max_text_tokens: int = MAX_TEXT_TOKENS,
    max_target_tokens: int | None = None,
) -> DownstreamExample:
    """The VG example of an instruction's last action on its target frame (Search: frame 0).

    Target: `<frame_token_1> <vis_token_n> <stop>.` or `no {object} <stop>.`. With probability
    `negative_proba` (needs `rng`) a positive becomes a negative: the frame is swapped for one
    of `negative_pool` that has no region of the object's class. `rng` draws the prompt
    (GROUNDING_PROMPTS; the first without it).
    """
    iid = instance.instance_id
    action = instance.actions[-1]
    object_id, box = grounding_object(action, rng, instance_id=iid)
    name = names.readable(object_id)
    frame = _select_frame(frames, action.frame_index, instance_id=iid, action=action)
    if box is not None and _draw(rng, negative_proba):
        negative = _negative_for(object_id, names, negative_pool, rng)
        if negative is not None:
            frame, box = negative, None
    (frame,) = _shuffled([frame], rng, shuffle_objects)
    region = match_region(box, frame) if box is not None else None
    if region is None:
        target = f"no {name} {vocabulary.STOP_TOKEN}."
    else:
        target = f"{vocabulary.frame_token(1)} {vocabulary.vis_token(region + 1)} {vocabulary.STOP_TOKEN}."
    target = target.lower()
    source = grounding_source_text(instance.instruction, inventory_name(action, names), draw_prompt(GROUNDING_PROMPTS, rng))
    encoded = _encoded(
        visual_arrays([frame], instance_id=iid),
        tokenizer.encode(source, max_length=max_text_tokens),
        tokenizer.encode(target, max_length=max_target_tokens or max_text_tokens),
        GROUNDING_TASK,
        temporal=temporal,
        separator_id=tokenizer.token_to_id("."),
    )
    return DownstreamExample(
        encoded=encoded,
        source_text=source,
        target_text=target,
        instance_id=iid,
        group="search_negative" if region is None else "search_positive",
        mission_type=instance.mission_type,
        object_name=name.lower(),
    )


def _draw(rng: np.random.Generator | None, proba: float) -> bool:
    return rng is not None and proba > 0 and float(rng.random()) < proba


def _negative_for(object_id: str, names: ObjectNames, pool: Sequence[Frame], rng: np.random.Generator) -> Frame | None:
    class_index = names.class_index(object_id)
    return sample_negative_frame(pool, class_index, rng) if class_index is not None else None


# --- contextual routing -------------------------------------------------------------------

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
    temporal: bool = False,
    max_text_tokens: int = MAX_TEXT_TOKENS,
    max_target_tokens: int | None = None,
) -> DownstreamExample:
    """The CR example of an instruction on one frame of its first action.

    `frames` are the first action's colour images; the example sees its target frame, or frame 0
    for a `<no_match>` label. With probability `negative_proba` (needs `rng`) an
    `<act><one_match> X` object interaction becomes `<act><no_match> X` on a frame of
    `negative_pool` with no region of X's class. The target is cut at `max_target_tokens`
    (default `max_text_tokens`, the original's one tokenizer limit).
    """
    iid = instance.instance_id
    first = instance.actions[0]
    target = routing_target(instance, names)
    frame_index = 0 if NO_MATCH in target else first.frame_index
    frame = _select_frame(frames, frame_index, instance_id=iid, action=first)
    if target.startswith(ACT + ONE_MATCH) and first.is_object_interaction and _draw(rng, negative_proba):
        negative = _negative_for(first.object_id, names, negative_pool, rng)
        if negative is not None:
            frame, target = negative, _with_object(ACT + NO_MATCH, names.readable(first.object_id))
    (frame,) = _shuffled([frame], rng, shuffle_objects)
    target = target.lower()
    source = routing_source_text(instance.instruction, inventory_name(first, names))
    encoded = _encoded(
        visual_arrays([frame], instance_id=iid),
        tokenizer.encode(source, max_length=max_text_tokens),
        tokenizer.encode(target, max_length=max_target_tokens or max_text_tokens),
        ROUTING_TASK,
        temporal=temporal,
        separator_id=tokenizer.token_to_id("."),
    )
    return DownstreamExample(
        encoded=encoded,
        source_text=source,
        target_text=target,
        instance_id=iid,
        group=routing_intent(target),
        mission_type=instance.mission_type,
        object_name=target.split(" ", 1)[1] if " " in target else None,
    )


# --- generated data (tests, the demo fine-tune) ---------------------------------------------

SYNTHETIC_OBJECTS = ("Apple", "Bowl", "Mug", "Hammer", "Plate", "Fridge", "Microwave", "Desk", "Lamp", "Printer")
SYNTHETIC_VERBS = {"Pickup": "pick up the {}", "Open": "open the {}", "Toggle": "turn on the {}", "Goto": "go to the {}"}
SYNTHETIC_MISSIONS = ("Pickup_and_Deliver", "Break_Object", "Toggle", "Fill_and_Deliver")


def synthetic_names() -> ObjectNames:
    """Object tables of the generated data: asset `Apple_01` is label `Apple`, class 0, ..."""
    return ObjectNames(
        asset_to_label={f"{o}_01": o for o in SYNTHETIC_OBJECTS},
        label_to_index={o: i for i, o in enumerate(SYNTHETIC_OBJECTS)},
    )


def synthetic_region_features(classes: Sequence[int], rng: np.random.Generator) -> np.ndarray:
    """(N, 2048) features: a fixed pattern per class plus noise, so a model can tell classes apart."""
    patterns = np.random.default_rng(1234).uniform(0, 2, (len(SYNTHETIC_OBJECTS), 2048))
    return (patterns[list(classes)] + rng.normal(0, 0.3, (len(classes), 2048))).clip(0).astype(np.float32)


def synthetic_frame(classes: Sequence[int], rng: np.random.Generator) -> Frame:
    """A 300x300 frame whose regions have these classes and boxes on the pixel grid."""
    corners = np.sort(rng.integers(0, 300, (len(classes), 2, 2)), axis=1)  # (n, [lo, hi], [x, y])
    corners[:, 1] = np.maximum(corners[:, 1], corners[:, 0] + 10).clip(max=299)
    boxes = np.concatenate([corners[:, 0], corners[:, 1]], axis=-1) / 300.0
    return Frame(
        scene_features=rng.uniform(0, 2, 1024).astype(np.float32),
        region_features=synthetic_region_features(classes, rng),
        boxes=boxes.astype(np.float32),
        region_classes=np.asarray(classes, np.int32),
        width=300,
        height=300,
    )


def _pixel_box(frame: Frame, region: int) -> list[int]:
    return [int(round(v * 300)) for v in frame.boxes[region]]


def _runs(box: Sequence[int]) -> list[list[int]]:
    """Run-length mask of a pixel box (inclusive corners) over the row-major 300x300 frame."""
    x1, y1, x2, y2 = box
    return [[y * 300 + x1, x2 - x1 + 1] for y in range(y1, y2 + 1)]


def _scene_with(target: int | None, rng: np.random.Generator, max_regions: int) -> tuple[Frame, int | None]:
    """A frame with `target` in one region (None: absent) among distractors of other classes."""
    others = [c for c in range(len(SYNTHETIC_OBJECTS)) if c != target]
    num = int(rng.integers(2, max_regions + 1))
    classes = list(rng.choice(others, size=num, replace=True))
    region = None
    if target is not None:
        region = int(rng.integers(num))
        classes[region] = target
    return synthetic_frame(classes, rng), region


def synthetic_simbot_example(
    index: int, *, seed: int = 0, max_regions: int = 6, max_actions: int = 2, qa_proba: float = 0.2
) -> tuple[dict, list[list[Frame]]]:
    """One generated row in the original's schema and the frames of each of its actions."""
    rng = np.random.default_rng([seed, index])
    mission = f"{1000000 + index}_{SYNTHETIC_MISSIONS[index % len(SYNTHETIC_MISSIONS)]}_Synthetic_In_OfficeLayout1"
    kind = ("action", "action", "search")[index % 3]
    objects = [int(c) for c in rng.choice(len(SYNTHETIC_OBJECTS), size=max_actions, replace=False)]
    actions, frames, phrases = [], [], []
    types = ["Search"] if kind == "search" else [str(t) for t in rng.choice(list(SYNTHETIC_VERBS), size=int(rng.integers(1, max_actions + 1)))]
    for a, (action_type, target) in enumerate(zip(types, objects)):
        name = SYNTHETIC_OBJECTS[target]
        images = [f"{mission}-action-num-{a}_colorImage_{i}.png" for i in range(2 if action_type == "Goto" else 1)]
        present = action_type != "Search" or rng.random() < 0.7
        image_index = int(rng.integers(len(images)))
        action_frames = [_scene_with(target if i == image_index and present else None, rng, max_regions) for i in range(len(images))]
        frame, region = action_frames[image_index]
        frames.append([f for f, _ in action_frames])
        if action_type == "Search":
            payload = {"object": {"id": [f"{name}_01"], "mask": [_pixel_box(frame, region)] if present else None}}
            phrases.append(f"find the {name.lower()}")
        else:
            box = _pixel_box(frame, region)
            mask = _runs(box) if rng.random() < 0.5 else box
            payload = {"object": {"id": f"{name}_01_{1000 + a}", "colorImageIndex": image_index, "mask": mask}}
            phrases.append(SYNTHETIC_VERBS[action_type].format(name.lower()))
        actions.append({"id": a, "type": action_type, "colorImages": images, action_type.lower(): payload})
    qas = None
    if kind == "action" and rng.random() < qa_proba:
        name = SYNTHETIC_OBJECTS[objects[0]].lower()
        qas = [{"question": f"Where is the {name}?", "answer": f"the {name} is on your left.", "question_necessary": True,
                "question_type": "where is", "question_target": name}]
    row = {
        "mission_id": mission,
        "human_id": "0",
        "instruction_id": str(index),
        "instruction": {"instruction": " and ".join(phrases), "actions": [a["id"] for a in actions], "question_answers": qas},
        "actions": actions,
    }
    return row, frames


def example_weights(groups: Sequence[str], temperature: float) -> np.ndarray:
    """The original's `compute_weights`: each example of group g weighs c_g^(-1/T) / sum_h c_h^(-1/T).

    Drawing with these weights (with replacement) gives group g an expected share proportional
    to c_g^(1 - 1/T) (reference §5).
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    names, index, counts = np.unique(np.asarray(groups), return_inverse=True, return_counts=True)
    per_group = counts.astype(np.float64) ** (-1.0 / temperature)
    return (per_group / per_group.sum())[index]


# --- run settings -------------------------------------------------------------------------

def downstream_settings(**overrides) -> dict:
    """Every key of a recipe's `downstream` config tree with its default (configs/dtc_*.py).

    tasks: which formatters feed the run; *_db: SimBot instruction databases; features_dir:
    the `{mission_id}_action{id}.pt` files; arena_definitions: the object-name tables;
    weight_temperature: the weighted sampler's T (reference §5: groups are AE last-action
    types and CR intents); max_frames: AE sees the frames of the last max_frames actions;
    init_checkpoint: pretrained or converted parameters, the vocabulary
    resized to the preset's variant.
    """
    settings = dict(
        tasks=(ROUTING_TASK, ACTION_TASK, GROUNDING_TASK),
        train_db="",
        valid_db="",
        features_dir="",
        arena_definitions="",
        init_checkpoint="",
        max_frames=15,
        bucket_frames=(1, 2, 4, 8),  # batch shapes by frame count (max_frames is always one)
        max_text_tokens=MAX_TEXT_TOKENS,
        max_target_tokens=MAX_TEXT_TOKENS,
        shuffle_objects=False,
        negative_proba=0.5,
        temporal_masks=False,
        weighted_sampling=True,
        weight_temperature=1.3,
        num_beams=5,
        max_generated_length=25,
    )
    unknown = set(overrides) - set(settings)
    if unknown:
        raise KeyError(f"unknown downstream settings {sorted(unknown)}; expected {sorted(settings)}")
    return {**settings, **overrides}


__all__ = [
    "ACTION_PROMPT",
    "ACTION_PROMPTS",
    "ACTION_TASK",
    "DownstreamExample",
    "GROUNDING_PROMPT",
    "GROUNDING_PROMPTS",
    "GROUNDING_TASK",
    "IOU_THRESHOLD",
    "MAX_TEXT_TOKENS",
    "ROUTING_PROMPT",
    "ROUTING_TASK",
    "action_group",
    "action_phrase",
    "action_prefixes",
    "action_source_text",
    "action_target_text",
    "choose_clarification",
    "downstream_settings",
    "draw_prompt",
    "example_weights",
    "clarification_text",
    "format_action_execution",
    "format_contextual_routing",
    "format_instruction",
    "format_visual_grounding",
    "synthetic_frame",
    "synthetic_names",
    "synthetic_simbot_example",
    "grounding_object",
    "grounding_source_text",
    "mask_past_action_labels",
    "match_region",
    "past_actions_end",
    "routing_intent",
    "routing_source_text",
    "routing_target",
    "sample_negative_frame",
    "shuffle_regions",
    "visual_arrays",
]
