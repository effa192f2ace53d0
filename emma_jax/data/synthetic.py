"""A small deterministic pretraining dataset generated from a seed (tests, the README's quick run).

Instances follow `emma_jax.data.instances` exactly, and their text follows from what the model
sees, so a model can learn it: every region is a coloured object (a noun and a colour, distinct
within a frame) whose features are the sum of a fixed prototype vector per noun and per
colour plus noise; its box is random. From those facts come
- the caption, the first two objects of the first frame and how they lie ("a red cup left of a
  blue dog"), with `left of` / `right of` read from the boxes' centres;
- region descriptions on detected boxes ("red cup"), for dense captioning and grounding;
- a question with one answer: the colour of an object whose noun is unique in the frame, or
  (images) the number of objects;
- a scene graph over the first frame's objects, its relations the same left/right geometry.
The prototypes do not depend on the seed, so a validation split (another seed) shares them.
"""

from __future__ import annotations

import functools

import numpy as np

from emma_jax.data import instances as inst
from emma_jax.data.tfds_builder import SplitIndex

NOUNS = ("cup", "table", "chair", "dog", "cat", "bowl", "plate", "door", "ball", "lamp")
COLOURS = ("red", "blue", "green", "yellow", "white", "black")
MAX_REGIONS = len(NOUNS) * len(COLOURS)
_NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")
_PROTOTYPE_SEED = 20231206
_JITTER = 0.1  # active dimensions vary by this fraction between objects
_MIN_SIDE = 0.1  # boxes at least this wide and tall, so a box within 0.01 of one matches it


@functools.cache
def _prototypes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(noun region prototypes, colour region prototypes, noun scene prototypes), fixed: sparse
    non-negative vectors, like a detector's, each active on a block of dimensions of its own
    (nouns in the first half of a region vector, colours in the second)."""
    rng = np.random.default_rng(_PROTOTYPE_SEED)

    def blocks(count: int, dim: int, offset: int) -> np.ndarray:
        width = (dim // 2) // count
        out = np.zeros((count, dim), np.float32)
        for k in range(count):
            out[k, offset + k * width : offset + (k + 1) * width] = rng.uniform(0.5, 1.5, width)
        return out

    half = inst.REGION_FEATURES_DIM // 2
    return (blocks(len(NOUNS), inst.REGION_FEATURES_DIM, 0), blocks(len(COLOURS), inst.REGION_FEATURES_DIM, half),
            blocks(len(NOUNS), inst.SCENE_FEATURES_DIM, 0))


def _box(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A normalised xyxy box inside [0, 1], each side at least `_MIN_SIDE`."""
    x1, y1 = rng.uniform(0, 1 - _MIN_SIDE, 2)
    x2, y2 = rng.uniform(x1 + _MIN_SIDE, 1), rng.uniform(y1 + _MIN_SIDE, 1)
    return (float(x1), float(y1), float(x2), float(y2))


def _near(rng: np.random.Generator, box: np.ndarray) -> tuple[float, float, float, float]:
    """A box within 0.01 of a detected one, so annotations match a region (IoU well above 0.5)."""
    x1, y1, x2, y2 = np.clip(box + rng.uniform(-0.01, 0.01, 4), 0, 1)
    return (float(min(x1, x2)), float(min(y1, y2)), float(max(x1, x2)), float(max(y1, y2)))


def _number(n: int) -> str:
    return _NUMBER_WORDS[n] if n < len(_NUMBER_WORDS) else str(n)


def _side(box_a: np.ndarray, box_b: np.ndarray) -> str:
    """Where box a lies relative to box b, by their centres: "left of" or "right of"."""
    return "left of" if box_a[0] + box_a[2] < box_b[0] + box_b[2] else "right of"


def synthetic_frame(rng: np.random.Generator, num_regions: int) -> tuple[inst.Frame, list[str], list[str]]:
    """One frame of `num_regions` distinct coloured objects: the frame, its regions' nouns and colours."""
    noun_protos, colour_protos, scene_protos = _prototypes()
    kinds = rng.choice(len(NOUNS) * len(COLOURS), size=num_regions, replace=False)
    nouns, colours = np.divmod(kinds, len(COLOURS))
    features = (noun_protos[nouns] + colour_protos[colours]) * rng.normal(1, _JITTER, (num_regions, inst.REGION_FEATURES_DIM))
    scene = scene_protos[nouns].mean(0) * rng.normal(1, _JITTER, inst.SCENE_FEATURES_DIM)
    frame = inst.Frame(
        scene_features=np.clip(scene, 0, None).astype(np.float32),
        region_features=np.clip(features, 0, None).astype(np.float32),
        boxes=np.array([_box(rng) for _ in range(num_regions)], np.float32),
        region_classes=(nouns + 1).astype(np.int32),
        width=640,
        height=480,
    )
    return frame, [NOUNS[i] for i in nouns], [COLOURS[i] for i in colours]


