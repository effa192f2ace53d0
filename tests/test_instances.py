"""Instances: the torch-free `.pt` reader, the original database reader, the directory format,
flat records, and what each does with bad input."""

import json
import lzma
import sqlite3
import zipfile
from pathlib import Path

import numpy as np
import pytest
from pt_files import write_pt

from emma_jax.data import instances as inst
from emma_jax.data.sources import (
    ErrorPolicy,
    MissingFeaturesError,
    SkipReport,
    TorchFileError,
    count_db_rows,
    load_torch_file,
    read_directory,
    read_instance_db,
    write_directory,
)
from emma_jax.data.sources.errors import INVALID, MISSING_FEATURES, STRICT

DB = "storage/fixtures/instances.db"
COCO_FILE = "storage/fixtures/datasets/coco/image_features/000000107885.pt"

# ----------------------------------------------------------------------------- generated data


def feature_values(rng, n=5, width=640, height=480, region_dim=2048) -> dict:
    """A VinVL-style feature dict with n boxes inside a width x height image."""
    corners = np.sort(rng.uniform(0, 1, size=(n, 2, 2)), axis=1) * np.array([width, height])
    return {
        "bbox_features": rng.uniform(0, 5, size=(n, region_dim)).astype(np.float32),
        "bbox_coords": corners.reshape(n, 4).astype(np.float32),
        "bbox_probas": rng.dirichlet(np.ones(7), size=n).astype(np.float32),
        "cnn_features": rng.uniform(0, 1, size=1024).astype(np.float32),
        "width": width,
        "height": height,
    }


def image_row(features_path: str, *, captions=("a dog on a mat",), regions=None, width=640, height=480) -> dict:
    media = {"url": None, "media_type": 3, "path": "x.jpg", "width": width, "height": height}
    metadata = {"id": features_path, "name": "COCO", "split": "training", "media": media}
    metadata["features_path"] = features_path
    metadata["regions_path"] = "r.json" if regions else None
    return {
        "dataset": {"COCO": metadata},
        "captions": [{"text": c} for c in captions],
        "qa_pairs": [],
        "regions": regions,
        "scene_graph": None,
    }


def write_db(path: Path, rows: list) -> None:
    """rows: dicts (stored as the original does: xz of JSON of a JSON string) or raw bytes."""
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE dataset (data_id INTEGER PRIMARY KEY, example_id TEXT, data BLOB)")
        for k, row in enumerate(rows):
            data = row if isinstance(row, bytes) else lzma.compress(json.dumps(json.dumps(row)).encode())
            db.execute("INSERT INTO dataset VALUES (?, ?, ?)", (k, f"pretrain_{k}", data))


# ----------------------------------------------------------------------------- the .pt reader


def test_torch_reader_reads_fixture_file(fixtures_dir):
    features = load_torch_file(fixtures_dir / COCO_FILE)
    assert features["bbox_features"].shape == (28, 2048) and features["bbox_features"].dtype == np.float32
    assert features["bbox_coords"].shape == (28, 4) and features["cnn_features"].shape == (1024,)
    assert isinstance(features["width"], int) and isinstance(features["height"], int)
    np.testing.assert_allclose(features["bbox_probas"].sum(axis=1), 1, atol=1e-5)
    coords = features["bbox_coords"]
    assert (coords[:, 2] >= coords[:, 0]).all() and (coords[:, 2] <= features["width"]).all()


def test_torch_reader_round_trips_written_file(tmp_path):
    values = feature_values(np.random.default_rng(0), n=3)
    values["bbox_coords"] = np.asfortranarray(values["bbox_coords"])  # a strided (non C-order) tensor
    write_pt(tmp_path / "f.pt", values)
    loaded = load_torch_file(tmp_path / "f.pt")
    assert set(loaded) == set(values)
    for key, value in values.items():
        np.testing.assert_array_equal(loaded[key], value)


def test_torch_reader_refuses_other_globals(tmp_path):
    path = tmp_path / "evil.pt"
    payload = b"\x80\x02cos\nsystem\nX\x04\x00\x00\x00trueq\x00\x85q\x01Rq\x02."
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("archive/data.pkl", payload)
    with pytest.raises(TorchFileError, match="refuses to load global os.system"):
        load_torch_file(path)


