"""The schema of one pretraining example (`Instance`) and its flat record form.

An `Instance` is one image, or one clip of frames, with the visual features of every frame and
every annotation the source datasets give for it. All boxes are normalised `(x1, y1, x2, y2)`
in [0, 1] of the image they were annotated on (reference §4): region boxes of the features
divided by the frame's `width`/`height`, annotation boxes by the size of their source image.
Readers (`emma_jax.data.sources`) build instances; tasks (`emma_jax.data.tasks`) read them.

`instance_to_record` / `record_to_instance` turn an instance into a flat dict of numpy arrays
and bytes (the TFDS/ArrayRecord features) and back, losslessly.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Literal, Mapping

import numpy as np

SCENE_FEATURES_DIM = 1024
REGION_FEATURES_DIM = 2048
MAX_REGIONS_PER_FRAME = 100  # one `<vis_token_n>` per region, n = 1..100
MAX_IMAGE_SIDE = 65535  # the largest JPEG side; also keeps hostile sizes within float32 and int32
BOX_TOLERANCE = 1e-3  # normalised coordinates may overshoot [0, 1] by rounding only
PIXEL_TOLERANCE = 2.0  # pixels an annotation box may overshoot its image before it is an error

MediaType = Literal["image", "video"]


class InvalidInstanceError(ValueError):
    """An instance (or a file it comes from) breaks the schema; the message names the item."""


@dataclasses.dataclass(frozen=True)
class Frame:
    """The visual features of one image or video frame: a scene vector and N regions."""

    scene_features: np.ndarray  # (1024,) float32, the whole-image (CNN) feature
    region_features: np.ndarray  # (N, 2048) float32, one per detected region
    boxes: np.ndarray  # (N, 4) float32, normalised xyxy of each region
    region_classes: np.ndarray  # (N,) int32, detector class (argmax of its probabilities); -1 unknown
    width: int  # pixel size the detector saw; the boxes were divided by it
    height: int

    @property
    def num_regions(self) -> int:
        return len(self.boxes)


@dataclasses.dataclass(frozen=True)
class Region:
    """A described region (Visual Genome style): a normalised xyxy box and its caption."""

    box: tuple[float, float, float, float]
    caption: str


@dataclasses.dataclass(frozen=True)
class QAPair:
    """A question with its accepted answers (one for GQA, several for VQA-v2)."""

    question: str
    answers: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class SceneObject:
    """A scene-graph object: its name, attributes and normalised xyxy box."""

    name: str
    attributes: tuple[str, ...]
    box: tuple[float, float, float, float]


@dataclasses.dataclass(frozen=True)
class Relation:
    """A scene-graph edge `subject --predicate--> object`, indices into `Instance.objects`."""

    subject: int
    predicate: str
    object: int


@dataclasses.dataclass(frozen=True)
class Instance:
    """One pretraining example: frames with features plus every annotation for them.

    `image_ids` names the source images as `"<dataset>:<id>"`; two instances that share one
    show the same picture (ITM never uses such a pair as a negative). Annotation boxes refer to
    frame 0 (image tasks use image instances, which have exactly one frame).
    """

    instance_id: str
    media_type: MediaType
    frames: tuple[Frame, ...]
    image_ids: tuple[str, ...] = ()
    captions: tuple[str, ...] = ()
    qa_pairs: tuple[QAPair, ...] = ()
    regions: tuple[Region, ...] = ()
    objects: tuple[SceneObject, ...] = ()
    relations: tuple[Relation, ...] = ()


def _clip_overshoot(value: float, size: float) -> float:
    """A coordinate at most PIXEL_TOLERANCE outside [0, size] moved onto the border; others kept."""
    if -PIXEL_TOLERANCE <= value <= size + PIXEL_TOLERANCE:
        return min(max(value, 0.0), size)
    return value


def normalise_box_xyxy(box_xyxy, width: float, height: float) -> tuple[float, float, float, float]:
    """Absolute-pixel xyxy -> normalised xyxy (x / width, y / height).

    Annotation boxes (Visual Genome's especially) often overshoot the image by a pixel or two;
    such coordinates are clipped to the border. Farther ones are kept, so `check_boxes` refuses them.
    """
    x1, y1, x2, y2 = (float(v) for v in box_xyxy)
    x1, x2 = (_clip_overshoot(x, width) for x in (x1, x2))
    y1, y2 = (_clip_overshoot(y, height) for y in (y1, y2))
    return (x1 / width, y1 / height, x2 / width, y2 / height)


def xywh_to_xyxy(box_xywh) -> tuple[float, float, float, float]:
    """`[x, y, w, h]` (top-left corner and size) -> `[x1, y1, x2, y2]`, same units."""
    x, y, w, h = (float(v) for v in box_xywh)
    return (x, y, x + w, y + h)


def check_boxes(boxes: np.ndarray, *, item: str, what: str) -> None:
    """Raise unless every normalised box is ordered and inside the image (within tolerance)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if not np.all(np.isfinite(boxes)):
        raise InvalidInstanceError(f"{item}: {what} has non-finite coordinates")
    outside = (boxes < -BOX_TOLERANCE) | (boxes > 1 + BOX_TOLERANCE)
    if outside.any():
        row = int(np.argwhere(outside)[0, 0])
        raise InvalidInstanceError(
            f"{item}: {what} box {row} {boxes[row].round(4).tolist()} lies outside the image "
            "(normalised coordinates must be in [0, 1])"
        )
    unordered = (boxes[:, 2] < boxes[:, 0]) | (boxes[:, 3] < boxes[:, 1])
    if unordered.any():
        row = int(np.argmax(unordered))
        raise InvalidInstanceError(f"{item}: {what} box {row} {boxes[row].round(4).tolist()} has x2 < x1 or y2 < y1")


def check_image_size(width: int, height: int, *, item: str) -> None:
    """Raise unless the pixel size that boxes are divided by is positive and at most `MAX_IMAGE_SIDE`."""
    if not (0 < width <= MAX_IMAGE_SIDE and 0 < height <= MAX_IMAGE_SIDE):
        raise InvalidInstanceError(f"{item}: image size {width}x{height} is not within 1..{MAX_IMAGE_SIDE} pixels a side")


def validate_frame(frame: Frame, *, item: str) -> None:
    """Raise `InvalidInstanceError` naming `item` unless the frame's arrays fit the schema."""
    if frame.scene_features.shape != (SCENE_FEATURES_DIM,):
        raise InvalidInstanceError(
            f"{item}: scene features have shape {frame.scene_features.shape}, expected ({SCENE_FEATURES_DIM},)"
        )
    n = frame.region_features.shape[0] if frame.region_features.ndim == 2 else -1
    if frame.region_features.ndim != 2 or frame.region_features.shape[1] != REGION_FEATURES_DIM:
        raise InvalidInstanceError(
            f"{item}: region features have shape {frame.region_features.shape}, expected (N, {REGION_FEATURES_DIM})"
        )
    if frame.boxes.shape != (n, 4) or frame.region_classes.shape != (n,):
        raise InvalidInstanceError(
            f"{item}: {n} region features but boxes {frame.boxes.shape} and classes {frame.region_classes.shape}"
        )
    if not 1 <= n <= MAX_REGIONS_PER_FRAME:
        raise InvalidInstanceError(f"{item}: {n} regions in a frame, expected 1..{MAX_REGIONS_PER_FRAME}")
    check_image_size(frame.width, frame.height, item=item)
    for name in ("scene_features", "region_features"):
        if not np.all(np.isfinite(getattr(frame, name))):
            raise InvalidInstanceError(f"{item}: {name} contain non-finite values")
    check_boxes(frame.boxes, item=item, what="region")


def validate_instance(instance: Instance) -> Instance:
    """Return `instance` unchanged, or raise `InvalidInstanceError` naming it and the fault."""
    item = f"instance {instance.instance_id!r}"
    if instance.media_type not in ("image", "video"):
        raise InvalidInstanceError(f"{item}: media_type {instance.media_type!r}, expected 'image' or 'video'")
    if not instance.frames:
        raise InvalidInstanceError(f"{item}: has no frames")
    if instance.media_type == "image" and len(instance.frames) != 1:
        raise InvalidInstanceError(f"{item}: an image instance has {len(instance.frames)} frames, expected 1")
    for k, frame in enumerate(instance.frames):
        validate_frame(frame, item=f"{item} frame {k}")
    for k, caption in enumerate(instance.captions):
        if not caption.strip():
            raise InvalidInstanceError(f"{item}: caption {k} is empty")
    for k, qa in enumerate(instance.qa_pairs):
        if not qa.question.strip() or not qa.answers or not all(a.strip() for a in qa.answers):
            raise InvalidInstanceError(f"{item}: QA pair {k} has an empty question or answer")
    for k, region in enumerate(instance.regions):
        if not region.caption.strip():
            raise InvalidInstanceError(f"{item}: region {k} has an empty caption")
    if instance.regions:
        check_boxes(np.array([r.box for r in instance.regions]), item=item, what="annotated region")
    if instance.objects:
        check_boxes(np.array([o.box for o in instance.objects]), item=item, what="scene-graph object")
    for k, rel in enumerate(instance.relations):
        if not (0 <= rel.subject < len(instance.objects) and 0 <= rel.object < len(instance.objects)):
            raise InvalidInstanceError(f"{item}: relation {k} points outside the {len(instance.objects)} objects")
    return instance


# ----------------------------------------------------------------------------- flat records

# Array fields of a record; regions of all frames are concatenated, split by `frame_num_regions`.
RECORD_ARRAY_FIELDS: Mapping[str, tuple[tuple[int | None, ...], type]] = {
    "scene_features": ((None, SCENE_FEATURES_DIM), np.float32),
    "region_features": ((None, REGION_FEATURES_DIM), np.float32),
    "boxes": ((None, 4), np.float32),
    "region_classes": ((None,), np.int32),
    "frame_num_regions": ((None,), np.int32),
    "frame_sizes": ((None, 2), np.int32),  # (width, height) per frame
}
# Bytes fields: the id, and the annotations as UTF-8 JSON.
RECORD_BYTES_FIELDS = ("instance_id", "annotations")


def annotations_to_json(instance: Instance) -> dict:
    """Everything of an instance but its frames, as plain JSON values."""
    return {
        "media_type": instance.media_type,
        "image_ids": list(instance.image_ids),
        "captions": list(instance.captions),
        "qa_pairs": [{"question": q.question, "answers": list(q.answers)} for q in instance.qa_pairs],
        "regions": [{"box": list(r.box), "caption": r.caption} for r in instance.regions],
        "objects": [{"name": o.name, "attributes": list(o.attributes), "box": list(o.box)} for o in instance.objects],
        "relations": [[r.subject, r.predicate, r.object] for r in instance.relations],
    }


def instance_from_json(instance_id: str, annotations: Mapping, frames: tuple[Frame, ...]) -> Instance:
    """Rebuild and validate an instance from `annotations_to_json` output and its frames."""
    try:
        instance = Instance(
            instance_id=instance_id,
            media_type=annotations["media_type"],
            frames=frames,
            image_ids=tuple(annotations.get("image_ids", ())),
            captions=tuple(annotations.get("captions", ())),
            qa_pairs=tuple(QAPair(q["question"], tuple(q["answers"])) for q in annotations.get("qa_pairs", ())),
            regions=tuple(Region(_box(r["box"]), r["caption"]) for r in annotations.get("regions", ())),
            objects=tuple(
                SceneObject(o["name"], tuple(o["attributes"]), _box(o["box"])) for o in annotations.get("objects", ())
            ),
            relations=tuple(Relation(int(s), str(p), int(o)) for s, p, o in annotations.get("relations", ())),
        )
    except (KeyError, TypeError, ValueError) as error:
        raise InvalidInstanceError(f"instance {instance_id!r}: malformed annotations ({error!r})") from None
    return validate_instance(instance)


def _box(values) -> tuple[float, float, float, float]:
    x1, y1, x2, y2 = (float(v) for v in values)
    return (x1, y1, x2, y2)


def instance_to_record(instance: Instance) -> dict[str, np.ndarray | bytes]:
    """Flatten an instance into numpy arrays (`RECORD_ARRAY_FIELDS`) and bytes fields."""
    frames = instance.frames
    return {
        "instance_id": instance.instance_id.encode("utf-8"),
        "annotations": json.dumps(annotations_to_json(instance), ensure_ascii=False).encode("utf-8"),
        "scene_features": np.stack([f.scene_features for f in frames]).astype(np.float32),
        "region_features": np.concatenate([f.region_features for f in frames]).astype(np.float32),
        "boxes": np.concatenate([f.boxes for f in frames]).astype(np.float32),
        "region_classes": np.concatenate([f.region_classes for f in frames]).astype(np.int32),
        "frame_num_regions": np.array([f.num_regions for f in frames], np.int32),
        "frame_sizes": np.array([[f.width, f.height] for f in frames], np.int32),
    }


def _as_text(value: bytes | str | np.ndarray) -> str:
    """Bytes fields come back from TFDS as bytes or 0-d object arrays."""
    if isinstance(value, np.ndarray):
        value = value.item()
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def record_to_instance(record: Mapping[str, np.ndarray | bytes]) -> Instance:
    """Rebuild (and validate) the instance of `instance_to_record`."""
    instance_id = _as_text(record.get("instance_id", b"<no id>"))
    missing = [k for k in (*RECORD_ARRAY_FIELDS, *RECORD_BYTES_FIELDS) if k not in record]
    if missing:
        raise InvalidInstanceError(f"record of instance {instance_id!r} lacks fields {missing}")
    try:
        annotations = json.loads(_as_text(record["annotations"]))
    except json.JSONDecodeError as error:
        raise InvalidInstanceError(f"record of instance {instance_id!r}: annotations are not JSON ({error})") from None
    counts = np.asarray(record["frame_num_regions"])
    splits = np.cumsum(counts)[:-1]
    per_frame = {
        key: np.split(np.asarray(record[key]), splits) for key in ("region_features", "boxes", "region_classes")
    }
    frames = tuple(
        Frame(
            scene_features=np.asarray(record["scene_features"][k], np.float32),
            region_features=per_frame["region_features"][k].astype(np.float32),
            boxes=per_frame["boxes"][k].astype(np.float32),
            region_classes=per_frame["region_classes"][k].astype(np.int32),
            width=int(record["frame_sizes"][k][0]),
            height=int(record["frame_sizes"][k][1]),
        )
        for k in range(len(counts))
    )
    return instance_from_json(instance_id, annotations, frames)
