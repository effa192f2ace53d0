"""The original's instruction augmentations: low-level paraphrases, CDF high-level keys, and
which instances each DTC task rewrites (emma_datasets paraphrasers.py and
high_level_key_processor.py; emma_policy's SimBot CR and action datasets). The arena tables
are generated in the original's formats; the key decoder is checked against the original's
own outputs (tests/data/high_level_keys.json, tests/make_high_level_reference.py)."""

from __future__ import annotations

import collections
import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from emma_jax.data.instances import Frame
from emma_jax.data.sources import arena, simbot
from emma_jax.data.tasks import downstream as ds
from emma_jax.data.tasks.downstream import high_level
from emma_jax.data.tasks.downstream import paraphrase as pp

LABELS = {
    "Apple": "Apple", "Bowl_01": "Bowl", "Hammer": "Hammer", "FoodPlate_01": "Plate", "CoffeeMug_Yellow": "Coffee Mug",
    "CoffeeMug_Boss": "Coffee Mug", "CoffeePot_01": "Coffee Pot", "MilkCarton_01": "Milk", "CoffeeBeans_01": "Coffee Beans",
    "Cereal_Box_01": "Cereal", "Desk_01": "Desk", "KitchenCounterSink_01": "Sink", "Water": "Water",
    "V_Monitor_Laser": "Computer", "Fridge_01": "Fridge", "FridgeUpper_02": "Fridge", "Table_01": "Table",
    "YesterdayMachine_01": "Time Machine", "Carrot_01": "Carrot", "Banana_01": "Banana", "Cake_02": "Cake",
    "ColorChangerStation": "Color Changer",
}  # fmt: skip
SYNONYMS = {asset: [label, f"{label} thing"] for asset, label in LABELS.items()}
SYNONYMS["V_Monitor_Laser"] = ["Laser Computer", "Laser Screen"]
SYNONYMS["Hammer"] = ["Hammer", "Mallet"]
PICKABLE = ("Apple", "Bowl_01", "Hammer", "CoffeeMug_Yellow")
NAMES = simbot.ObjectNames(asset_to_label=LABELS, special_names={"V_Monitor_Laser": "Laser Monitor"},
                           label_to_index={label: i for i, label in enumerate(sorted(set(LABELS.values())))})  # fmt: skip
PARAPHRASER = pp.Paraphraser(NAMES, arena.ArenaWords({k: tuple(v) for k, v in SYNONYMS.items()}, PICKABLE))
WRITER = ds.InstructionWriter(PARAPHRASER)
DRAWS = 2000


def draws(action, object_id="Apple", attributes=pp.ObjectAttributes("Apple"), held="Apple", n=DRAWS, seed=0):
    rng = np.random.default_rng(seed)
    return [PARAPHRASER(action, object_id, attributes, held, rng) for _ in range(n)]


def share(texts, predicate) -> float:
    return sum(map(predicate, texts)) / len(texts)


def without_prefixes(text: str) -> str:
    return re.sub(r"^(robot |now )?(use the hammer to )?(go )?", "", text)


# --- the arena's tables --------------------------------------------------------------------

def test_arena_tables_are_read_and_bad_ones_named(tmp_path):
    synonyms, manifest = tmp_path / "asset_synonyms_emnlp.json", tmp_path / "ObjectManifest.json"
    synonyms.write_text(json.dumps({"Apple": ["Apple", "Fruit"]}))
    manifest.write_text(json.dumps({"a": {"ObjectID": "Apple", "ObjectProperties": ["PICKUPABLE", "FOOD"]},
                                    "b": {"ObjectID": "Desk_01", "ObjectProperties": ["RECEPTACLE"]}}))  # fmt: skip
    words = arena.ArenaWords.from_files(synonyms, manifest)
    assert words.synonyms == {"Apple": ("Apple", "Fruit")} and words.pickable == ("Apple",)
    synonyms.write_text(json.dumps({"Apple": []}))
    with pytest.raises(ValueError, match=r"asset_synonyms_emnlp.json: asset 'Apple' needs a non-empty list"):
        arena.read_asset_synonyms(synonyms)
    manifest.write_text(json.dumps({"a": {"ObjectID": "Apple"}}))
    with pytest.raises(ValueError, match=r"ObjectManifest.json: manifest entry 'a' needs .*'ObjectProperties'"):
        arena.read_pickable_objects(manifest)
    manifest.write_text("{not json")
    with pytest.raises(ValueError, match=r"ObjectManifest.json: cannot read the object manifest"):
        arena.read_pickable_objects(manifest)