def test_torch_reader_rejects_non_zip(tmp_path):
    (tmp_path / "bad.pt").write_bytes(b"not a zip")
    with pytest.raises(TorchFileError, match="bad.pt"):
        load_torch_file(tmp_path / "bad.pt")


# ----------------------------------------------------------------------------- the fixture database


@pytest.fixture(scope="module")
def fixture_read(fixtures_dir):
    report = SkipReport(max_messages=100)
    instances = list(read_instance_db(fixtures_dir / DB, fixtures_dir, report=report))
    return instances, report


def test_fixture_db_reads_image_instances_and_counts_absent_features(fixture_read, fixtures_dir):
    instances, report = fixture_read
    skipped = report.messages[MISSING_FEATURES]
    print(f"\nread {len(instances)} instances; skipped {dict(report.counts)}")
    assert count_db_rows(fixtures_dir / DB) == 62
    assert len(instances) == 34 and report.counts == {MISSING_FEATURES: 28}
    assert sum("/alfred/" in m for m in skipped) == 17 and sum("/epic_kitchens/" in m for m in skipped) == 11
    assert all(i.media_type == "image" and len(i.frames) == 1 for i in instances)
    totals = {
        "captions": sum(len(i.captions) for i in instances),
        "qa_pairs": sum(len(i.qa_pairs) for i in instances),
        "regions": sum(len(i.regions) for i in instances),
        "scene_graphs": sum(bool(i.objects) for i in instances),
        "objects": sum(len(i.objects) for i in instances),
        "relations": sum(len(i.relations) for i in instances),
    }
    # README totals less the ALFRED/Epic Kitchens captions (their rows are skipped)
    expected = {"captions": 101, "qa_pairs": 218, "regions": 1033, "scene_graphs": 18, "objects": 345, "relations": 1176}
    assert totals == expected


def test_fixture_db_strict_policy_raises_on_absent_features(fixtures_dir):
    with pytest.raises(MissingFeaturesError, match="pretrain_0.*epic_kitchens"):
        list(read_instance_db(fixtures_dir / DB, fixtures_dir, policy=STRICT))


def test_fixture_boxes_are_normalised_by_their_own_image_size(fixture_read, fixtures_dir):
    instances, _ = fixture_read
    by_id = {i.instance_id: i for i in instances}
    # row 18: COCO features (640x427) with Visual Genome regions drawn on the 500x333 VG image
    coco_vg = by_id["pretrain_18"]
    frame = coco_vg.frames[0]
    raw = load_torch_file(fixtures_dir / "storage/fixtures/datasets/coco/image_features/000000403250.pt")
    assert (frame.width, frame.height) == (640, 427)
    np.testing.assert_allclose(frame.boxes * [640, 427, 640, 427], raw["bbox_coords"], rtol=1e-6)
    np.testing.assert_array_equal(frame.region_classes, raw["bbox_probas"].argmax(-1))
    x, y, w, h = 40.0, 62.0, 167.0, 249.0  # its first region, [x, y, w, h] in VG pixels
    assert coco_vg.regions[0].box == pytest.approx((x / 500, y / 333, (x + w) / 500, (y + h) / 333))
    for instance in instances:
        for boxes in (instance.frames[0].boxes, [r.box for r in instance.regions], [o.box for o in instance.objects]):
            boxes = np.asarray(boxes).reshape(-1, 4)
            assert ((boxes >= -1e-3) & (boxes <= 1 + 1e-3)).all(), instance.instance_id


def test_fixture_scene_graph_relations_point_at_named_objects(fixture_read):
    instances, _ = fixture_read
    pole = next(i for i in instances if i.instance_id == "pretrain_2")
    first = pole.objects[0]
    assert first.name == "pole" and first.attributes == ("metal",)
    assert first.box == pytest.approx((139 / 375, 231 / 500, (139 + 47) / 375, (231 + 267) / 500))
    assert pole.relations[0].subject == 0 and pole.relations[0].predicate == "to the left of"


# ----------------------------------------------------------------------------- records and directories


