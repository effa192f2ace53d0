"""DTC formatters and the SimBot reader: exact strings, frame numbering, masks, augmentations, errors."""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import pytest

from emma_jax import vocabulary
from emma_jax.data.batch import IGNORE_LABEL, BatchShape, collate
from emma_jax.data.instances import Frame
from emma_jax.data.sources import simbot
from emma_jax.data.tasks import downstream as ds
from emma_jax.data.tokenizer import load_tokenizer

NAMES = simbot.ObjectNames(
    asset_to_label={"TableRound_02": "Table", "Hammer": "Hammer", "Apple": "Apple", "Mug": "Mug", "V_Monitor_Laser": "Computer"},
    special_names={"V_Monitor_Laser": "Laser Monitor"},
    label_to_index={"Table": 0, "Hammer": 1, "Apple": 2, "Mug": 3},
)


@pytest.fixture(scope="module")
def tokenizer(fixtures_dir):
    return load_tokenizer(fixtures_dir / "heriot-watt" / "emma-base", "combined")


@pytest.fixture(scope="module")
def train_db(fixtures_dir):
    return fixtures_dir / "storage" / "fixtures" / "db" / "simbot_instructions_train.db"


@pytest.fixture(scope="module")
def valid_db(fixtures_dir):
    return fixtures_dir / "storage" / "fixtures" / "db" / "simbot_instructions_valid.db"


def frame_with(boxes, classes, seed=0) -> Frame:
    rng = np.random.default_rng(seed)
    n = len(boxes)
    return Frame(
        scene_features=rng.uniform(0, 1, 1024).astype(np.float32),
        region_features=rng.uniform(0, 1, (n, 2048)).astype(np.float32),
        boxes=np.asarray(boxes, np.float32),
        region_classes=np.asarray(classes, np.int32),
        width=300,
        height=300,
    )


def pixel_frame(target_mask, position: int, num_regions: int, target_class: int, seed: int = 0) -> Frame:
    """A frame whose region `position` is exactly the mask's box; the others are far from it."""
    boxes = [[0.0, 0.0, 0.05 + 0.01 * i, 0.05] for i in range(num_regions)]
    boxes[position] = simbot.object_box(target_mask).tolist()
    classes = [9] * num_regions
    classes[position] = target_class
    return frame_with(boxes, classes, seed)


def hammer_row() -> dict:
    """Fixture train row 0 in miniature: Look, Goto the round table (image 1 of 2), Pickup the hammer."""
    return {
        "mission_id": "1090758_Break_Object_CoffeeMug_Boss_1_ManagerDesk_10001_Hammer_1_In_OfficeLayout1C_mirror",
        "human_id": "1",
        "instruction_id": "1",
        "instruction": {
            "instruction": "pick up the hammer from the round table",
            "actions": [1, 2, 3],
            "question_answers": [
                {"question": "Where is the hammer?", "answer": "the hammer is on the table in the breakroom",
                 "question_necessary": True, "question_type": "where is", "question_target": "hammer"},
            ],
        },
        "actions": [
            {"id": 1, "type": "Look", "colorImages": ["look.png"], "look": {"direction": "Around", "magnitude": 100}},
            {"id": 2, "type": "Goto", "colorImages": ["g0.png", "g1.png"],
             "goto": {"object": {"id": "TableRound_02_10000", "colorImageIndex": 1, "mask": [[60 * 300 + 30, 60], [61 * 300 + 30, 60]]}}},
            {"id": 3, "type": "Pickup", "colorImages": ["p0.png"],
             "pickup": {"object": {"id": "Hammer_1", "colorImageIndex": 0, "mask": [30, 150, 120, 174]}}},
        ],
    }  # fmt: skip


def hammer_frames():
    row = hammer_row()
    table_mask = row["actions"][1]["goto"]["object"]["mask"]
    hammer_mask = row["actions"][2]["pickup"]["object"]["mask"]
    return [
        [frame_with([[0.1, 0.1, 0.3, 0.3]], [9], seed=1)],
        [frame_with([[0.5, 0.5, 0.9, 0.9]], [9], seed=2), pixel_frame(table_mask, 2, 4, 0, seed=3)],
        [pixel_frame(hammer_mask, 0, 3, 1, seed=4)],
    ]


# --- reader ------------------------------------------------------------------------------

