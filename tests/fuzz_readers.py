"""Seeded mutation fuzzing of the readers of files we did not write; run by test_fuzz_readers.py.

    python tests/fuzz_readers.py KIND --cases N --seed S --workdir DIR --fixtures DIR

KIND is `torch` (.pt feature files), `instance_db`, `simbot_db` or `safetensors`. Each case
mutates a base file (real fixture files, and a hand-built one), reads it through the project's
reader under an address-space limit, and prints one JSON line: {"case", "mutation", "outcome"}.
An outcome is "original" (the base file's contents), "refused" (the reader's named error),
"valid" (a different file that is still well formed, checked independently: by torch for `.pt`,
against the header for safetensors, by the schema for databases), or "UNEXPECTED ..." (a
crash shows as a missing line). The last line is {"summary": ...} with the peak memory.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import lzma
import random
import resource
import shutil
import sqlite3
import sys
import time
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pt_files

from emma_jax.convert import torch_formats
from emma_jax.data.instances import Instance, InvalidInstanceError
from emma_jax.data.sources import MissingFeaturesError, read_instance_db
from emma_jax.data.sources.simbot import InvalidSimBotInstanceError, SimBotInstance, read_instances
from emma_jax.data.sources.sqlite_rows import DatabaseFileError
from emma_jax.data.sources.torch_pickle import TorchFileError, load_torch_file

MEMORY_BUDGET = 1536 << 20  # address space the reads may add to the process's, in bytes
FEATURE_FILES = ["000000107885.pt", "000000159013.pt"]
INSTANCE_DB_ROWS = 6  # rows of the fixture instance DB kept in the fuzzed copy
INTERESTING = [0, 1, 2, -1, -2, 15, 16, 17, 2**31 - 1, 2**31, 2**32, 2**63 - 1, -(2**63), 2**64, 10**30]


def same(a: Any, b: Any) -> bool:
    """Equal structure, types, dtypes, shapes and bytes."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and a.tobytes() == b.tobytes())
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
    return type(a) is type(b) and a == b


def flip_bytes(data: bytes, rng: random.Random, count: int | None = None) -> bytes:
    data = bytearray(data)
    for _ in range(count or rng.randint(1, 4)):
        data[rng.randrange(len(data))] = rng.randrange(256)
    return bytes(data)


def truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(len(data))]


def new_value(old: int, rng: random.Random) -> int:
    return rng.choice([*INTERESTING, old + 1, old - 1, 2 * old, old * 1000, rng.randrange(-70000, 70000)])


# --------------------------------------------------------------------------- torch .pt files


def hand_built_pt() -> Any:
    """Every dtype, Fortran order, a shared storage viewed twice at an offset, empty and scalar tensors."""
    rng = np.random.default_rng(0)
    shared = pt_files.tensor_spec(np.arange(24, dtype=np.float32), "9")
    return {
        "fortran": pt_files.tensor_spec(np.asfortranarray(rng.normal(size=(3, 5)).astype(np.float32)), "0"),
        "long": pt_files.tensor_spec(np.arange(6, dtype=np.int64).reshape(2, 3), "1"),
        "half": pt_files.tensor_spec(rng.normal(size=7).astype(np.float16), "2"),
        "bool": pt_files.tensor_spec(np.array([True, False, True]), "3"),
        "empty": pt_files.tensor_spec(np.zeros((0, 4), np.float32), "4"),
        "scalar": pt_files.tensor_spec(np.array(3.5, np.float64), "5"),
        "view": [pt_files.TensorSpec(shared.storage, 4, (2, 3), (3, 1)), pt_files.TensorSpec(shared.storage, 0, (4,), (6,))],
        "width": 640,
        "name": "hand-built",
    }


def tensor_specs(obj: Any) -> list[pt_files.TensorSpec]:
    if isinstance(obj, pt_files.TensorSpec):
        return [obj]
    values = obj.values() if isinstance(obj, dict) else obj if isinstance(obj, (list, tuple)) else ()
    return [t for v in values for t in tensor_specs(v)]


def mutate_tensor_field(spec: Any, rng: random.Random) -> str:
    tensor = rng.choice(tensor_specs(spec))
    field = rng.choice(["size", "stride", "offset"])
    if field == "offset" or not tensor.size:
        tensor.offset = new_value(tensor.offset, rng)
        return f"offset={tensor.offset}"
    values = list(getattr(tensor, field))
    dim = rng.randrange(len(values))
    values[dim] = new_value(values[dim], rng)
    if rng.random() < 0.2:  # a rank change as well
        values.append(rng.choice([0, 1, 3]))
    setattr(tensor, field, tuple(values))
    return f"{field}={tuple(values)}"


