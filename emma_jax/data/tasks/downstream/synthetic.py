"""Generated SimBot rows in the original's database schema, with the frames of each action
(tests, the demo fine-tune configs/dtc_tiny.py)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from emma_jax.data.instances import Frame
from emma_jax.data.sources.simbot import ObjectNames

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


def synthetic_simbot_frame(classes: Sequence[int], rng: np.random.Generator) -> Frame:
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
    return synthetic_simbot_frame(classes, rng), region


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