def test_reader_decodes_every_fixture_row(train_db, valid_db):
    train, valid = simbot.read_instances(train_db), simbot.read_instances(valid_db)
    assert len(train) == len(valid) == 10
    first = train[0]
    assert first.instruction == "pick up the hammer from the round table"
    assert [a.type for a in first.actions] == ["Look", "Goto", "Pickup"]
    assert [a.final for a in first.actions] == [False, False, True]
    assert first.actions[1].frame_index == 1 and first.actions[1].object_id == "TableRound_02_10000"
    assert len(first.necessary_question_answers) == 2
    assert first.mission_type == "Break_Object"
    assert train[2].actions[0].room == "Lab2"
    assert {i.mission_type for i in valid} >= {"Clean_and_Deliver", "Pour_into_Container", "Freeze_and_Deliver"}


def test_mission_type_parses_the_id():
    assert simbot.mission_type("1012940_Pickup_and_Deliver_Radio_01_Broken_1_In_OfficeLayout3") == "Pickup_and_Deliver"
    assert simbot.mission_type("1110716_Toggle_Printer_3D_10000_In_OfficeLayout1B_mirror") == "Toggle"
    assert simbot.mission_type("42_Something_Else") is None


def test_run_length_mask_becomes_inclusive_index_box():
    # rows 10..12, columns 20..29: the box is min/max *index* (torchvision), divided by 300
    runs = [[y * 300 + 20, 10] for y in (10, 11, 12)]
    np.testing.assert_allclose(simbot.object_box(runs), np.array([20, 10, 29, 12]) / 300, rtol=1e-6)
    np.testing.assert_allclose(simbot.object_box([3, 4, 150, 299]), np.array([3, 4, 150, 299]) / 300, rtol=1e-6)
    mask = simbot.decompress_mask([[299, 2]])  # a run wraps onto the next row
    assert mask[0, 299] and mask[1, 0] and mask.sum() == 2
    with pytest.raises(ValueError, match="leaves"):
        simbot.decompress_mask([[89999, 2]])


def test_object_names_follow_the_original_lookup():
    assert NAMES.readable("TableRound_02_10000") == "Table"
    assert NAMES.readable("V_Monitor_Laser_1000") == "Laser Monitor"
    assert NAMES.readable("Unknown_Thing_3") == "Unknown_Thing_3"
    assert NAMES.class_index("Hammer_1") == 1


# --- action execution --------------------------------------------------------------------

def test_action_strings_are_byte_exact(tokenizer):
    instance = simbot.parse_instance(hammer_row(), "hammer")
    ex = ds.format_action_execution(instance, hammer_frames(), tokenizer, NAMES)
    assert ex.source_text == (
        "act according to the instruction: inventory: empty. <<commander>> pick up the hammer from the round "
        "table. <<driver>> where is the hammer? <<commander>> the hammer is on the table in the breakroom."
    )
    assert ex.target_text == (
        "look around. goto table <frame_token_2> <vis_token_3>. pickup hammer <frame_token_3> <vis_token_1> <stop>."
    )
    assert list(ex.encoded.target_token_ids[-4:]) == [465, 10258, 370, 2]  # " <stop>." then </s>
    assert ex.encoded.language_token_ids[0] == vocabulary.BOS_ID and ex.encoded.language_token_ids[-1] == vocabulary.EOS_ID
    assert ex.group == "Pickup" and ex.mission_type == "Break_Object"


def test_source_text_is_capped_at_64_tokens(tokenizer):
    row = hammer_row()
    row["instruction"]["instruction"] = "pick up the hammer " * 40
    ex = ds.format_action_execution(simbot.parse_instance(row, "long"), hammer_frames(), tokenizer, NAMES)
    ids = ex.encoded.language_token_ids
    assert len(ids) == 64 and ids[0] == vocabulary.BOS_ID and ids[-1] == vocabulary.EOS_ID


def test_unmatched_object_keeps_only_its_frame_token(tokenizer):
    frames = hammer_frames()
    frames[2] = [frame_with([[0.0, 0.0, 0.05, 0.05]], [9])]  # no region overlaps the hammer
    ex = ds.format_action_execution(simbot.parse_instance(hammer_row(), "h"), frames, tokenizer, NAMES)
    assert ex.target_text.endswith("pickup hammer <frame_token_3> <stop>.")


