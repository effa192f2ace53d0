"""Hostile files, written by hand: every reader of files we did not write refuses them by name,
never crashing, reading outside a buffer or allocating what the file merely declares."""

import io
import json
import lzma
import sqlite3
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from pt_files import PREFIX, StorageSpec, TensorSpec, declare_size, members_of, write_pt, zip_bytes

from emma_jax.convert import torch_formats
from emma_jax.data import tokenizer as tokenizer_lib
from emma_jax.data.instances import InvalidInstanceError
from emma_jax.data.sources import ErrorPolicy, SkipReport, TorchFileError, load_torch_file, read_directory, read_instance_db
from emma_jax.data.sources.directory import MAX_NPZ_MEMBER_BYTES, read_frame_npz
from emma_jax.data.sources.simbot import InvalidSimBotInstanceError, ObjectNames, read_instances
from emma_jax.data.sources.sqlite_rows import MAX_ROW_BYTES, DatabaseFileError, decode_json_row
from emma_jax.data.sources.torch_pickle import MAX_PICKLE_BYTES

# --------------------------------------------------------------------------- tensor layouts


def float_storage(numel: int = 16, key: str = "0", declared: int | None = None) -> StorageSpec:
    data = np.arange(numel, dtype="<f4").tobytes()
    return StorageSpec(key, "FloatStorage", data, numel if declared is None else declared)


def write_tensor(path: Path, storage: StorageSpec, offset, size, stride) -> Path:
    write_pt(path, {"x": TensorSpec(storage, offset, size, stride)})
    return path


LAYOUT_CASES = {
    # the segfault: (n-1)*stride is negative, so a summed bound check passes
    "negative stride": ((1000,), (-1000000,), 15, "stride .* not a non-negative integer"),
    # 3.55 PiB from a 64-byte storage
    "zero strides, huge": ((100000, 100000, 100000), (0, 0, 0), 0, "zero on a dimension of size > 1"),
    "zero strides, 10 GB": ((50000, 50000), (0, 0), 0, "zero on a dimension of size > 1"),
    "negative offset": ((4,), (1,), -1, "offset -1 is not a non-negative integer"),
    "past the end": ((4,), (6,), 0, r"reach element 18 of a storage of 16"),
    "2-D past the end": ((4, 4), (1, 4), 1, r"reach element 16 of a storage of 16"),
    "offset past an empty tensor": ((0,), (1,), 17, "offset 17 lies past the storage of 16"),
    "float size": ((2.5,), (1,), 0, "size .* not a non-negative integer"),
    "bool size": ((True,), (1,), 0, "size .* not a non-negative integer"),
    "ranks differ": ((4, 4), (1,), 0, "not tuples of one length"),
}


@pytest.mark.parametrize("size, stride, offset, rule", LAYOUT_CASES.values(), ids=LAYOUT_CASES.keys())
def test_torch_reader_refuses_layouts_torch_never_writes(tmp_path, size, stride, offset, rule):
    path = write_tensor(tmp_path / "hostile.pt", float_storage(), offset, size, stride)
    with pytest.raises(TorchFileError, match=rule) as refusal:
        load_torch_file(path)
    assert str(path) in str(refusal.value) and "storage '0'" in str(refusal.value)


def test_torch_reader_reads_every_layout_inside_the_storage(tmp_path):
    storage = float_storage()
    values = np.arange(16, dtype=np.float32)
    for size, stride, offset in [((4, 4), (4, 1), 0), ((4, 4), (1, 4), 0), ((3, 2), (5, 2), 1), ((0, 7), (7, 1), 16), ((), (), 15)]:
        got = load_torch_file(write_tensor(tmp_path / "ok.pt", storage, offset, size, stride))["x"]
        want = np.lib.stride_tricks.as_strided(values[offset:], size, tuple(4 * s for s in stride))
        np.testing.assert_array_equal(got, want)
        assert got.flags.writeable and got.flags.owndata