def synthetic_instance(seed: int, index: int, *, max_regions: int = 8, max_frames: int = 1) -> inst.Instance:
    """Instance `index` of the dataset of `seed`.

    Frames hold 2..max_regions objects (at most MAX_REGIONS); with `max_frames > 1`, one instance in three is a video
    of 2..max_frames frames, described by its first frame.
    """
    if not 2 <= max_regions <= MAX_REGIONS:
        raise ValueError(f"max_regions must be in [2, {MAX_REGIONS}] (distinct objects per frame), got {max_regions}")
    rng = np.random.default_rng([seed, index])
    video = max_frames > 1 and index % 3 == 2
    num_frames = int(rng.integers(2, max_frames + 1)) if video else 1
    drawn = [synthetic_frame(rng, int(rng.integers(2, max_regions + 1))) for _ in range(num_frames)]
    frames = tuple(frame for frame, _, _ in drawn)
    _, nouns, colours = drawn[0]
    boxes = frames[0].boxes
    names = [f"{c} {n}" for c, n in zip(colours, nouns)]

    caption = f"a {names[0]} {_side(boxes[0], boxes[1])} a {names[1]}"
    described = rng.choice(len(names), size=min(len(names), int(rng.integers(1, 4))), replace=False)
    single = [i for i, noun in enumerate(nouns) if nouns.count(noun) == 1]  # "the cup" names one object
    if single and (video or rng.random() < 0.5):
        asked = single[int(rng.integers(len(single)))]
        qa_pair = inst.QAPair(f"what colour is the {nouns[asked]}?", (colours[asked],))
    else:
        qa_pair = inst.QAPair("how many objects are there?", (_number(len(names)),))
    in_graph = sorted(rng.choice(len(names), size=min(len(names), 3), replace=False).tolist())
    objects = tuple(inst.SceneObject(nouns[i], (colours[i],), _near(rng, boxes[i])) for i in in_graph)
    pairs = [(a, b) for a in range(len(in_graph)) for b in range(len(in_graph)) if a != b]
    chosen = rng.choice(len(pairs), size=min(len(pairs), 2), replace=False)
    relations = tuple(
        inst.Relation(pairs[k][0], _side(boxes[in_graph[pairs[k][0]]], boxes[in_graph[pairs[k][1]]]), pairs[k][1])
        for k in chosen
    )
    return inst.validate_instance(
        inst.Instance(
            instance_id=f"synthetic_{seed}_{index}",
            media_type="video" if video else "image",
            frames=frames,
            image_ids=(f"synthetic:{index}",),
            captions=(caption,),
            qa_pairs=(qa_pair,),
            regions=tuple(inst.Region(_near(rng, boxes[i]), names[i]) for i in described),
            objects=objects,
            relations=relations,
        )
    )


def synthetic_instances(num_instances: int, *, seed: int = 0, **kwargs) -> list[inst.Instance]:
    """The first `num_instances` instances of the dataset of `seed` (see `synthetic_instance`)."""
    return [synthetic_instance(seed, i, **kwargs) for i in range(num_instances)]


class InMemoryRecords:
    """Records of `instances.instance_to_record` in a list: a `pipeline.RecordSource` without files."""

    def __init__(self, records: list[dict]):
        self.records = records

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, key: int) -> dict:
        return self.records[key]

    def __getitems__(self, keys) -> list[dict]:
        return [self.records[k] for k in keys]


def synthetic_split(num_instances: int, *, seed: int = 0, **kwargs) -> tuple[InMemoryRecords, SplitIndex]:
    """A generated split ready for `pipeline.PretrainingPipeline`: its records and its index."""
    instances = synthetic_instances(num_instances, seed=seed, **kwargs)
    return InMemoryRecords([inst.instance_to_record(x) for x in instances]), SplitIndex.from_instances(instances)
