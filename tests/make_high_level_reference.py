"""Remake tests/data/high_level_keys.json by decoding KEYS with the original's own decoder.

    python tests/make_high_level_reference.py PATH/TO/high_level_key_processor.py
    # needs pydantic (its `pydantic.v1` API); the file is emma_datasets'
    # src/emma_datasets/datamodels/datasets/utils/simbot_utils/high_level_key_processor.py

The original module is loaded with its emma_datasets imports stubbed (the arena table knows the
assets of KEYS) and `DecodedKey.from_raw_string` decodes each key; the fields it sets are
stored by their key names. The original's code stays where it is: only its outputs are kept.
"""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path
from typing import Any, Optional

OUTPUT = Path(__file__).parent / "data" / "high_level_keys.json"
ASSETS = ("Apple", "Bowl_01", "Carrot_01", "CoffeeMug_Yellow", "Fridge_01", "FridgeUpper_02", "Table_01", "Cake_02",
          "YesterdayMachine_01", "ColorChangerStation", "KitchenCounterSink_01", "Banana_01", "Desk_01", "Hammer")  # fmt: skip
KEYS = (
    "action--pickup_target-object--Apple_from-receptacle--Fridge_01_from-receptacle-is-container-x7d2",
    "action--pickup_target-object--Apple_from-receptacle--Table_01-4f1a",
    "action--pickup_target-object--Bowl_01_target-object-color--red_from-receptacle--FridgeUpper_02-a1b2c3",
    "action--pickup_target-object--Bowl_01_target-object-is-ambiguous_target-object-color--blue_from-receptacle--Desk_01-zz",
    "action--pickup_target-object--Bowl_01_target-object-color--green_target-object-is-ambiguous-q9",
    "action--pickup_target-object--Cake_02_stacked-object--Bowl_01_stacked-object-color--white-77",
    "action--place_target-object--Apple_to-receptacle--Fridge_01_to-receptacle-is-container-0",
    "action--place_target-object--CoffeeMug_Yellow_to-receptacle--Table_01_to-receptacle-color--black-k",
    "action--fill_target-object--CoffeeMug_Yellow_interaction-object--KitchenCounterSink_01-abc",
    "action--clean_target-object--Bowl_01_interaction-object--KitchenCounterSink_01-8",
    "action--break_target-object--Bowl_01-1",
    "action--break_target-object--Bowl_01_target-object-color--red-2",
    "action--interact_interaction-object--YesterdayMachine_01_target-object--Carrot_01_converted-object--Banana_01-5",
    "action--interact_interaction-object--YesterdayMachine_01_target-object--Bowl_01-6",
    "action--interact_interaction-object--ColorChangerStation_target-object--Apple_converted-object-color--blue-7",
    "action--pour_target-object--CoffeeMug_Yellow_to-receptacle--Bowl_01-9",
)  # fmt: skip


def load_original(path: Path) -> types.ModuleType:
    stubs = {
        "emma_datasets.constants.simbot.high_level_templates": {"OBJECT_META_TEMPLATE": {}},
        "emma_datasets.constants.simbot.simbot": {
            "get_arena_definitions": lambda: {"asset_to_label": {a: a for a in ASSETS}},
            "get_object_synonym": lambda asset: [asset],
        },
    }
    for name, attributes in stubs.items():
        module = types.ModuleType(name)
        module.__dict__.update(attributes)
        sys.modules[name] = module
    source = path.read_text().replace("from pydantic import", "from pydantic.v1 import")
    module = types.ModuleType("original_high_level_key_processor")
    sys.modules[module.__name__] = module
    exec(compile(source, str(path), "exec"), module.__dict__)  # noqa: S102 - the original's module, run once offline
    module.DecodedKey.update_forward_refs(Optional=Optional, Any=Any)
    return module


def main() -> None:
    original = load_original(Path(sys.argv[1]))
    cases = []
    for key in KEYS:
        decoded = original.DecodedKey.from_raw_string(key).dict(by_alias=True, exclude_none=True)
        decoded.pop("raw_high_level_key")
        cases.append({"key": key, "fields": decoded})
    OUTPUT.write_text(json.dumps({"assets": ASSETS, "cases": cases}, indent=1) + "\n")
    print(f"wrote {len(cases)} decoded keys to {OUTPUT}")


if __name__ == "__main__":
    main()