def test_torch_reader_builds_expanded_tensors_only_when_allowed(tmp_path):
    path = write_tensor(tmp_path / "expanded.pt", float_storage(), 0, (3, 16), (0, 1))
    with pytest.raises(TorchFileError, match="an expanded tensor"):
        load_torch_file(path)
    got = load_torch_file(path, allow_expanded=True)["x"]
    np.testing.assert_array_equal(got, np.broadcast_to(np.arange(16, dtype=np.float32), (3, 16)))
    huge = write_tensor(tmp_path / "huge.pt", float_storage(), 0, (50000, 50000), (0, 0))
    with pytest.raises(TorchFileError, match="past the cap of 67108864 elements"):
        load_torch_file(huge, allow_expanded=True)


def test_torch_reader_caps_elements_per_file(tmp_path):
    # overlapping strides: 10**6 elements from a storage of 2000, all inside it
    path = write_tensor(tmp_path / "overlap.pt", float_storage(2000), 0, (1000, 1000), (1, 1))
    assert load_torch_file(path)["x"].shape == (1000, 1000)
    with pytest.raises(TorchFileError, match="tensor of size \\(1000, 1000\\) on storage '0' takes the file's tensors past the cap of 100000"):
        load_torch_file(path, max_elements=100_000)
    with pytest.raises(TorchFileError, match="storage '0' takes the file's storages past the cap of 1000"):
        load_torch_file(path, max_elements=1000)


@pytest.mark.parametrize("declared", [15, 17, 8, 1 << 40])
def test_torch_reader_refuses_a_storage_of_another_length(tmp_path, declared):
    path = write_tensor(tmp_path / "short.pt", float_storage(16, declared=declared), 0, (4,), (1,))
    with pytest.raises(TorchFileError, match="storage '0'") as refusal:
        load_torch_file(path)
    assert "holds 64 bytes" in str(refusal.value) or "past the cap" in str(refusal.value)


def test_torch_reader_refuses_a_non_storage_and_a_retyped_storage(tmp_path):
    path = write_tensor(tmp_path / "int.pt", 7, 0, (1,), (1,))  # type: ignore[arg-type]
    with pytest.raises(TorchFileError, match="rebuilt from int, not a storage"):
        load_torch_file(path)
    storage = float_storage()
    retyped = StorageSpec("0", "DoubleStorage", storage.data, 8)
    write_pt(tmp_path / "retyped.pt", {"a": TensorSpec(storage, 0, (4,), (1,)), "b": TensorSpec(retyped, 0, (4,), (1,))})
    with pytest.raises(TorchFileError, match="storage '0' is referenced as 8 x DoubleStorage and as 16 x float32"):
        load_torch_file(tmp_path / "retyped.pt")


def test_torch_reader_checks_member_sizes_before_reading(tmp_path):
    members = members_of({"x": TensorSpec(float_storage(), 0, (16,), (1,))})
    for member, declared, rule in [
        (f"{PREFIX}data/0", 1 << 31, "storage '0' declares 16 x FloatStorage \\(64 bytes\\) but its member archive/data/0 holds 2147483648"),
        (f"{PREFIX}data.pkl", MAX_PICKLE_BYTES + 1, f"over the cap of {MAX_PICKLE_BYTES}"),
    ]:
        path = tmp_path / "lying.pt"
        path.write_bytes(declare_size(zip_bytes(members, zipfile.ZIP_DEFLATED), member, declared))
        with pytest.raises(TorchFileError, match=rule):
            load_torch_file(path)
    # a truthful deflate bomb: 4 MiB of zeros in a few KB, refused by the cap before it expands
    bomb = StorageSpec("0", "FloatStorage", bytes(4 << 20), 1 << 20)
    write_pt(tmp_path / "bomb.pt", {"x": TensorSpec(bomb, 0, (1 << 20,), (1,))}, zipfile.ZIP_DEFLATED)
    assert (tmp_path / "bomb.pt").stat().st_size < 20_000
    with pytest.raises(TorchFileError, match="past the cap of 1000 elements"):
        load_torch_file(tmp_path / "bomb.pt", max_elements=1000)
    assert load_torch_file(tmp_path / "bomb.pt")["x"].shape == (1 << 20,)