# --- low-level paraphrases -----------------------------------------------------------------

def test_held_objects_are_drawn_per_action_as_the_original():
    rng = np.random.default_rng(0)
    held = {kind: [PARAPHRASER.sample_held_object(kind, rng) for _ in range(DRAWS)] for kind in pp.WORDINGS}
    assert set(held["break"]) == {"Hammer"} and set(held["clean"]) == {"FoodPlate_01"}
    assert set(held["fill"]) == set(pp.VESSELS) and set(held["pour"]) == set(pp.POURABLES)
    assert set(held["pickup"]) == {None}  # pickup never holds anything
    for kind in ("goto", "toggle", "open", "close", "scan", "search"):  # p 1/2, any pickable object
        assert set(held[kind]) - {None} == set(PICKABLE)
        assert abs(held[kind].count(None) / DRAWS - 0.5) < 0.05, kind
    assert held["place"].count(None) == 0 and set(held["place"]) == set(PICKABLE)


def test_families_follow_the_attributes():
    plain = draws("pickup", attributes=pp.ObjectAttributes("Apple"))
    assert all(re.fullmatch(r"(collect|fetch|get|grab|pick up|take) the apple( thing)?\.", without_prefixes(t)) for t in plain)
    located = draws("goto", attributes=pp.ObjectAttributes("Apple", color="red", location="left"))
    forms = collections.Counter(
        "color_location" if re.search(r"the (red left|left red) ", t) else "location" if "left" in t
        else "color" if "red" in t else "plain" for t in located
    )  # fmt: skip
    assert set(forms) == {"plain", "color", "location", "color_location"}  # goto uses all four families
    assert all(f / DRAWS > 0.15 for f in forms.values()), forms
    search = draws("search", attributes=pp.ObjectAttributes("Apple", color="red", location="left"))
    assert not any("left" in t for t in search)  # search has no location family
    assert any("red" in t for t in search)
    clean_of_location = draws("open", attributes=pp.ObjectAttributes("Apple", location="middle"))
    assert any(t.endswith("on your middle.") for t in clean_of_location) and any("the middle apple" in t for t in clean_of_location)


def test_prefixes_follow_the_original_rates():
    texts = draws("pickup")
    go = share(texts, lambda t: re.match(r"^(robot |now )?go ", t) is not None)
    rare = share(texts, lambda t: t.startswith(("robot ", "now ")))
    assert abs(go - 0.5) < 0.04 and abs(rare - 0.05) < 0.015, (go, rare)
    goto = draws("goto")
    assert not any(re.match(r"^(robot |now )?go (go|move|navigate|get|head|approach)", t) for t in goto)  # no "go" before goto
    search = draws("search")
    unprefixed = [t for t in search if t.startswith(("where is", "do you see")) or " where is" in t or " do you see" in t]
    assert unprefixed and all(t.startswith(("where is", "do you see")) for t in unprefixed)


def test_a_special_readable_name_is_kept_only_in_the_plain_family():
    plain = draws("scan", object_id="V_Monitor_Laser", attributes=pp.ObjectAttributes("Laser Monitor"))
    assert all(without_prefixes(t).endswith("the laser monitor.") for t in plain)
    coloured = draws("scan", object_id="V_Monitor_Laser", attributes=pp.ObjectAttributes("Laser Monitor", color="black"))
    assert any("black laser computer" in t or "black laser screen" in t for t in coloured)
    assert not any("black laser monitor" in t for t in coloured)
    apple = draws("scan")
    assert any(t.endswith("apple thing.") for t in apple)  # an ordinary object always takes a synonym


