"""The original's NLVR2 databases: `dataset(data_id, example_id, data)` rows of emma-datasets'
`NlvrInstance` JSON (`identifier`, `sentence`, `label`, `synset`, `left_url`, `right_url`), with
one feature file per image pair, `{features_dir}/{split-set-pair}.pt`, holding the two images as
`{"frames": [{"image", "features": {...}}, {...}]}` (left, then right)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator, Mapping

from emma_jax.data.instances import InvalidInstanceError
from emma_jax.data.sources.errors import INVALID, MISSING_FEATURES, ErrorPolicy, MissingFeaturesError, SkipReport, handle
from emma_jax.data.sources.simbot import read_action_frames
from emma_jax.data.sources.sqlite_rows import decode_json_row, iter_rows
from emma_jax.data.tasks.nlvr2 import Nlvr2Instance, feature_id

_TEXT_KEYS = ("identifier", "sentence", "label")


def parse_nlvr2_row(raw: Any, features_dir: Path, *, item: str) -> Nlvr2Instance:
    """One decoded row and its pair's feature file -> an `Nlvr2Instance`; errors name `item`."""
    bad = [k for k in _TEXT_KEYS if not isinstance(raw, Mapping) or not isinstance(raw.get(k), str) or not raw[k].strip()]
    if bad:
        raise InvalidInstanceError(f"{item}: an NLVR2 row needs non-empty strings {list(_TEXT_KEYS)}; {bad} are missing or empty")
    if raw["identifier"].count("-") != 3:
        raise InvalidInstanceError(f"{item}: identifier {raw['identifier']!r} is not split-set-pair-sentence")
    path = features_dir / f"{feature_id(raw['identifier'])}.pt"
    if not path.is_file():
        raise MissingFeaturesError(f"{item}: feature file {path} does not exist")
    frames = read_action_frames(path, item=item)
    if len(frames) != 2:
        raise InvalidInstanceError(f"{item}: {path} has {len(frames)} frames; an NLVR2 pair has 2 (left, right)")
    return Nlvr2Instance(raw["identifier"], raw["sentence"], raw["label"], (frames[0], frames[1]))


def read_nlvr2_db(
    db_path: str | Path, features_dir: str | Path, *, policy: ErrorPolicy = ErrorPolicy(), report: SkipReport | None = None
) -> Iterator[Nlvr2Instance]:
    """Every usable instance of an NLVR2 database in `data_id` order; bad rows raise or are counted."""
    db_path, features_dir = Path(db_path), Path(features_dir)
    report = report if report is not None else SkipReport()
    for data_id, example_id, data in iter_rows(db_path, "NLVR2 database"):
        item = f"{db_path.name} row data_id={data_id} ({example_id})"
        try:
            yield parse_nlvr2_row(decode_json_row(data), features_dir, item=item)
        except MissingFeaturesError as error:
            handle(error, MISSING_FEATURES, policy, report)
        except ValueError as error:  # InvalidInstanceError, or a row that does not decode
            handle(error if str(error).startswith(item) else InvalidInstanceError(f"{item}: {error}"), INVALID, policy, report)
