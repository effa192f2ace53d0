"""A directory format for features from your own extractor: one `.npz` per frame + `annotations.jsonl`.

```
<root>/annotations.jsonl     one JSON object per line, one line per instance:
    {"instance_id": str, "features": ["<frame file relative to root>", ...],
     "media_type": "image" | "video", "image_ids": [str], "captions": [str],
     "qa_pairs": [{"question": str, "answers": [str]}],
     "regions": [{"box": [x1, y1, x2, y2], "caption": str}],
     "objects": [{"name": str, "attributes": [str], "box": [x1, y1, x2, y2]}],
     "relations": [[subject index, predicate, object index]]}
<root>/<frame file>.npz      scene_features (1024,), region_features (N, 2048),
                             boxes (N, 4) xyxy in pixels of width x height,
                             width (), height (), region_classes (N,) optional (-1 = unknown)
```

Annotation boxes are normalised xyxy in [0, 1]; frame boxes are pixels, as extractors give them.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from emma_jax.data.instances import (
    Frame,
    Instance,
    InvalidInstanceError,
    annotations_to_json,
    check_image_size,
    instance_from_json,
    validate_frame,
)
from emma_jax.data.sources.errors import (
    INVALID,
    MISSING_FEATURES,
    ErrorPolicy,
    MissingFeaturesError,
    SkipReport,
    handle,
)
from emma_jax.data.sources.zip_members import member_problem, read_member

ANNOTATIONS_FILE = "annotations.jsonl"
FEATURES_DIR = "features"
_REQUIRED_ARRAYS = ("scene_features", "region_features", "boxes", "width", "height")
MAX_NPZ_MEMBER_BYTES = 256 << 20  # one frame's array; real ones are under 1 MB


def _npy_problem(data: bytes) -> str | None:
    """Why an `.npy` member must not be loaded (header, dtype, or a size its bytes do not hold)."""
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        if version not in ((1, 0), (2, 0)):
            return f"unsupported .npy version {version}"
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(stream)
    except (ValueError, SyntaxError, TypeError) as error:
        return f"unreadable .npy header ({error})"
    if dtype.kind not in "fiub":
        return f"dtype {dtype} is not numeric"
    if stream.tell() + math.prod(shape) * dtype.itemsize != len(data):
        return f"shape {shape} of {dtype} does not match its {len(data) - stream.tell()} bytes"
    return None


def read_npz_arrays(path: Path, *, item: str) -> dict[str, np.ndarray]:
    """The arrays of an `.npz` file we did not write: members capped before reading, headers
    checked against their bytes before numpy allocates, no pickles."""
    arrays = {}
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                problem = member_problem(info, max_bytes=MAX_NPZ_MEMBER_BYTES)
                data = read_member(archive, info) if problem is None else b""
                problem = problem or _npy_problem(data)
                if problem:
                    raise InvalidInstanceError(f"{item}: feature file {path}: {problem}")
                arrays[info.filename.removesuffix(".npy")] = np.load(io.BytesIO(data), allow_pickle=False)
    except InvalidInstanceError:
        raise
    except Exception as error:  # anything else that parsing hostile bytes raises is the file's fault
        raise InvalidInstanceError(f"{item}: cannot read feature file {path} ({error!r})") from None
    return arrays


def read_frame_npz(path: Path, *, item: str) -> Frame:
    """One frame file -> a validated `Frame` (boxes divided by its width and height)."""
    if not path.is_file():
        raise MissingFeaturesError(f"{item}: feature file {path} does not exist")
    values = read_npz_arrays(path, item=item)
    missing = [k for k in _REQUIRED_ARRAYS if k not in values]
    if missing:
        raise InvalidInstanceError(f"{item}: feature file {path} lacks arrays {missing}")
    if values["width"].size != 1 or values["height"].size != 1:
        raise InvalidInstanceError(f"{item}: feature file {path}: width and height must be single numbers")
    width, height = int(values["width"]), int(values["height"])
    check_image_size(width, height, item=f"{item} ({path})")
    region_features = values["region_features"].astype(np.float32)
    scale = np.array([width, height, width, height], np.float32)
    frame = Frame(
        scene_features=values["scene_features"].astype(np.float32),
        region_features=region_features,
        boxes=values["boxes"].astype(np.float32) / scale,
        region_classes=values.get("region_classes", np.full(len(region_features), -1)).astype(np.int32),
        width=width,
        height=height,
    )
    validate_frame(frame, item=f"{item} ({path})")
    return frame


def write_directory(instances: Iterable[Instance], root: str | Path) -> int:
    """Write `instances` in the directory format under `root`; returns how many were written."""
    root = Path(root)
    (root / FEATURES_DIR).mkdir(parents=True, exist_ok=True)
    count = 0
    with open(root / ANNOTATIONS_FILE, "w", encoding="utf-8") as out:
        for instance in instances:
            names = []
            for k, frame in enumerate(instance.frames):
                name = f"{FEATURES_DIR}/{_safe_name(instance.instance_id)}_{k}.npz"
                scale = np.array([frame.width, frame.height, frame.width, frame.height], np.float32)
                np.savez(
                    root / name,
                    scene_features=frame.scene_features,
                    region_features=frame.region_features,
                    boxes=frame.boxes * scale,
                    region_classes=frame.region_classes,
                    width=np.int32(frame.width),
                    height=np.int32(frame.height),
                )
                names.append(name)
            line = {"instance_id": instance.instance_id, "features": names, **annotations_to_json(instance)}
            out.write(json.dumps(line, ensure_ascii=False) + "\n")
            count += 1
    return count


def _safe_name(instance_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in instance_id)


def read_directory(
    root: str | Path, *, policy: ErrorPolicy = ErrorPolicy(), report: SkipReport | None = None
) -> Iterator[Instance]:
    """Yield the valid instances of a directory, in file order; bad lines raise or are counted in `report`."""
    root = Path(root)
    path = root / ANNOTATIONS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist (expected the annotations of a directory dataset)")
    report = report if report is not None else SkipReport()
    with open(path, encoding="utf-8") as lines:
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            item = f"{path} line {number}"
            try:
                yield _line_to_instance(line, root, item=item)
            except MissingFeaturesError as error:
                handle(error, MISSING_FEATURES, policy, report)
            except InvalidInstanceError as error:
                handle(error, INVALID, policy, report)


def _line_to_instance(line: str, root: Path, *, item: str) -> Instance:
    try:
        entry = json.loads(line)
        instance_id, features = str(entry["instance_id"]), list(entry["features"])
    except (json.JSONDecodeError, RecursionError, KeyError, TypeError) as error:
        raise InvalidInstanceError(f"{item}: not an instance line ({error!r})") from None
    item = f"{item} (instance {instance_id!r})"
    if not all(isinstance(name, str) for name in features):
        raise InvalidInstanceError(f"{item}: 'features' must list frame file names")
    frames = tuple(read_frame_npz(root / name, item=f"{item} frame {k}") for k, name in enumerate(features))
    try:
        return instance_from_json(instance_id, entry, frames)
    except InvalidInstanceError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as error:
        raise InvalidInstanceError(f"{item}: malformed annotations ({error!r})") from None