def test_per_action_extras():
    sink = draws("toggle", object_id="KitchenCounterSink_01", attributes=pp.ObjectAttributes("Sink"))
    assert abs(share(sink, lambda t: "water" in t) - 0.2) < 0.03
    desk = draws("place", object_id="Desk_01", attributes=pp.ObjectAttributes("Desk"), held="Apple")
    put_down = share(desk, lambda t: "desk" not in t)
    assert abs(put_down - 0.1) < 0.03 and all("{" not in t for t in desk)
    assert all(re.search(r"\bapple( thing)?\b|\bit\b|deliver to", t) for t in desk)  # the held object is named, lowercased
    apple_target = draws("place", object_id="Apple", held="Bowl_01")
    assert all("apple" in t for t in apple_target)  # no put-down templates for an apple
    hammer = draws("break", object_id="Bowl_01", attributes=pp.ObjectAttributes("Bowl"), held="Hammer")
    suffixed = share(hammer, lambda t: t.endswith(" with the hammer."))
    assert abs(suffixed - (1 - 0.05 * 0.5) / 3) < 0.04, suffixed
    assert not any("use the hammer to" in t and t.endswith("with the hammer.") for t in hammer)
    clean = draws("clean", object_id="KitchenCounterSink_01", attributes=pp.ObjectAttributes("Sink"), held="FoodPlate_01")
    assert all("plate" in t and "sink thing" not in t for t in clean)  # names the held plate
    assert abs(share(clean, lambda t: t.endswith(" in the sink.")) - 0.5) < 0.04
    fill = draws("fill", object_id="KitchenCounterSink_01", attributes=pp.ObjectAttributes("Sink"), held="Bowl_01")
    assert abs(share(fill, lambda t: t.endswith(pp.FILL_SUFFIXES)) - 0.5) < 0.04
    pour = draws("pour", object_id="Bowl_01", attributes=pp.ObjectAttributes("Bowl"), held="MilkCarton_01")
    assert all("{" not in t for t in pour)
    poured = [t for t in pour if t.startswith(("pour", "put", "go pour", "go put"))]
    assert all(re.search(r"\bmilk\b.* (in|into) the bowl", t) for t in poured)
    filled = [t for t in pour if re.match(r"^(robot |now )?(go )?fill", t)]
    assert filled and all(t.endswith("with milk") for t in filled)


def test_bad_requests_are_named():
    rng = np.random.default_rng(0)
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="action type 'Throw' cannot be paraphrased"):
        PARAPHRASER("Throw", "Apple", pp.ObjectAttributes("Apple"), None, rng)
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="a place paraphrase needs the object the agent holds"):
        PARAPHRASER("place", "Desk_01", pp.ObjectAttributes("Desk"), None, rng)
    with pytest.raises(simbot.InvalidSimBotInstanceError, match=r"asset 'Lamp_01_1000' \(object 'Lamp_01_1000'\) has no entry in the asset synonyms"):
        PARAPHRASER("pickup", "Lamp_01_1000", pp.ObjectAttributes("Lamp"), None, rng)
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="a pour paraphrase needs a held vessel"):
        PARAPHRASER("pour", "Bowl_01", pp.ObjectAttributes("Bowl"), "Apple", rng)


# --- CDF high-level keys -------------------------------------------------------------------

def test_keys_decode_as_the_original_decodes_them():
    """Every stored key decodes to the original's fields; the one difference on purpose: a value
    the ambiguity flag's removal leaves with a trailing `_` ("green_") loses it."""
    reference = json.loads((Path(__file__).parent / "data" / "high_level_keys.json").read_text())
    assert len(reference["cases"]) >= 16
    for case in reference["cases"]:
        expected = {k: v.rstrip("_") if isinstance(v, str) else v for k, v in case["fields"].items()}
        assert high_level.decode_key(case["key"]) == expected, case["key"]