def _video_instance(rng) -> inst.Instance:
    frames = []
    for n in (3, 5):
        values = feature_values(rng, n=n)
        frames.append(
            inst.Frame(
                values["cnn_features"], values["bbox_features"], values["bbox_coords"] / [640, 480, 640, 480],
                values["bbox_probas"].argmax(-1).astype(np.int32), 640, 480,
            )
        )
    return inst.Instance("clip-1", "video", tuple(frames), ("EK:clip-1",), ("open the fridge",))


def _assert_same_instance(a: inst.Instance, b: inst.Instance) -> None:
    assert inst.annotations_to_json(a) == inst.annotations_to_json(b) and a.instance_id == b.instance_id
    assert len(a.frames) == len(b.frames)
    for fa, fb in zip(a.frames, b.frames):
        for name in ("scene_features", "region_features", "boxes", "region_classes"):
            np.testing.assert_allclose(getattr(fa, name), getattr(fb, name), rtol=1e-6, atol=1e-7)
        assert (fa.width, fa.height) == (fb.width, fb.height)


def test_record_round_trip(fixture_read):
    instances, _ = fixture_read
    rich = max(instances, key=lambda i: len(i.relations) + len(i.captions))
    for instance in (rich, _video_instance(np.random.default_rng(1))):
        record = inst.instance_to_record(instance)
        for name, (shape, dtype) in inst.RECORD_ARRAY_FIELDS.items():
            assert record[name].dtype == dtype and record[name].ndim == len(shape), name
        assert all(isinstance(record[name], bytes) for name in inst.RECORD_BYTES_FIELDS)
        _assert_same_instance(inst.record_to_instance(record), instance)


def test_record_without_a_field_is_refused():
    record = inst.instance_to_record(_video_instance(np.random.default_rng(2)))
    del record["boxes"]
    with pytest.raises(inst.InvalidInstanceError, match=r"'clip-1' lacks fields \['boxes'\]"):
        inst.record_to_instance(record)


def test_directory_round_trip(fixture_read, tmp_path):
    instances, _ = fixture_read
    chosen = [*instances[:4], _video_instance(np.random.default_rng(3))]
    assert write_directory(chosen, tmp_path) == 5
    back = list(read_directory(tmp_path, policy=STRICT))
    assert len(back) == 5
    for a, b in zip(back, chosen):
        _assert_same_instance(a, b)


# ----------------------------------------------------------------------------- bad input