def test_torch_reader_refuses_other_compression(tmp_path):
    path = tmp_path / "bz2.pt"
    path.write_bytes(zip_bytes(members_of({"x": TensorSpec(float_storage(), 0, (16,), (1,))}), zipfile.ZIP_BZIP2))
    with pytest.raises(TorchFileError, match="compression method 12; expected stored or deflated"):
        load_torch_file(path)


# --------------------------------------------------------------------------- databases


def write_rows(path: Path, cells: list) -> Path:
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE dataset (data_id INTEGER PRIMARY KEY, example_id TEXT, data BLOB)")
        db.executemany("INSERT INTO dataset VALUES (?, ?, ?)", [(k, f"row_{k}", c) for k, c in enumerate(cells)])
    return path


@pytest.mark.parametrize("read", [lambda p: list(read_instance_db(p, p.parent)), read_instances], ids=["instance_db", "simbot"])
def test_databases_name_a_file_that_is_not_one(tmp_path, read):
    (tmp_path / "text.db").write_text("not a database\n" * 100)
    with sqlite3.connect(tmp_path / "other.db") as db:
        db.execute("CREATE TABLE something (x)")
    for name, rule in [("text.db", "file is not a database"), ("other.db", "no such table: dataset")]:
        with pytest.raises(DatabaseFileError, match=rf"{name}: not a readable .*{rule}.*dataset\(data_id, example_id, data\)"):
            read(tmp_path / name)


def test_row_decoding_caps_xz_and_nesting():
    bomb = lzma.compress(b" " * (MAX_ROW_BYTES + 1), preset=0)
    assert len(bomb) < 20_000
    with pytest.raises(ValueError, match="expands past the cap"):
        decode_json_row(bomb)
    with pytest.raises(ValueError, match="nested too deeply"):
        decode_json_row(b"[" * 100_000 + b"]" * 100_000)
    with pytest.raises(ValueError, match="cut short"):
        decode_json_row(lzma.compress(b'{"a": 1}')[:-5])
    assert decode_json_row(lzma.compress(json.dumps(json.dumps({"a": 1})).encode())) == {"a": 1}


HOSTILE_INSTANCE_ROWS = {
    "xz bomb": lzma.compress(b" " * (MAX_ROW_BYTES + 1), preset=0),
    "deep nesting": b"[" * 100_000,
    "dataset not a mapping": json.dumps({"dataset": 5}).encode(),
    "metadata not a mapping": json.dumps({"dataset": {"COCO": [1, 2]}}).encode(),
    "list of features paths": json.dumps({"dataset": {"COCO": {"features_path": 3, "media": {}}}}).encode(),
}


@pytest.mark.parametrize("cell", HOSTILE_INSTANCE_ROWS.values(), ids=HOSTILE_INSTANCE_ROWS.keys())
def test_instance_db_names_a_hostile_row(tmp_path, cell):
    path = write_rows(tmp_path / "hostile.db", [cell])
    with pytest.raises(InvalidInstanceError, match=r"hostile.db row data_id=0 \(row_0\)"):
        list(read_instance_db(path, tmp_path))


HOSTILE_SIMBOT_ROWS = {
    "xz bomb": lzma.compress(b" " * (MAX_ROW_BYTES + 1), preset=0),
    "instruction not a mapping": json.dumps({"instruction": [], "actions": [{}], "mission_id": "m"}).encode(),
    "action not a mapping": json.dumps({"instruction": {"instruction": "go"}, "actions": [3], "mission_id": "m"}).encode(),
    "colour images an int": json.dumps({"instruction": {"instruction": "go"}, "mission_id": "m",
                                        "actions": [{"id": 0, "type": "Look", "look": {}, "colorImages": 5}]}).encode(),
}


@pytest.mark.parametrize("cell", HOSTILE_SIMBOT_ROWS.values(), ids=HOSTILE_SIMBOT_ROWS.keys())
def test_simbot_db_names_a_hostile_row(tmp_path, cell):
    path = write_rows(tmp_path / "hostile.db", [cell])
    with pytest.raises(InvalidSimBotInstanceError, match=r"instance hostile.db:0 \(row_0\)"):
        read_instances(path)