def test_high_level_instructions_fill_every_slot_from_the_key():
    writer = high_level.HighLevelInstructions(PARAPHRASER)
    rng = np.random.default_rng(0)
    key = "action--pickup_target-object--Apple_from-receptacle--Fridge_01_from-receptacle-is-container-x7d2"
    texts = [writer(key, rng) for _ in range(400)]
    assert all("{" not in t and "apple" in t and "fridge" in t for t in texts)
    assert all("stacked" not in t for t in texts)
    assert abs(share(texts, lambda t: t.startswith(high_level.PREFIXES)) - 0.2) < 0.06
    usable, _ = writer.usable_templates(key)
    assert usable and all("{from_receptacle}" not in t and "{target_object_color}" not in t for t in usable)
    assert all("{from_container}" in t for t in usable)  # the container swap: only container templates
    coloured, _ = writer.usable_templates("action--pickup_target-object--Bowl_01_target-object-color--red_"
                                          "target-object-is-ambiguous_from-receptacle--Table_01-zz")  # fmt: skip
    assert coloured and all("{target_object_color}" in t for t in coloured)  # ambiguous: colour templates only
    repair = [writer("action--interact_interaction-object--YesterdayMachine_01_target-object--Bowl_01-6", rng) for _ in range(50)]
    converted = [writer("action--interact_interaction-object--YesterdayMachine_01_target-object--Carrot_01_converted-object--Banana_01-5", rng)
                 for _ in range(50)]  # fmt: skip
    assert any(re.search(r"\b(fix|repair|restore)\b", t) for t in repair) and not any("banana" in t for t in repair)
    assert all("carrot" in t for t in converted) and any("banana" in t for t in converted)
    without_beans = {k: tuple(v) for k, v in SYNONYMS.items() if k != "CoffeeBeans_01"}
    sparse = high_level.HighLevelInstructions(pp.Paraphraser(NAMES, arena.ArenaWords(without_beans, PICKABLE)))
    assert "apple" in sparse("action--break_target-object--Apple-1", rng)  # a fixed slot's asset missing: other keys still work


def test_bad_keys_are_named():
    writer = high_level.HighLevelInstructions(PARAPHRASER)
    rng = np.random.default_rng(0)
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="no templates for action 'juggle'"):
        writer("action--juggle_target-object--Apple-1", rng)
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="target-object 'Pear_01' is not an arena asset"):
        writer("action--break_target-object--Pear_01-1", rng)
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="no template of action 'pickup' has all its slots"):
        writer("action--pickup_target-object--Apple-1", rng)  # pickup needs where it is picked from
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="has no action"):
        high_level.decode_key("target-object--Apple-1")
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="instance x: a CDF augmentation needs its cdf_highlevel_key, got ''"):
        instance(cdf_key="")


# --- which instances each task rewrites ----------------------------------------------------

def frame(classes, seed=0) -> Frame:
    rng = np.random.default_rng(seed)
    n = len(classes)
    boxes = np.asarray([[0.1 * i, 0.1, 0.1 * i + 0.3, 0.5] for i in range(n)], np.float32)
    return Frame(rng.uniform(0, 1, 1024).astype(np.float32), rng.uniform(0, 1, (n, 2048)).astype(np.float32), boxes,
                 np.asarray(classes, np.int32), 300, 300)  # fmt: skip


class Words:
    """A tokenizer stand-in: the formatters' strings are what these tests read."""

    def encode(self, text, *, add_special_tokens=True, max_length=None):
        return [1] * min(len(text.split()), max_length or 64)

    def token_to_id(self, token):
        return 2


TABLE = NAMES.label_to_index["Table"]
PIXEL_BOX = [30, 30, 90, 150]  # region 0 of `frame`: [0, 0.1, 0.3, 0.5] in 300x300 pixels


