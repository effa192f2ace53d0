"""Reader of the original project's `instances.db` and its VinVL `.pt` feature files.

Rows are `dataset(data_id, example_id, data)` with `data` an xz stream of JSON that is itself a
JSON string (fixtures README §2). `features_path` strings resolve against `features_root`. Boxes
of the features are divided by the feature file's `width`/`height`; annotation boxes (regions
`[x, y, w, h]`, scene-graph `x, y, w, h`) by the size of the image of the dataset entry that
holds them (`regions_path` / `scene_graph_path`), which differs from the feature file's when a
COCO file serves a Visual Genome annotation. (The original divides by the feature file's size.)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from emma_jax.data.instances import (
    Frame,
    Instance,
    InvalidInstanceError,
    QAPair,
    Region,
    Relation,
    SceneObject,
    check_image_size,
    normalise_box_xyxy,
    validate_frame,
    validate_instance,
    xywh_to_xyxy,
)
from emma_jax.data.sources.errors import (
    INVALID,
    MISSING_FEATURES,
    ErrorPolicy,
    MissingFeaturesError,
    SkipReport,
    handle,
)
from emma_jax.data.sources.sqlite_rows import count_rows, decode_json_row, iter_rows
from emma_jax.data.sources.torch_pickle import TorchFileError, load_torch_file

_ARRAY_KEYS = ("bbox_features", "bbox_coords", "cnn_features")
_FEATURE_KEYS = (*_ARRAY_KEYS, "width", "height")


def _is_numeric_array(value: Any) -> bool:
    """A tensor read from the file (never a nested list: a small pickle can share one list a
    million times, and `np.asarray` would expand it)."""
    return isinstance(value, np.ndarray) and (value.dtype.kind in "fiub")


def decode_row_data(data: bytes, *, item: str) -> dict[str, Any]:
    """xz-compressed JSON (possibly JSON inside a JSON string) -> the instance dict."""
    try:
        value = decode_json_row(data)
    except ValueError as error:
        raise InvalidInstanceError(f"{item}: cannot decode the row's data ({error})") from None
    if not isinstance(value, dict) or "dataset" not in value:
        raise InvalidInstanceError(f"{item}: decoded data is a {type(value).__name__} without a 'dataset' entry")
    return value


def frame_from_features(features: Any, *, item: str) -> Frame:
    """One VinVL feature dict (`bbox_features`, `bbox_coords`, `cnn_features`, `width`, `height`,
    optionally `bbox_probas`) -> a validated `Frame` with normalised boxes; `item` names it in errors."""
    missing = [k for k in _FEATURE_KEYS if not isinstance(features, Mapping) or k not in features]
    if missing:
        raise InvalidInstanceError(f"{item}: the feature dict lacks {missing}")
    not_arrays = [
        k for k in (*_ARRAY_KEYS, "bbox_probas") if features.get(k) is not None and not _is_numeric_array(features[k])
    ]
    not_sizes = [k for k in ("width", "height") if not isinstance(features[k], (int, np.integer))]
    if not_arrays or not_sizes:
        raise InvalidInstanceError(f"{item}: {not_arrays + not_sizes} are not numeric tensors and integer sizes")
    width, height = int(features["width"]), int(features["height"])
    check_image_size(width, height, item=item)
    probas = features.get("bbox_probas")
    region_features = np.asarray(features["bbox_features"], np.float32)
    frame = Frame(
        scene_features=np.asarray(features["cnn_features"], np.float32).reshape(-1),
        region_features=region_features,
        boxes=np.asarray(features["bbox_coords"], np.float32) / np.array([width, height, width, height], np.float32),
        region_classes=(
            np.argmax(np.asarray(probas), axis=-1).astype(np.int32)
            if probas is not None
            else np.full(len(region_features), -1, np.int32)
        ),
        width=width,
        height=height,
    )
    validate_frame(frame, item=item)
    return frame


def load_feature_file(path: Path, *, item: str) -> Any:
    """The unpickled contents of a `.pt` feature file; a missing or unreadable file names `item`."""
    if not path.is_file():
        raise MissingFeaturesError(f"{item}: feature file {path} does not exist")
    try:
        return load_torch_file(path)
    except TorchFileError as error:
        raise InvalidInstanceError(f"{item}: {error}") from None


def read_feature_file(path: Path, *, item: str) -> Frame:
    """One image's VinVL feature file (`.pt`) -> a validated `Frame` with normalised boxes."""
    return frame_from_features(load_feature_file(path, item=item), item=f"{item} ({path})")