def test_arena_definitions_errors_name_the_file(tmp_path):
    for text, rule in [("{not json", "not a JSON arena definitions file"), ('{"asset_to_label": {}}', "need 'special_asset_to_readable_name'"),
                       ('{"asset_to_label": {"a": 1}}', "need 'asset_to_label', an object of str values")]:
        (tmp_path / "arena.json").write_text(text)
        with pytest.raises(ValueError, match=f"arena.json: .*{rule}"):
            ObjectNames.from_arena_definitions(tmp_path / "arena.json")


# --------------------------------------------------------------------------- the directory format's .npz


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def npz_bytes(arrays: dict, compression: int = zipfile.ZIP_STORED) -> bytes:
    return zip_bytes({f"{name}.npy": npy_bytes(array) for name, array in arrays.items()}, compression)


def good_frame_arrays() -> dict:
    return {"scene_features": np.zeros(1024, np.float32), "region_features": np.zeros((2, 2048), np.float32),
            "boxes": np.array([[0, 0, 5, 5], [1, 1, 4, 4]], np.float32), "width": np.int32(10), "height": np.int32(10)}


def test_npz_reader_checks_headers_and_members_before_allocating(tmp_path):
    path = tmp_path / "frame.npz"
    path.write_bytes(npz_bytes(good_frame_arrays()))
    assert read_frame_npz(path, item="frame").region_features.shape == (2, 2048)
    features = npy_bytes(good_frame_arrays()["region_features"])
    lying = features.replace(b"(2, 2048), }" + b" " * 9, b"(2000000000, 2048), }")  # the header's padding
    assert len(lying) == len(features)
    members = {f"{k}.npy": npy_bytes(v) for k, v in good_frame_arrays().items()}
    path.write_bytes(zip_bytes({**members, "region_features.npy": lying}))
    with pytest.raises(InvalidInstanceError, match=r"frame.npz: shape \(2000000000, 2048\) of float32 does not match its 16384 bytes"):
        read_frame_npz(path, item="frame")
    path.write_bytes(declare_size(npz_bytes(good_frame_arrays(), zipfile.ZIP_DEFLATED), "boxes.npy", MAX_NPZ_MEMBER_BYTES + 1))
    with pytest.raises(InvalidInstanceError, match=f"member boxes.npy declares {MAX_NPZ_MEMBER_BYTES + 1} bytes"):
        read_frame_npz(path, item="frame")
    path.write_bytes(npz_bytes({**good_frame_arrays(), "boxes": np.array(["a"] * 8).reshape(2, 4)}))
    with pytest.raises(InvalidInstanceError, match="dtype <U1 is not numeric"):
        read_frame_npz(path, item="frame")
    path.write_bytes(npz_bytes(good_frame_arrays())[:500])
    with pytest.raises(InvalidInstanceError, match="cannot read feature file .*frame.npz"):
        read_frame_npz(path, item="frame")


def test_directory_reader_names_hostile_annotation_lines(tmp_path):
    lines = ["[" * 100_000, json.dumps({"instance_id": "a", "features": [3]}),
             json.dumps({"instance_id": "b", "features": "f.npz"})]
    (tmp_path / "annotations.jsonl").write_text("\n".join(lines) + "\n")
    report = SkipReport()
    assert list(read_directory(tmp_path, policy=ErrorPolicy("skip", "skip"), report=report)) == []
    messages = report.messages["invalid"] + report.messages.get("missing_features", [])
    assert any("line 1: not an instance line" in m for m in messages)
    assert any("line 2 (instance 'a'): 'features' must list frame file names" in m for m in messages)
    assert report.total == 3


# --------------------------------------------------------------------------- checkpoints and tokenizers


def with_header(data: bytes, **entries) -> bytes:
    """A safetensors file with header entries replaced (the length prefix rewritten to match)."""
    length = struct.unpack("<Q", data[:8])[0]
    header = {**json.loads(data[8 : 8 + length]), **entries}
    encoded = json.dumps(header).encode()
    return struct.pack("<Q", len(encoded)) + encoded + data[8 + length :]