def instance(action_type="Place", *, object_id="Table_01", attributes=None, synthetic=True, vision=False, cdf_key=None,
             held="Apple"):  # fmt: skip
    payload = {"id": object_id, "colorImageIndex": 0, "mask": PIXEL_BOX}
    if attributes is not None:
        payload["attributes"] = attributes
    row = {"mission_id": "1_Pickup_and_Deliver", "human_id": "1", "instruction_id": "1",
           "instruction": {"instruction": "the stored text", "actions": [0]}, "synthetic": synthetic,
           "vision_augmentation": vision, "cdf_augmentation": cdf_key is not None, "cdf_highlevel_key": cdf_key,
           "actions": [{"id": 0, "type": action_type, "colorImages": ["img_0.png"], "inventory_object_id": held,
                        action_type.lower(): {"object": payload}}]}  # fmt: skip
    return simbot.parse_instance(row, "x")


def routing(inst, rng, **kwargs):
    return ds.format_contextual_routing(inst, [frame([TABLE, 1, 2])], Words(), NAMES, rng=rng, writer=WRITER,
                                        negative_pool=[frame([1, 2], seed=3)], **kwargs)  # fmt: skip


def test_routing_rewords_synthetic_instructions_and_draws_the_held_object():
    rng = np.random.default_rng(0)
    inst = instance(attributes={"readable_name": "Table", "location": "left"})
    assert inst.paraphrasable
    examples = [routing(inst, rng, negative_proba=0.5, missing_inventory_proba=(0.35, 0.2)) for _ in range(400)]
    assert not any("the stored text" in e.source_text for e in examples)
    held = collections.Counter(re.search(r"inventory: (\w[\w ]*)\.", e.source_text).group(1) for e in examples)
    assert set(held) <= {"apple", "bowl", "hammer", "coffee mug", "empty"} and len(held) >= 4  # drawn from the manifest
    missing = [e for e in examples if e.group == "<act><missing_inventory>"]
    assert missing and all("inventory: empty." in e.source_text for e in missing)
    assert {e.target_text.split(" ", 1)[1] for e in missing} <= {"apple", "bowl", "hammer", "coffee mug"}
    negatives = [e for e in examples if e.group == "<act><no_match>"]
    positives = [e for e in examples if e.group == "<act><one_match>"]
    assert negatives and not any("left" in e.source_text for e in negatives)  # location dropped for <no_match>
    assert any("left" in e.source_text for e in positives)
    validation = ds.format_contextual_routing(inst, [frame([TABLE])], Words(), NAMES, rng=None, writer=WRITER)
    assert "the stored text" in validation.source_text  # no random stream: no rewrite
    human = instance(synthetic=False)
    assert "the stored text" in routing(human, rng, negative_proba=0.0).source_text
    ambiguous = dataclasses.replace(inst, ambiguous=True)
    drawn = [routing(ambiguous, rng, negative_proba=0.0) for _ in range(40)]
    assert all("the stored text" in e.source_text and e.group == "<act><too_many_matches>" for e in drawn)
    assert len({re.search(r"inventory: ([\w ]+)\.", e.source_text).group(1) for e in drawn}) >= 3  # held objects drawn


def test_cdf_instances_take_their_instruction_from_the_key():
    rng = np.random.default_rng(0)
    key = "action--place_target-object--Apple_to-receptacle--Fridge_01_to-receptacle-is-container-0"
    inst = instance("Place", object_id="Fridge_01", synthetic=False, cdf_key=key)
    assert inst.paraphrasable and simbot.feature_paths(inst, Path("f")) == [Path("f/img_0.pt")]
    examples = [routing(inst, rng, negative_proba=0.4, missing_inventory_proba=(0.35, 0.2)) for _ in range(300)]
    assert all("apple" in e.source_text and "fridge" in e.source_text for e in examples)
    groups = collections.Counter(e.group for e in examples)
    assert abs(groups["<act><missing_inventory>"] / 300 - 0.6 * 0.35) < 0.07, groups  # CDF: only after a positive
    action = ds.format_action_execution(inst, [[frame([NAMES.label_to_index["Fridge"]])]], Words(), NAMES, rng=rng, writer=WRITER)
    assert "the stored text" not in action.source_text and "fridge" in action.source_text