def _annotation_size(datasets: Mapping[str, Any], path_key: str, frame: Frame) -> tuple[float, float]:
    """(width, height) of the image an annotation was drawn on: its dataset entry's media size."""
    for metadata in datasets.values():
        media = metadata.get("media")
        if metadata.get(path_key) and isinstance(media, Mapping) and media.get("width") and media.get("height"):
            return float(media["width"]), float(media["height"])
    return float(frame.width), float(frame.height)


def _scene_graph(raw: Mapping[str, Any] | None, size: tuple[float, float], *, item: str):
    """GQA scene graph -> (objects, relations), objects in the graph's order."""
    if not raw or not raw.get("objects"):
        return (), ()
    ids = list(raw["objects"])
    index = {object_id: k for k, object_id in enumerate(ids)}
    objects, relations = [], []
    for object_id in ids:
        obj = raw["objects"][object_id]
        box = normalise_box_xyxy(xywh_to_xyxy([obj["x"], obj["y"], obj["w"], obj["h"]]), *size)
        objects.append(SceneObject(str(obj["name"]), tuple(obj.get("attributes") or ()), box))
        for rel in obj.get("relations") or ():
            if rel["object"] not in index:
                raise InvalidInstanceError(
                    f"{item}: relation {rel['name']!r} of object {object_id} names unknown object {rel['object']}"
                )
            relations.append(Relation(index[object_id], str(rel["name"]), index[rel["object"]]))
    return tuple(objects), tuple(relations)


def convert_db_instance(raw: Mapping[str, Any], *, instance_id: str, features_root: Path) -> Instance:
    """An original instance dict -> a validated `Instance` (feature files read from `features_root`)."""
    item = f"instance {instance_id!r}"
    datasets = raw["dataset"]
    if not isinstance(datasets, Mapping) or not datasets:
        raise InvalidInstanceError(f"{item}: 'dataset' must map dataset names to metadata, got {datasets!r}")
    first = next(iter(datasets.values()))
    paths = first["features_path"]
    is_video = isinstance(first["media"], list)
    frames = tuple(
        read_feature_file(features_root / p, item=f"{item} frame {k}")
        for k, p in enumerate([paths] if isinstance(paths, str) else paths)
    )
    region_size = _annotation_size(datasets, "regions_path", frames[0])
    graph_size = _annotation_size(datasets, "scene_graph_path", frames[0])
    objects, relations = _scene_graph(raw.get("scene_graph"), graph_size, item=item)
    return validate_instance(
        Instance(
            instance_id=instance_id,
            media_type="video" if is_video else "image",
            frames=frames,
            image_ids=tuple(f"{name}:{metadata['id']}" for name, metadata in datasets.items()),
            captions=tuple(c["text"] for c in raw.get("captions") or ()),
            qa_pairs=tuple(
                QAPair(q["question"], tuple(q["answer"]) if isinstance(q["answer"], list) else (q["answer"],))
                for q in raw.get("qa_pairs") or ()
            ),
            regions=tuple(
                Region(normalise_box_xyxy(xywh_to_xyxy(r["bbox"]), *region_size), r["caption"])
                for r in raw.get("regions") or ()
            ),
            objects=objects,
            relations=relations,
        )
    )


def count_db_rows(db_path: str | Path) -> int:
    """Number of rows in an instance database."""
    return count_rows(db_path, "instance database")


def read_instance_db(
    db_path: str | Path,
    features_root: str | Path,
    *,
    policy: ErrorPolicy = ErrorPolicy(),
    report: SkipReport | None = None,
) -> Iterator[Instance]:
    """Yield every valid instance of `db_path` in `data_id` order; bad rows raise or are counted in `report`.

    A file that is not an instance database raises `DatabaseFileError` naming it.
    """
    db_path, features_root = Path(db_path), Path(features_root)
    report = report if report is not None else SkipReport()
    for data_id, example_id, data in iter_rows(db_path, "instance database"):
        item = f"{db_path.name} row data_id={data_id} ({example_id})"
        try:
            raw = decode_row_data(data, item=item)
            yield convert_db_instance(raw, instance_id=str(example_id), features_root=features_root)
        except MissingFeaturesError as error:
            handle(error, MISSING_FEATURES, policy, report)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as error:
            if not isinstance(error, InvalidInstanceError):
                error = InvalidInstanceError(f"malformed instance ({error!r})")
            if not str(error).startswith(item):
                error = InvalidInstanceError(f"{item}: {error}")
            handle(error, INVALID, policy, report)
