"""A small deterministic pretraining dataset generated from a seed (tests, the README's quick run).

Instances follow `emma_jax.data.instances` exactly: random non-negative features, valid boxes
and short sentences over a fixed word list. Annotated regions and scene-graph objects lie on
detected boxes, so every pretraining task has examples to make.
"""

from __future__ import annotations

import numpy as np

from emma_jax.data import instances as inst
from emma_jax.data.tfds_builder import SplitIndex

_WORDS = (
    "a the red blue green small large wooden metal cup table chair dog cat man woman bowl plate "
    "window door on under next to holding sitting standing near left right of with"
).split()
_NOUNS = ("cup", "table", "chair", "dog", "cat", "man", "woman", "bowl", "plate", "window", "door")
_PREDICATES = ("on", "under", "next to", "holding", "near")


def _sentence(rng: np.random.Generator, low: int = 3, high: int = 9) -> str:
    return " ".join(rng.choice(_WORDS, size=int(rng.integers(low, high))))


def _box(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A normalised xyxy box with x1 < x2, y1 < y2 inside [0, 1]."""
    x = np.sort(rng.uniform(0, 1, 2))
    y = np.sort(rng.uniform(0, 1, 2))
    return (float(x[0]), float(y[0]), float(x[1]), float(y[1]))


def _near(rng: np.random.Generator, box: np.ndarray) -> tuple[float, float, float, float]:
    """A box within 0.01 of a detected one, so annotations match a region (IoU well above 0.5)."""
    x1, y1, x2, y2 = np.clip(box + rng.uniform(-0.01, 0.01, 4), 0, 1)
    return (float(min(x1, x2)), float(min(y1, y2)), float(max(x1, x2)), float(max(y1, y2)))


def synthetic_frame(rng: np.random.Generator, num_regions: int) -> inst.Frame:
    """One frame of `num_regions` regions with random features and boxes."""
    return inst.Frame(
        scene_features=rng.uniform(0, 2, inst.SCENE_FEATURES_DIM).astype(np.float32),
        region_features=rng.uniform(0, 2, (num_regions, inst.REGION_FEATURES_DIM)).astype(np.float32),
        boxes=np.array([_box(rng) for _ in range(num_regions)], np.float32),
        region_classes=rng.integers(0, 1595, num_regions).astype(np.int32),
        width=640,
        height=480,
    )


def synthetic_instance(seed: int, index: int, *, max_regions: int = 8, max_frames: int = 1) -> inst.Instance:
    """Instance `index` of the dataset of `seed`; annotations present at random, like real data.

    With `max_frames > 1`, one instance in three is a video of 2..max_frames frames.
    """
    rng = np.random.default_rng([seed, index])
    video = max_frames > 1 and index % 3 == 2
    num_frames = int(rng.integers(2, max_frames + 1)) if video else 1
    frames = tuple(synthetic_frame(rng, int(rng.integers(1, max_regions + 1))) for _ in range(num_frames))
    detected = frames[0].boxes
    objects = tuple(
        inst.SceneObject(str(rng.choice(_NOUNS)), (str(rng.choice(_WORDS)),), _near(rng, detected[int(rng.integers(len(detected)))]))
        for _ in range(int(rng.integers(0, 4)))
    )
    relations = tuple(
        inst.Relation(int(rng.integers(len(objects))), str(rng.choice(_PREDICATES)), int(rng.integers(len(objects))))
        for _ in range(int(rng.integers(0, 3)) if len(objects) >= 2 else 0)
    )
    return inst.validate_instance(
        inst.Instance(
            instance_id=f"synthetic_{seed}_{index}",
            media_type="video" if video else "image",
            frames=frames,
            image_ids=(f"synthetic:{index}",),
            captions=tuple(_sentence(rng) for _ in range(int(rng.integers(0, 3)))),
            qa_pairs=tuple(
                inst.QAPair(_sentence(rng) + "?", (str(rng.choice(_NOUNS)),)) for _ in range(int(rng.integers(0, 2)))
            ),
            regions=tuple(
                inst.Region(_near(rng, detected[int(rng.integers(len(detected)))]), _sentence(rng))
                for _ in range(int(rng.integers(0, 3)))
            ),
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