def test_safetensors_header_is_validated_before_loading(tmp_path):
    path = tmp_path / "model.safetensors"
    arrays = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.arange(4, dtype=np.int64)}
    torch_formats.save_safetensors(path, arrays)
    good = path.read_bytes()
    assert set(torch_formats.load_safetensors(path)) == {"a", "b"}
    header_len = struct.unpack("<Q", good[:8])[0]
    header = good[8 : 8 + header_len]
    cases = {
        "truncated": (good[:-3], "truncated"),
        "too short": (good[:5], "too short for a safetensors header"),
        "huge header": (struct.pack("<Q", 1 << 60) + good[8:], "declares a header of"),
        "not JSON": (good[:8] + b"{" * header_len + good[8 + header_len :], "header is not JSON"),
        "shape lies": (good.replace(b'"shape":[2,3]', b'"shape":[1,3]'), "tensor 'a': shape \\[1, 3\\] of F32 needs 12 bytes, data_offsets give 24"),
        "shape too big": (good.replace(b'"shape":[2,3]', b'"shape":[9,3]'), "tensor 'a': shape \\[9, 3\\] does not fit in the file's 56 bytes"),
        "empty but huge": (with_header(good, a={"dtype": "F32", "shape": [0, 2**63 - 1], "data_offsets": [24, 24]}),
                           "shape \\[0, 9223372036854775807\\] does not fit"),
        "unknown dtype": (good.replace(b'"F32"', b'"F99"'), "tensor 'a': expected"),
        "overlap": (good.replace(b'"data_offsets":[24,56]', b'"data_offsets":[16,48]'), "gap or overlaps"),
    }
    assert b'"data_offsets":[24,56]' in header
    for name, (data, rule) in cases.items():
        path.write_bytes(data)
        with pytest.raises(torch_formats.CheckpointFileError, match=f"model.safetensors: not a valid safetensors file: .*{rule}"):
            torch_formats.load_safetensors(path)


def test_torch_checkpoint_errors_name_the_file(tmp_path):
    torch = pytest.importorskip("torch")
    torch.save({"state_dict": {"emma.x": torch.zeros(1000)}}, tmp_path / "good.ckpt")
    (tmp_path / "cut.ckpt").write_bytes((tmp_path / "good.ckpt").read_bytes()[:-2000])
    (tmp_path / "text.ckpt").write_text("epoch: 3\n")
    for name in ("cut.ckpt", "text.ckpt"):
        with pytest.raises(torch_formats.CheckpointFileError, match=f"{name}: not a readable torch checkpoint: truncated"):
            torch_formats.read_state_dict(tmp_path / name)


def test_tokenizer_files_are_capped_and_named(tmp_path, fixtures_dir):
    for name in ("tokenizer.json", "special_tokens_map.json"):
        folder = tmp_path / name.split(".")[0]
        folder.mkdir()
        for released in tokenizer_lib.RELEASED_FILES:
            if (fixtures_dir / "heriot-watt/emma-base" / released).is_file():
                (folder / released).write_bytes((fixtures_dir / "heriot-watt/emma-base" / released).read_bytes())
        (folder / name).write_text("[1, 2" if name == "tokenizer.json" else "[]")
        with pytest.raises(tokenizer_lib.TokenizerFileError, match=f"{name}"):
            tokenizer_lib.load_tokenizer(folder)
    (tmp_path / "bad.model").write_bytes(b"\x0a\xff\xff\xff\xff garbage")
    with pytest.raises(tokenizer_lib.TokenizerFileError, match="bad.model: not a readable tokenizer file"):
        tokenizer_lib.load_tokenizer(tmp_path / "bad.model")
    with open(tmp_path / "huge.model", "wb") as sparse:
        sparse.truncate(tokenizer_lib.MAX_TOKENIZER_FILE_BYTES + 1)
    with pytest.raises(tokenizer_lib.TokenizerFileError, match="huge.model: .* over the cap"):
        tokenizer_lib.load_tokenizer(tmp_path / "huge.model")