BAD_CASES = {
    "wrong region width": (dict(region_dim=1000), {}, r"region features have shape \(5, 1000\), expected \(N, 2048\)"),
    "box outside the image": (
        {},
        dict(regions=[{"bbox": [600.0, 10.0, 100.0, 50.0], "caption": "a cat"}]),  # x2 = 700 > width 640
        r"outside the image",
    ),
    "empty caption": ({}, dict(captions=("a dog", "  ")), r"caption 1 is empty"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_db_bad_input_raises_naming_the_item_or_is_counted(tmp_path, case):
    feature_kwargs, row_kwargs, message = BAD_CASES[case]
    rng = np.random.default_rng(0)
    write_pt(tmp_path / "good.pt", feature_values(rng))
    write_pt(tmp_path / "bad.pt", feature_values(rng, **feature_kwargs))
    write_db(tmp_path / "i.db", [image_row("good.pt"), image_row("bad.pt", **row_kwargs), image_row("good.pt")])
    with pytest.raises(inst.InvalidInstanceError, match=message) as error:
        list(read_instance_db(tmp_path / "i.db", tmp_path))
    assert "pretrain_1" in str(error.value)
    report = SkipReport()
    kept = list(read_instance_db(tmp_path / "i.db", tmp_path, policy=ErrorPolicy(on_invalid="skip"), report=report))
    assert [i.instance_id for i in kept] == ["pretrain_0", "pretrain_2"]
    assert report.counts == {INVALID: 1} and "pretrain_1" in report.messages[INVALID][0]


def test_db_corrupt_row_and_missing_file(tmp_path):
    write_pt(tmp_path / "good.pt", feature_values(np.random.default_rng(0)))
    write_db(tmp_path / "i.db", [image_row("good.pt"), b"\xfd7zXZ\x00garbage", image_row("absent.pt")])
    with pytest.raises(inst.InvalidInstanceError, match=r"data_id=1 \(pretrain_1\): cannot decode"):
        list(read_instance_db(tmp_path / "i.db", tmp_path))
    with pytest.raises(MissingFeaturesError, match="absent.pt does not exist"):
        list(read_instance_db(tmp_path / "i.db", tmp_path, policy=ErrorPolicy("raise", "skip")))
    report = SkipReport()
    kept = list(read_instance_db(tmp_path / "i.db", tmp_path, policy=ErrorPolicy("skip", "skip"), report=report))
    assert [i.instance_id for i in kept] == ["pretrain_0"]
    assert report.counts == {INVALID: 1, MISSING_FEATURES: 1}


def _directory_with(tmp_path: Path, bad: str) -> None:
    """A directory dataset of three instances whose middle one has the fault `bad`."""
    rng = np.random.default_rng(0)
    good = _video_instance(rng)
    write_directory([good, good, good], tmp_path)
    lines = (tmp_path / "annotations.jsonl").read_text().splitlines()
    entry = json.loads(lines[1])
    entry["instance_id"] = "middle"
    if bad == "wrong region width":
        values = feature_values(rng, region_dim=1000)
        np.savez(tmp_path / "bad.npz", scene_features=values["cnn_features"], region_features=values["bbox_features"],
                 boxes=values["bbox_coords"], width=640, height=480)
        entry["features"] = ["bad.npz"]
        entry["media_type"] = "image"
    elif bad == "missing feature file":
        entry["features"] = ["features/absent.npz"]
    elif bad == "box outside the image":
        entry["regions"] = [{"box": [0.5, 0.5, 1.4, 0.9], "caption": "a cat"}]
    elif bad == "empty caption":
        entry["captions"] = [""]
    lines[1] = "{not json" if bad == "corrupt line" else json.dumps(entry)
    (tmp_path / "annotations.jsonl").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "bad, error, message",
    [
        ("wrong region width", inst.InvalidInstanceError, r"'middle'.*expected \(N, 2048\)"),
        ("missing feature file", MissingFeaturesError, r"'middle'.*absent.npz does not exist"),
        ("box outside the image", inst.InvalidInstanceError, r"'middle'.*outside the image"),
        ("empty caption", inst.InvalidInstanceError, r"'middle'.*caption 0 is empty"),
        ("corrupt line", inst.InvalidInstanceError, r"line 2: not an instance line"),
    ],
)
def test_directory_bad_input_raises_or_is_counted(tmp_path, bad, error, message):
    _directory_with(tmp_path, bad)
    with pytest.raises(error, match=message):
        list(read_directory(tmp_path, policy=STRICT))
    report = SkipReport()
    assert len(list(read_directory(tmp_path, policy=ErrorPolicy("skip", "skip"), report=report))) == 2
    assert report.total == 1


def test_validate_instance_rejects_unordered_box_and_too_many_regions():
    frame = _video_instance(np.random.default_rng(4)).frames[0]
    flipped = inst.Frame(frame.scene_features, frame.region_features, frame.boxes[:, [2, 1, 0, 3]],
                         frame.region_classes, frame.width, frame.height)
    with pytest.raises(inst.InvalidInstanceError, match="x2 < x1"):
        inst.validate_instance(inst.Instance("flip", "image", (flipped,)))
    many = inst.Frame(frame.scene_features, np.zeros((101, 2048), np.float32), np.tile([0, 0, 1, 1], (101, 1)),
                      np.zeros(101, np.int32), 10, 10)
    with pytest.raises(inst.InvalidInstanceError, match="101 regions in a frame, expected 1..100"):
        inst.validate_instance(inst.Instance("many", "image", (many,)))


def test_annotation_boxes_overshooting_by_a_pixel_are_clipped_farther_ones_kept():
    assert inst.normalise_box_xyxy((-1.5, 0.0, 101.0, 50.0), 100, 50) == (0.0, 0.0, 1.0, 1.0)
    far = inst.normalise_box_xyxy((0.0, 0.0, 110.0, 50.0), 100, 50)
    assert far[2] == 1.1
    with pytest.raises(inst.InvalidInstanceError, match="outside the image"):
        inst.check_boxes(np.array([far]), item="instance 'x'", what="annotated region")