def test_iou_must_exceed_half():
    frame = frame_with([[0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 0.2, 0.2]], [0, 1])
    assert ds.match_region(np.array([0.0, 0.0, 1.0, 1.0]), frame) is None  # IoU exactly 0.5
    assert ds.match_region(np.array([0.0, 0.0, 1.0, 0.55]), frame) == 0


def test_past_actions_carry_no_loss(tokenizer):
    ex = ds.format_action_execution(simbot.parse_instance(hammer_row(), "h"), hammer_frames(), tokenizer, NAMES)
    shape = BatchShape(2, 4, 16, 80, 40)
    batch = ds.mask_past_action_labels(collate([ex.encoded], shape), [ex.label_start])
    labels = batch["labels"][0]
    kept = labels[labels != IGNORE_LABEL]
    assert tokenizer.decode(kept.tolist()) == " pickup hammer <frame_token_3> <vis_token_1> <stop>.</s>"
    assert (labels[: ex.label_start] == IGNORE_LABEL).all()
    # the decoder still reads every past action
    np.testing.assert_array_equal(batch["decoder_input_ids"][0, 1 : len(ex.encoded.target_token_ids)], ex.encoded.target_token_ids[:-1])


def test_action_prefixes_put_the_loss_on_each_action(tokenizer):
    prefixes = ds.action_prefixes(simbot.parse_instance(hammer_row(), "h"))
    frames = hammer_frames()
    texts = [ds.format_action_execution(p, frames[: len(p.actions)], tokenizer, NAMES).target_text for p in prefixes]
    assert texts[0] == "look around."
    assert texts[1] == "look around. goto table <frame_token_2> <vis_token_3>."
    assert texts[2].endswith("<stop>.") and [p.instance_id for p in prefixes] == ["h#1", "h#2", "h#3"]


def test_frames_and_masks(tokenizer):
    ex = ds.format_action_execution(simbot.parse_instance(hammer_row(), "h"), hammer_frames(), tokenizer, NAMES)
    enc = ex.encoded
    np.testing.assert_array_equal(enc.scene_frame_tokens, [105, 106, 107])
    np.testing.assert_array_equal(enc.object_frame_tokens, [105] + [106] * 4 + [107] * 3)
    np.testing.assert_array_equal(enc.visual_token_ids, [5, 5, 6, 7, 8, 5, 6, 7])
    np.testing.assert_array_equal(enc.scene_coordinates, np.tile([0, 0, 1, 1], (3, 1)))
    shape = BatchShape(2, 4, 10, 70, 40)
    batch = collate([enc], shape)
    assert batch["attention_mask"].shape == (2, shape.encoder_length)
    mask = batch["attention_mask"][0]
    L = len(enc.language_token_ids)
    np.testing.assert_array_equal(mask, np.r_[[1] * 3, [0], [1] * 8, [0] * 2, [1] * L, [0] * (70 - L)])
    np.testing.assert_array_equal(batch["global_attention_mask"][0], np.r_[[0] * 14, [1] * L, [0] * (70 - L)])


def test_temporal_masks_hide_later_frames(tokenizer):
    ex = ds.format_action_execution(
        simbot.parse_instance(hammer_row(), "h"), hammer_frames(), tokenizer, NAMES, temporal=True
    )
    enc = ex.encoded
    np.testing.assert_array_equal(enc.scene_temporal_ids, [1, 2, 3])
    np.testing.assert_array_equal(enc.object_temporal_ids, [1, 2, 2, 2, 2, 3, 3, 3])
    # "<s> look around ." is action 1, the goto phrase action 2, the pickup phrase action 3
    assert enc.target_temporal_ids[0] == 1 and enc.target_temporal_ids[-1] == 3
    shape = BatchShape(1, 3, 8, 70, 40)
    batch = collate([enc], shape)
    cross = batch["decoder_encoder_attention_mask"][0]  # (T, S)
    first_target_row = cross[0]
    assert first_target_row[0] == 1 and first_target_row[1] == 0 and first_target_row[2] == 0  # frame 1 only
    assert first_target_row[3] == 1 and first_target_row[4:8].sum() == 0  # frame-1 object, not frame-2 ones
    text = slice(11, 11 + len(enc.language_token_ids))
    assert batch["attention_mask"][0][text][:, :11].sum() == 0  # text sees no future frame