def test_action_execution_rewords_vision_augmentations_only():
    rng = np.random.default_rng(0)
    frames = [[frame([TABLE])]]
    vision = instance("Pickup", object_id="Apple", vision=True, held=None, attributes={"readable_name": "Apple", "color": "red"})
    texts = [ds.format_action_execution(vision, frames, Words(), NAMES, rng=rng, writer=WRITER).source_text for _ in range(100)]
    assert not any("the stored text" in t for t in texts) and all("apple" in t.split("<<commander>>")[1] for t in texts)
    assert all("inventory: empty." in t for t in texts)  # pickup never holds an object
    synthetic = instance("Pickup", object_id="Apple")
    assert "the stored text" in ds.format_action_execution(synthetic, frames, Words(), NAMES, rng=rng, writer=WRITER).source_text


def test_grounding_rewords_the_chosen_search_object():
    rng = np.random.default_rng(0)
    row_instance = instance("Search", synthetic=True, vision=True, held=None)
    search = dict(row_instance.actions[0].data)
    search["object"] = {"id": ["Apple", "Bowl_01"], "mask": [PIXEL_BOX, PIXEL_BOX],
                        "attributes": [{"readable_name": "Apple", "color": "green"}, {"readable_name": "Bowl", "color": "blue"}]}
    action = simbot.SimBotAction(0, "Search", ("img_0.png",), search)
    inst = simbot.SimBotInstance("s", "1_Toggle", "1", "1", "the stored text", (action,), synthetic=True, vision_augmentation=True)
    examples = [ds.format_visual_grounding(inst, [frame([NAMES.label_to_index["Apple"], NAMES.label_to_index["Bowl"]])], Words(),
                                           NAMES, rng=rng, writer=WRITER, negative_proba=0.0) for _ in range(200)]  # fmt: skip
    for example in examples:
        text = example.source_text.split("<<commander>>")[1]
        assert ("apple" in text) != ("bowl" in text)
        assert "green" not in text or "apple" in text  # the colour belongs to the object named
        assert "blue" not in text or "bowl" in text
    assert any("green apple" in e.source_text for e in examples) and any("blue bowl" in e.source_text for e in examples)


def test_a_run_config_turns_paraphrasing_on_with_the_arena_files(tmp_path, caplog):
    import ml_collections

    from emma_jax.training import downstream_data

    config = ml_collections.ConfigDict({"downstream": ds.downstream_settings()})
    assert downstream_data.instruction_writer(config) is None  # the default: stored texts
    config.downstream.asset_synonyms = str(tmp_path / "asset_synonyms_emnlp.json")
    with pytest.raises(ValueError, match="needs downstream.asset_synonyms, downstream.object_manifest and downstream.arena_definitions"):
        downstream_data.instruction_writer(config)
    (tmp_path / "asset_synonyms_emnlp.json").write_text(json.dumps(SYNONYMS))
    (tmp_path / "ObjectManifest.json").write_text(json.dumps({a: {"ObjectID": a, "ObjectProperties": ["PICKUPABLE"]} for a in PICKABLE}))
    (tmp_path / "arena_definitions.json").write_text(json.dumps({"asset_to_label": LABELS, "special_asset_to_readable_name": {},
                                                                  "label_to_idx": NAMES.label_to_index}))  # fmt: skip
    config.downstream.update(object_manifest=str(tmp_path / "ObjectManifest.json"), arena_definitions=str(tmp_path / "arena_definitions.json"))
    writer = downstream_data.instruction_writer(config)
    assert writer.paraphraser.words.pickable == PICKABLE and writer.paraphraser.names.asset_to_label == LABELS
    split = ds_split([instance(), instance(synthetic=False)])
    with caplog.at_level("WARNING"):
        downstream_data.warn_unparaphrased(split, None)
    assert "1 instructions are augmentations" in caplog.text and "downstream.asset_synonyms" in caplog.text


def ds_split(instances):
    from emma_jax.data import downstream_pipeline as dp

    return dp.DownstreamSplit(instances, lambda i: [[frame([TABLE])]], [], NAMES)
