"""The arena's word tables the original's paraphrasers read (emma_datasets `constants/simbot`).

- `asset_synonyms_emnlp.json` (or `asset_synonyms.json`): asset id -> the names people use for
  it (`"Computer_Monitor_01": ["Computer", "Monitor", ...]`).
- `ObjectManifest.json`: the arena's objects; those with the `PICKUPABLE` property are what an
  instruction may say the agent holds.

Users bring these files (they ship with the original's datasets package); nothing is downloaded.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Mapping


@dataclasses.dataclass(frozen=True)
class ArenaWords:
    """Synonyms per asset and the ids of the objects an agent can pick up."""

    synonyms: Mapping[str, tuple[str, ...]]
    pickable: tuple[str, ...]

    @classmethod
    def from_files(cls, synonyms_path: str | Path, manifest_path: str | Path) -> "ArenaWords":
        return cls(synonyms=read_asset_synonyms(synonyms_path), pickable=read_pickable_objects(manifest_path))


def _read_json(path: str | Path, what: str) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: cannot read {what} ({error})") from None


def read_asset_synonyms(path: str | Path) -> dict[str, tuple[str, ...]]:
    """asset id -> its synonyms; a file that is not an object of non-empty string lists is named."""
    table = _read_json(path, "the asset synonyms (emma_datasets' asset_synonyms_emnlp.json)")
    if not isinstance(table, dict):
        raise ValueError(f"{path}: asset synonyms must be a JSON object of asset id -> list of names")
    for asset, names in table.items():
        if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
            raise ValueError(f"{path}: asset {asset!r} needs a non-empty list of names, got {names!r}")
    return {asset: tuple(names) for asset, names in table.items()}


def read_pickable_objects(path: str | Path) -> tuple[str, ...]:
    """The `ObjectID`s of the manifest's entries whose `ObjectProperties` hold `PICKUPABLE`, in file order."""
    manifest = _read_json(path, "the object manifest (emma_datasets' ObjectManifest.json)")
    if not isinstance(manifest, dict):
        raise ValueError(f"{path}: the object manifest must be a JSON object of entries")
    pickable = []
    for key, entry in manifest.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("ObjectID"), str) or not isinstance(
            entry.get("ObjectProperties"), list
        ):
            raise ValueError(f"{path}: manifest entry {key!r} needs an 'ObjectID' string and an 'ObjectProperties' list")
        if "PICKUPABLE" in entry["ObjectProperties"]:
            pickable.append(entry["ObjectID"])
    if not pickable:
        raise ValueError(f"{path}: no manifest entry has the PICKUPABLE property")
    return tuple(pickable)