def test_shuffled_visual_tokens_follow_their_region(tokenizer):
    instance = simbot.parse_instance(hammer_row(), "h")
    frames = hammer_frames()
    hammer_box = frames[2][0].boxes[0]
    moved = 0
    for seed in range(8):
        ex = ds.format_action_execution(
            instance, frames, tokenizer, NAMES, rng=np.random.default_rng(seed), shuffle_objects=True
        )
        n = int(ex.target_text.rsplit("<vis_token_", 1)[1].split(">")[0])
        enc = ex.encoded
        row = np.flatnonzero((enc.object_frame_tokens == 107) & (enc.visual_token_ids == vocabulary.vis_token_id(n)))
        np.testing.assert_array_equal(enc.object_coordinates[row[0]], hammer_box)
        moved += n != 1
    assert moved > 0


# --- visual grounding and negatives ------------------------------------------------------

def search_row(mask=None, selected=None) -> dict:
    boxes = [[30, 30, 90, 90], [150, 150, 240, 270]] if mask is None else mask
    search = {"object": {"id": ["Mug_01", "Apple_01"], "mask": boxes}}
    if selected:
        search["selected_object"] = {"id": selected}
    return {
        "mission_id": "1_Scan_Object_x",
        "instruction": {"instruction": "find the apple", "actions": [0], "question_answers": None},
        "actions": [{"id": 0, "type": "Search", "colorImages": ["s.png"], "search": search}],
    }


def apple_frame(seed=0):
    return frame_with([[0.1, 0.1, 0.3, 0.3], [0.5, 0.5, 0.8, 0.9]], [3, 2], seed)


def test_grounding_strings(tokenizer):
    instance = simbot.parse_instance(search_row(selected="Apple_01"), "s")
    ex = ds.format_visual_grounding(instance, [apple_frame()], tokenizer, NAMES)
    assert ex.source_text == "find the object: inventory: empty. <<commander>> find the apple."
    assert ex.target_text == "<frame_token_1> <vis_token_2> <stop>."
    assert ex.encoded.task == "downstream_visual_grounding"
    row = search_row(selected="Apple_01")
    row["actions"][0]["search"]["object"]["mask"] = None
    ex = ds.format_visual_grounding(simbot.parse_instance(row, "s2"), [apple_frame()], tokenizer, NAMES)
    assert ex.target_text == "no apple <stop>." and ex.group == "search_negative"


def test_negatives_really_lack_the_object(tokenizer):
    instance = simbot.parse_instance(search_row(selected="Apple_01"), "s")
    pool = [frame_with([[0, 0, 0.5, 0.5]], [2], 10), frame_with([[0, 0, 0.5, 0.5]], [3], 11), apple_frame(12)]
    for seed in range(6):
        ex = ds.format_visual_grounding(
            instance, [apple_frame()], tokenizer, NAMES, rng=np.random.default_rng(seed), negative_pool=pool, negative_proba=1.0
        )
        assert ex.target_text == "no apple <stop>."
        np.testing.assert_array_equal(ex.encoded.object_features, pool[1].region_features)  # the only frame without an apple
    ex = ds.format_visual_grounding(
        instance, [apple_frame()], tokenizer, NAMES, rng=np.random.default_rng(0), negative_pool=pool, negative_proba=0.0
    )
    assert ex.target_text.startswith("<frame_token_1>")


def test_negative_proba_is_about_half(tokenizer):
    instance = simbot.parse_instance(search_row(selected="Apple_01"), "s")
    pool = [frame_with([[0, 0, 0.5, 0.5]], [3], 11)]
    rng = np.random.default_rng(0)
    negatives = [
        ds.format_visual_grounding(instance, [apple_frame()], tokenizer, NAMES, rng=rng, negative_pool=pool).group == "search_negative"
        for _ in range(200)
    ]
    assert 0.4 < np.mean(negatives) < 0.6