def mutate_storage(spec: Any, rng: random.Random) -> str:
    storage = rng.choice(list(pt_files.storages_of(spec).values()))
    kind = rng.choice(["numel", "bytes", "type"])
    if kind == "numel":
        storage.numel = new_value(storage.numel, rng)
        return f"storage {storage.key} numel={storage.numel}"
    if kind == "bytes":
        cut = rng.randrange(len(storage.data) + 1)
        storage.data = storage.data[:cut] if rng.random() < 0.5 else storage.data + bytes(rng.randrange(1, 64))
        return f"storage {storage.key} bytes={len(storage.data)}"
    storage.type_name = rng.choice(sorted(set(pt_files.STORAGE_NAMES.values())))
    return f"storage {storage.key} type={storage.type_name}"


def torch_case(base: Path, rng: random.Random, out: Path) -> str:
    """Write one mutation of `base` to `out`; returns what was done."""
    data = base.read_bytes()
    kind = rng.choice(["file_byte", "file_truncate", "pickle_byte", "pickle_truncate", "tensor", "tensor", "tensor",
                       "storage", "storage", "member_size", "compression", "swap_members"])
    if kind in ("file_byte", "file_truncate"):
        out.write_bytes(flip_bytes(data, rng) if kind == "file_byte" else truncate(data, rng))
        return kind
    with zipfile.ZipFile(base) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    pickle_name = next(n for n in members if n.endswith("data.pkl"))
    compression = zipfile.ZIP_STORED
    if kind in ("pickle_byte", "pickle_truncate"):
        pkl = members[pickle_name]
        members[pickle_name] = flip_bytes(pkl, rng) if kind == "pickle_byte" else truncate(pkl, rng)
        description = kind
    elif kind in ("tensor", "storage"):
        spec = pt_files.read_spec(base)
        description = mutate_tensor_field(spec, rng) if kind == "tensor" else mutate_storage(spec, rng)
        members = pt_files.members_of(spec)
    elif kind == "member_size":
        name = rng.choice(sorted(members))
        size = rng.choice([0, 1, max(len(members[name]) - 1, 0), len(members[name]) + 1, 2**31, 2**32 - 1])
        out.write_bytes(pt_files.declare_size(pt_files.zip_bytes(members, rng.choice([0, 8])), name, size))
        return f"member_size {name}={size}"
    elif kind == "compression":
        compression = rng.choice([zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA])
        description = f"compression={compression}"
    else:
        names = sorted(n for n in members if "/data/" in n)
        a, b = rng.sample(names, 2)
        members[a], members[b] = members[b], members[a]
        description = f"swap {a} {b}"
    out.write_bytes(pt_files.zip_bytes(members, compression))
    return description


def torch_reference(path: Path) -> Any:
    """What torch itself reads from the file (tensors as numpy)."""
    import torch

    def to_numpy(value):
        if isinstance(value, torch.Tensor):
            return value.detach().numpy().copy()
        if isinstance(value, dict):
            return {k: to_numpy(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return type(value)(to_numpy(v) for v in value)
        return value

    return to_numpy(torch.load(path, map_location="cpu", weights_only=True))


def torch_outcome(path: Path, original: Any) -> str:
    try:
        got = load_torch_file(path)
    except TorchFileError:
        return "refused"
    if same(got, original):
        return "original"
    try:
        want = torch_reference(path)
    except Exception as error:
        return f"UNEXPECTED accepted what torch refuses ({type(error).__name__}: {str(error)[:200]})"
    return "valid" if same(got, want) else "UNEXPECTED read differently from torch"


# --------------------------------------------------------------------------- SQLite databases

HOSTILE_VALUES = [None, 0, -1, 1e308, 2**70, "", "x" * 50, [], {}, [[[[[]]]]], True, "../../../../etc/passwd",
                  [0, 0, 1e9, 1e9], {"a": 1}, "\ud800"]


def json_paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    paths = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            paths += json_paths(v, (*prefix, k))
    elif isinstance(value, list):
        for k, v in enumerate(value):
            paths += json_paths(v, (*prefix, k))
    return paths


def replace_at(value: Any, path: tuple, new: Any) -> Any:
    if not path:
        return new
    value[path[0]] = replace_at(value[path[0]], path[1:], new)
    return value


def decode_cell(cell: Any) -> Any:
    data = lzma.decompress(cell) if isinstance(cell, bytes) and cell.startswith(b"\xfd7zXZ") else cell
    value = json.loads(data)
    while isinstance(value, str):
        value = json.loads(value)
    return value


def db_case(base: Path, rng: random.Random, out: Path) -> str:
    data = base.read_bytes()
    kind = rng.choice(["file_byte", "file_truncate", "row_blob", "row_json_text", "row_value", "row_value"])
    if kind in ("file_byte", "file_truncate"):
        out.write_bytes(flip_bytes(data, rng, rng.randint(1, 8)) if kind == "file_byte" else truncate(data, rng))
        return kind
    shutil.copyfile(base, out)
    with sqlite3.connect(out) as db:
        data_ids = [r[0] for r in db.execute("SELECT data_id FROM dataset")]
        data_id = rng.choice(data_ids)
        cell = db.execute("SELECT data FROM dataset WHERE data_id = ?", (data_id,)).fetchone()[0]
        if kind == "row_blob":
            new = flip_bytes(cell if isinstance(cell, bytes) else cell.encode(), rng)
            description = f"row {data_id} blob bytes"
        elif kind == "row_json_text":
            text = json.dumps(decode_cell(cell)).encode()
            new = lzma.compress(flip_bytes(text, rng, rng.randint(1, 3)))
            description = f"row {data_id} json text"
        else:
            value = decode_cell(cell)
            path = rng.choice(json_paths(value))
            new_node = rng.choice(HOSTILE_VALUES)
            text = json.dumps(replace_at(value, path, new_node))
            new = lzma.compress(text.encode("utf-8", "surrogatepass")) if rng.random() < 0.7 else text
            description = f"row {data_id} value at {list(path)[:6]} = {str(new_node)[:20]}"
        db.execute("UPDATE dataset SET data = ? WHERE data_id = ?", (new, data_id))
    return description


def db_outcome(read: Callable[[Path], list], path: Path, base: Path, item_type: type, errors: tuple, original: list) -> str:
    try:
        got = read(path)
    except errors:
        return "refused"
    if not all(isinstance(i, item_type) for i in got):
        return "UNEXPECTED a reader returned something else than instances"
    # SimBot instance ids name their database file
    return "original" if repr(got).replace(path.name, base.name) == repr(original) else "valid"


# --------------------------------------------------------------------------- safetensors


def safetensors_base(path: Path) -> None:
    rng = np.random.default_rng(0)
    torch_formats.save_safetensors(path, {
        "a": rng.normal(size=(3, 5)).astype(np.float32),
        "b": rng.normal(size=4).astype(np.float32).astype(torch_formats.ml_dtypes.bfloat16),
        "c": np.arange(4, dtype=np.int64).reshape(2, 2),
        "d": np.zeros((0, 3), np.float32),
    })


def safetensors_case(base: Path, rng: random.Random, out: Path) -> str:
    data = base.read_bytes()
    header_len = int.from_bytes(data[:8], "little")
    kind = rng.choice(["file_byte", "file_truncate", "header_len", "header_byte", "header_entry", "header_entry"])
    if kind == "file_byte":
        out.write_bytes(flip_bytes(data, rng))
    elif kind == "file_truncate":
        out.write_bytes(truncate(data, rng))
    elif kind == "header_len":
        out.write_bytes(new_value(header_len, rng).to_bytes(16, "little", signed=True)[:8] + data[8:])
    elif kind == "header_byte":
        out.write_bytes(data[:8] + flip_bytes(data[8 : 8 + header_len], rng) + data[8 + header_len :])
    else:
        header = json.loads(data[8 : 8 + header_len])
        key = rng.choice([k for k in header if k != "__metadata__"])
        field = rng.choice(["shape", "data_offsets", "dtype"])
        if field == "dtype":
            header[key]["dtype"] = rng.choice(["F32", "F16", "BF16", "I64", "I8", "BOOL", "F64", "X"])
        else:
            values = header[key][field]
            if values:
                values[rng.randrange(len(values))] = new_value(values[0], rng)
            else:
                values.append(rng.choice([0, 1, 2**40]))
        text = json.dumps(header).encode()
        out.write_bytes(len(text).to_bytes(8, "little") + text + data[8 + header_len :])
        return f"header {key}.{field}={header[key][field]}"
    return kind


_SAFETENSORS_NUMPY = {"F32": "<f4", "F16": "<f2", "BF16": torch_formats.ml_dtypes.bfloat16, "I64": "<i8",
                      "I8": "i1", "BOOL": "?", "F64": "<f8", "I32": "<i4", "I16": "<i2", "U8": "u1"}


def matches_header(path: Path, arrays: dict) -> bool:
    """Every array is exactly its header entry's dtype, shape and bytes (read here independently)."""
    data = path.read_bytes()
    n = int.from_bytes(data[:8], "little")
    header = {k: v for k, v in json.loads(data[8 : 8 + n]).items() if k != "__metadata__"}
    if set(header) != set(arrays):
        return False
    body = data[8 + n :]
    return all(
        arrays[k].dtype == np.dtype(_SAFETENSORS_NUMPY[v["dtype"]]) and list(arrays[k].shape) == v["shape"]
        and arrays[k].tobytes() == body[v["data_offsets"][0] : v["data_offsets"][1]]
        for k, v in header.items()
    )


def safetensors_outcome(path: Path, original: dict) -> str:
    try:
        got = torch_formats.load_safetensors(path)
    except torch_formats.CheckpointFileError:
        return "refused"
    if same(dict(sorted(got.items())), dict(sorted(original.items()))):
        return "original"
    return "valid" if matches_header(path, got) else "UNEXPECTED arrays differ from the file's header"


# --------------------------------------------------------------------------- driver


@dataclasses.dataclass
class Target:
    bases: list[Path]
    mutate: Callable[[Path, random.Random, Path], str]
    outcome: Callable[[Path, Path], str]  # (mutated file, its base) -> outcome


def make_target(kind: str, workdir: Path, fixtures: Path) -> Target:
    if kind == "torch":
        bases = [fixtures / "storage/fixtures/datasets/coco/image_features" / n for n in FEATURE_FILES]
        hand = workdir / "hand_built.pt"
        pt_files.write_pt(hand, hand_built_pt())
        bases.append(hand)
        originals = {b: load_torch_file(b) for b in bases}
        return Target(bases, torch_case, lambda path, base: torch_outcome(path, originals[base]))
    if kind == "instance_db":
        base = workdir / "instances.db"
        shutil.copyfile(fixtures / "storage/fixtures/instances.db", base)
        with sqlite3.connect(base) as db:  # keep a few rows whose feature files exist
            rows = [r[0] for r in db.execute("SELECT data_id, data FROM dataset ORDER BY data_id")
                    if "coco" in str(decode_cell(r[1])["dataset"]).lower()][:INSTANCE_DB_ROWS]
            db.execute(f"DELETE FROM dataset WHERE data_id NOT IN ({','.join(map(str, rows))})")
        db.close()
        sqlite3.connect(base).execute("VACUUM").connection.close()

        def read(path):
            return list(read_instance_db(path, fixtures))

        original = read(base)
        assert len(original) == INSTANCE_DB_ROWS, len(original)
        errors = (InvalidInstanceError, MissingFeaturesError, DatabaseFileError)
        return Target([base], db_case, lambda path, base: db_outcome(read, path, base, Instance, errors, original))
    if kind == "simbot_db":
        base = fixtures / "storage/fixtures/db/simbot_instructions_valid.db"
        original = read_instances(base)
        errors = (InvalidSimBotInstanceError, DatabaseFileError)
        return Target([base], db_case,
                      lambda path, base: db_outcome(read_instances, path, base, SimBotInstance, errors, original))
    if kind == "safetensors":
        base = workdir / "model.safetensors"
        safetensors_base(base)
        original = torch_formats.load_safetensors(base)
        return Target([base], safetensors_case, lambda path, _: safetensors_outcome(path, original))
    raise SystemExit(f"unknown kind {kind!r}")


def limit_address_space(budget: int) -> int:
    """Cap the process's address space at its current size plus `budget`; returns the cap."""
    with open("/proc/self/status") as status:
        vm_kb = next(int(line.split()[1]) for line in status if line.startswith("VmSize:"))
    cap = vm_kb * 1024 + budget
    resource.setrlimit(resource.RLIMIT_AS, (cap, resource.getrlimit(resource.RLIMIT_AS)[1]))
    return cap


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("kind", choices=["torch", "instance_db", "simbot_db", "safetensors"])
    parser.add_argument("--cases", type=int, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--fixtures", type=Path, required=True)
    args = parser.parse_args()
    logging.disable(logging.WARNING)  # the readers' skip warnings, one per mutated row
    target = make_target(args.kind, args.workdir, args.fixtures)
    if args.kind == "torch":
        import torch  # the reference reader, imported before the address space is capped

        torch.set_num_threads(1)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    limit_address_space(MEMORY_BUDGET)
    slowest = 0.0
    for case in range(args.cases):
        rng = random.Random(f"{args.kind}-{args.seed}-{case}")
        base = rng.choice(target.bases)
        path = args.workdir / f"case{case % 2}{base.suffix}"
        mutation = target.mutate(base, rng, path)
        start = time.perf_counter()
        try:
            outcome = target.outcome(path, base)
        except BaseException as error:  # everything the readers must not raise
            outcome = f"UNEXPECTED {type(error).__name__}: {str(error)[:300]}"
        slowest = max(slowest, time.perf_counter() - start)
        print(json.dumps({"case": case, "base": base.name, "mutation": mutation, "outcome": outcome}), flush=True)
    peak_growth = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) * 1024
    print(json.dumps({"summary": {"cases": args.cases, "slowest_case_s": slowest, "peak_rss_growth_bytes": peak_growth,
                                  "memory_budget_bytes": MEMORY_BUDGET}}), flush=True)


if __name__ == "__main__":
    sys.exit(main())