def test_prompts_are_drawn_as_the_original_draws_them(tokenizer):
    """Training draws among the original's TASK_TEMPLATES_MAP prompts (3 for AE, 4 for VG) uniformly,
    as its datasets' random.choice; without an rng (validation, the agent) the first, as its API."""
    assert ds.ACTION_PROMPTS == ("Act according to the instruction: {instruction}", "Execute the instruction: {instruction}",
                                 "Follow the instruction: {instruction}")
    assert ds.GROUNDING_PROMPTS == ("Find the object: {caption}", "Locate the object: {caption}", "Pick the object: {caption}",
                                    "Select the object: {caption}")
    action, search = simbot.parse_instance(hammer_row(), "hammer"), simbot.parse_instance(search_row(selected="Apple_01"), "s")
    heads = {"ae": [], "vg": []}
    for seed in range(400):
        ae = ds.format_action_execution(action, hammer_frames(), tokenizer, NAMES, rng=np.random.default_rng(seed))
        vg = ds.format_visual_grounding(search, [apple_frame()], tokenizer, NAMES, rng=np.random.default_rng(seed))
        heads["ae"].append(ae.source_text.split(": inventory:")[0])
        heads["vg"].append(vg.source_text.split(": inventory:")[0])
    for key, prompts in (("ae", ds.ACTION_PROMPTS), ("vg", ds.GROUNDING_PROMPTS)):
        counts = collections.Counter(heads[key])
        assert set(counts) == {p.split(": {")[0].lower() for p in prompts}
        assert all(abs(c / 400 - 1 / len(prompts)) < 0.07 for c in counts.values()), counts
    assert ds.format_action_execution(action, hammer_frames(), tokenizer, NAMES).source_text.startswith("act according to")
    assert ds.format_visual_grounding(search, [apple_frame()], tokenizer, NAMES).source_text.startswith("find the object")


# --- contextual routing ------------------------------------------------------------------

def test_routing_labels_follow_the_original_rules(tokenizer, train_db, valid_db):
    train = {i.instance_id.split(":")[1]: i for i in simbot.read_instances(train_db)}
    valid = {i.instance_id.split(":")[1]: i for i in simbot.read_instances(valid_db)}
    assert ds.routing_target(train["0"], NAMES) == "<act><no_match> hammer"  # where-is question
    assert ds.routing_target(train["7"], NAMES) == "<act><one_match>"  # questions not necessary; first action Look
    assert ds.routing_target(train["2"], NAMES) == "<act><one_match>"  # a room has no object name
    assert ds.routing_target(valid["6"], NAMES) == "<act><too_many_matches> machine"
    assert ds.routing_target(valid["0"], NAMES) == "<act><one_match> FoodPlate_01_1"  # no table entry: the id
    row = hammer_row()
    row["instruction"]["question_answers"][0]["question_target"] = "door"
    assert ds.routing_target(simbot.parse_instance(row, "d"), NAMES) == "<act><one_match>"  # Look first
    assert ds.routing_target(simbot.parse_instance(search_row(selected="Apple_01"), "s"), NAMES) == "<search><one_match> Apple"
    row = search_row(selected="Apple_01")
    row["actions"][0]["search"]["object"]["mask"] = None
    assert ds.routing_target(simbot.parse_instance(row, "s"), NAMES) == "<search><no_match> Apple"


def test_routing_example_strings_and_frame(tokenizer):
    row = hammer_row()
    row["actions"] = row["actions"][2:]
    row["instruction"]["actions"] = [3]
    row["instruction"]["question_answers"] = None
    frames = hammer_frames()[2]
    ex = ds.format_contextual_routing(simbot.parse_instance(row, "c"), frames, tokenizer, NAMES)
    assert ex.source_text == "Predict the system act: inventory: empty. pick up the hammer from the round table."
    assert ex.target_text == "<act><one_match> hammer"
    assert list(ex.encoded.target_token_ids[:3]) == [0, 10252, 10254]
    pool = [frame_with([[0, 0, 1, 1]], [1], 5), frame_with([[0, 0, 1, 1]], [0], 6)]
    neg = ds.format_contextual_routing(
        simbot.parse_instance(row, "c"), frames, tokenizer, NAMES, rng=np.random.default_rng(0), negative_pool=pool, negative_proba=1.0
    )
    assert neg.target_text == "<act><no_match> hammer" and neg.group == "<act><no_match>"
    np.testing.assert_array_equal(neg.encoded.object_features, pool[1].region_features)  # the frame without a hammer


def place_row(*, action_type="Place", inventory="Apple", synthetic=True) -> dict:
    """A synthetic one-action instruction: put the held apple on the round table."""
    row = hammer_row()
    row["synthetic"] = synthetic
    row["instruction"].update(instruction="place the apple on the round table", actions=[3], question_answers=None)
    action = {"id": 3, "type": action_type, "colorImages": ["p0.png"], "inventory_object_id": inventory,
              action_type.lower(): {"object": {"id": "TableRound_02_10000", "colorImageIndex": 0, "mask": [30, 150, 120, 174]}}}
    row["actions"] = [action]
    return row


def routing(row, tokenizer, rng, **kwargs) -> ds.DownstreamExample:
    frames = [pixel_frame([30, 150, 120, 174], 0, 3, 0, seed=4)]
    pool = [frame_with([[0, 0, 1, 1]], [1], 5)]  # no table
    return ds.format_contextual_routing(simbot.parse_instance(row, "p"), frames, tokenizer, NAMES, rng=rng, negative_pool=pool, **kwargs)


def test_missing_inventory_follows_the_original_rules(tokenizer):
    """SimBotCRDataset._augment_synthetic_inventory: a synthetic instruction whose action needs a held
    object reads `Inventory: empty.` and routes to `<act><missing_inventory> {held}`, with p 0.35 after
    a positive and 0.2 after a negative (0.6 / 0.4 in the original: 0.29 in all)."""
    rng = np.random.default_rng(0)
    missing = routing(place_row(), tokenizer, rng, negative_proba=0.0, missing_inventory_proba=(1.0, 0.0))
    assert missing.source_text == "Predict the system act: inventory: empty. place the apple on the round table."
    assert missing.target_text == "<act><missing_inventory> apple" and missing.group == "<act><missing_inventory>"
    kept = routing(place_row(), tokenizer, rng, negative_proba=0.0, missing_inventory_proba=(0.0, 1.0))
    assert kept.source_text == "Predict the system act: inventory: apple. place the apple on the round table."
    assert kept.target_text == "<act><one_match> table"
    after_negative = routing(place_row(), tokenizer, rng, negative_proba=1.0, missing_inventory_proba=(0.0, 1.0))
    assert after_negative.target_text == "<act><missing_inventory> apple"
    negative = routing(place_row(), tokenizer, rng, negative_proba=1.0, missing_inventory_proba=(1.0, 0.0))
    assert negative.target_text == "<act><no_match> table"
    # A human instruction, an action that needs no held object, nothing held; validation (no rng).
    for row in (place_row(synthetic=False), place_row(action_type="Open"), place_row(inventory=None)):
        assert "missing" not in routing(row, tokenizer, rng, negative_proba=0.5, missing_inventory_proba=(1.0, 1.0)).target_text
    assert "missing" not in routing(place_row(), tokenizer, None, missing_inventory_proba=(1.0, 1.0)).target_text
    probas = ds.downstream_settings()["missing_inventory_proba"]
    assert probas == (0.35, 0.2)
    drawn = collections.Counter(
        routing(place_row(), tokenizer, rng, negative_proba=0.4, missing_inventory_proba=probas).group for _ in range(600)
    )
    assert abs(drawn["<act><missing_inventory>"] / 600 - (0.6 * 0.35 + 0.4 * 0.2)) < 0.05, drawn
    assert abs(drawn["<act><no_match>"] / 600 - 0.4 * 0.8) < 0.05, drawn


# --- bad input ---------------------------------------------------------------------------

def test_frame_index_beyond_the_action_frames_names_the_instance(tokenizer):
    frames = hammer_frames()
    frames[1] = frames[1][:1]  # the goto targets colour image 1
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="instance bad: action 2 .*colour image 1"):
        ds.format_action_execution(simbot.parse_instance(hammer_row(), "bad"), frames, tokenizer, NAMES)


def test_target_region_beyond_the_boxes_names_the_instance(tokenizer):
    row = search_row(mask=[[30, 30, 90, 90]], selected="Apple_01")  # Apple is target 1, one box only
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="instance s9: Search target 1"):
        ds.format_visual_grounding(simbot.parse_instance(row, "s9"), [apple_frame()], tokenizer, NAMES)


def test_unknown_action_type_names_the_instance(tokenizer):
    row = hammer_row()
    row["actions"][0]["type"] = "Dance"
    row["actions"][0]["dance"] = {}
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="instance x: action 1 has unknown type 'Dance'"):
        simbot.parse_instance(row, "x")
    instance = simbot.parse_instance(hammer_row(), "y")
    bad = dataclasses.replace(instance, actions=(dataclasses.replace(instance.actions[0], type="Dance"),) + instance.actions[1:])
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="instance y: action 1 has unknown type"):
        ds.format_action_execution(bad, hammer_frames(), tokenizer, NAMES)


def test_clarification_without_question_names_the_instance(tokenizer):
    row = hammer_row()
    row["instruction"]["question_answers"][0]["question"] = "  "
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="instance q: a clarification has an answer but no question"):
        simbot.parse_instance(row, "q")
    instance = simbot.parse_instance(hammer_row(), "q2")
    qa = dataclasses.replace(instance.question_answers[0], question="")
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="instance q2: a clarification has no question"):
        ds.format_action_execution(dataclasses.replace(instance, question_answers=(qa,)), hammer_frames(), tokenizer, NAMES)


def test_too_many_regions_names_the_instance(tokenizer):
    frames = hammer_frames()
    frames[0] = [frame_with([[0, 0, 0.1, 0.1]] * 101, [9] * 101)]
    with pytest.raises(simbot.InvalidSimBotInstanceError, match="instance r: frame 1 has 101 regions"):
        ds.format_action_execution(simbot.parse_instance(hammer_row(), "r"), frames, tokenizer, NAMES)


# --- generated data ----------------------------------------------------------------------

def test_generated_rows_follow_the_schema_and_format(tokenizer):
    names = ds.synthetic_names()
    for index in range(12):
        row, frames = ds.synthetic_simbot_example(index, seed=3)
        instance = simbot.parse_instance(row, f"gen:{index}")
        if instance.actions[0].type == "Search":
            ex = ds.format_visual_grounding(instance, frames[0], tokenizer, names)
            assert ex.target_text.endswith("<stop>.")
        else:
            ex = ds.format_action_execution(instance, frames, tokenizer, names)
            assert ex.target_text.count("<vis_token_") == len(instance.actions)  # every target region is matched
        cr = ds.format_contextual_routing(instance, frames[0], tokenizer, names)
        assert cr.target_text.startswith(("<act>", "<search>"))


def test_example_weights_follow_the_temperature_rule():
    groups = ["Pickup"] * 8 + ["Goto-Room"] * 2
    w = ds.example_weights(groups, 1.3)
    share = w[:8].sum() / w.sum()
    expected = 8 ** (1 - 1 / 1.3) / (8 ** (1 - 1 / 1.3) + 2 ** (1 - 1 / 1.3))
    assert share == pytest.approx(expected)
    assert w[0] < w[-1]  # rarer groups weigh more per example
    with pytest.raises(ValueError, match="temperature"):
        ds.example_weights(groups, 0)


def test_single_frame_tasks_have_temporal_ids_too(tokenizer):
    instance = simbot.parse_instance(search_row(selected="Apple_01"), "s")
    ex = ds.format_visual_grounding(instance, [apple_frame()], tokenizer, NAMES, temporal=True)
    np.testing.assert_array_equal(ex.encoded.scene_temporal_ids, [1])
    np.testing.assert_array_equal(ex.encoded.object_temporal_ids, [1, 1])
    assert set(ex.encoded.target_temporal_ids.tolist()) == {1}
    batch = collate([ex.encoded], BatchShape(1, 1, 2, 40, 12))
    assert batch["attention_mask"].shape == (1, 43, 43) and batch["decoder_encoder_attention_mask"].shape == (1, 12, 43)


def test_object_names_load_from_the_originals_arena_definitions(tmp_path):
    path = tmp_path / "arena_definitions.json"
    path.write_text(
        '{"asset_to_label": {"Desk_01": "Table", "Apple": "Apple"},'
        ' "special_asset_to_readable_name": {"Desk_01": "desk"},'
        ' "label_to_idx": {"Table": 7, "Apple": 3}}'
    )
    names = simbot.ObjectNames.from_arena_definitions(path)
    assert names.label("Desk_01_10000") == "Table" and names.readable("Desk_01_10000") == "desk"
    assert names.readable("Apple_2") == "Apple" and names.class_index("Apple_2") == 3
    assert names.class_index("Unknown_1") is None
