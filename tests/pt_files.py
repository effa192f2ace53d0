"""torch's zip `.pt` format written and parsed without torch, with every field under the test's control.

`write_pt` lays out plain values as `torch.save` does; `TensorSpec` / `StorageSpec` let a test
(or the fuzzer) choose any size, stride, offset, element count or storage bytes, including ones
torch would never write. `read_spec` parses a file back into specs, so real files can be mutated.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import pickle
import struct
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

STORAGE_NAMES = {
    np.dtype("<f4"): "FloatStorage", np.dtype("<f8"): "DoubleStorage", np.dtype("<f2"): "HalfStorage",
    np.dtype("<i8"): "LongStorage", np.dtype("<i4"): "IntStorage", np.dtype("<i2"): "ShortStorage",
    np.dtype("i1"): "CharStorage", np.dtype("u1"): "ByteStorage", np.dtype("?"): "BoolStorage",
}  # fmt: skip
PREFIX = "archive/"


@dataclasses.dataclass
class StorageSpec:
    key: str
    type_name: str  # "FloatStorage", ...
    data: bytes
    numel: int


@dataclasses.dataclass
class TensorSpec:
    storage: StorageSpec
    offset: int
    size: tuple
    stride: tuple

    def __reduce__(self):
        return (_rebuild_placeholder, (self.storage, self.offset, self.size, self.stride, False, collections.OrderedDict()))


def _rebuild_placeholder(*args):
    """Pickled by name, then renamed to torch._utils._rebuild_tensor_v2 in the bytes."""


# One placeholder class per storage type, pickled by name and renamed to torch.<name> in the bytes.
_PLACEHOLDERS = {name: type(f"_Placeholder{name}", (), {"__module__": __name__}) for name in STORAGE_NAMES.values()}
for _cls in _PLACEHOLDERS.values():
    setattr(sys.modules[__name__], _cls.__name__, _cls)


def tensor_spec(array: np.ndarray, key: str) -> TensorSpec:
    """A C- or Fortran-ordered array as a tensor viewing its whole storage in memory order."""
    array = np.asarray(array)
    dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
    array = array.astype(dtype, order="K")
    storage = StorageSpec(key, STORAGE_NAMES[array.dtype], array.ravel(order="K").tobytes(), array.size)
    stride = tuple(s // array.itemsize for s in array.strides)
    return TensorSpec(storage, 0, array.shape, stride)


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, StorageSpec):
            return ("storage", _PLACEHOLDERS[obj.type_name], obj.key, "cpu", obj.numel)
        return None


def pickle_bytes(obj: Any) -> bytes:
    """`data.pkl` of an object holding `TensorSpec`s, with torch's globals."""
    buffer = io.BytesIO()
    _Pickler(buffer, protocol=2).dump(obj)
    data = buffer.getvalue()
    renames = {f"c{__name__}\n_rebuild_placeholder\n": "ctorch._utils\n_rebuild_tensor_v2\n"}
    renames.update({f"c{__name__}\n{cls.__name__}\n": f"ctorch\n{name}\n" for name, cls in _PLACEHOLDERS.items()})
    for placeholder, real in renames.items():
        data = data.replace(placeholder.encode(), real.encode())
    return data


def storages_of(obj: Any) -> dict[str, StorageSpec]:
    """Every storage an object's tensors view, by key."""
    found: dict[str, StorageSpec] = {}

    def visit(value):
        if isinstance(value, TensorSpec) and isinstance(value.storage, StorageSpec):
            found.setdefault(value.storage.key, value.storage)
        elif isinstance(value, dict):
            for v in value.values():
                visit(v)
        elif isinstance(value, (list, tuple)):
            for v in value:
                visit(v)

    visit(obj)
    return found


def members_of(obj: Any) -> dict[str, bytes]:
    """The zip members torch.save writes for an object of `TensorSpec`s and plain values."""
    members = {f"{PREFIX}data.pkl": pickle_bytes(obj)}
    members.update({f"{PREFIX}data/{key}": s.data for key, s in storages_of(obj).items()})
    members[f"{PREFIX}version"] = b"3\n"
    return members


def zip_bytes(members: dict[str, bytes], compression: int = zipfile.ZIP_STORED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def write_pt(path: Path, values: Any, compression: int = zipfile.ZIP_STORED) -> None:
    """Write `values` (a dict of arrays, `TensorSpec`s and plain values) in torch's zip format."""
    counter = iter(range(1 << 30))
    if isinstance(values, dict):
        values = {k: tensor_spec(v, str(next(counter))) if isinstance(v, np.ndarray) else v for k, v in values.items()}
    Path(path).write_bytes(zip_bytes(members_of(values), compression))


class _SpecReader(pickle.Unpickler):
    def __init__(self, archive: zipfile.ZipFile, prefix: str):
        super().__init__(io.BytesIO(archive.read(f"{prefix}data.pkl")))
        self._archive, self._prefix, self._storages = archive, prefix, {}

    def find_class(self, module, name):
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return lambda storage, offset, size, stride, *_: TensorSpec(storage, offset, tuple(size), tuple(stride))
        if module == "torch" and name in _PLACEHOLDERS:
            return name
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        raise pickle.UnpicklingError(f"{module}.{name}")

    def persistent_load(self, pid):
        _, type_name, key, _, numel = pid
        if key not in self._storages:
            self._storages[key] = StorageSpec(key, type_name, self._archive.read(f"{self._prefix}data/{key}"), numel)
        return self._storages[key]


def read_spec(path: Path) -> Any:
    """A `.pt` file (as torch writes it) parsed into `TensorSpec`s and plain values."""
    with zipfile.ZipFile(path) as archive:
        name = next(n for n in archive.namelist() if n.endswith("data.pkl"))
        return _SpecReader(archive, name[: -len("data.pkl")]).load()


def declare_size(archive: bytes, member: str, size: int) -> bytes:
    """`archive` with the uncompressed size of `member` rewritten in its local and central headers."""
    with zipfile.ZipFile(io.BytesIO(archive)) as z:
        local, central = z.getinfo(member).header_offset, z.start_dir
    data = bytearray(archive)
    assert data[local : local + 4] == b"PK\x03\x04"
    data[local + 22 : local + 26] = struct.pack("<I", size)
    while data[central + 46 : central + 46 + len(member)] != member.encode():
        name_len, extra_len, comment_len = struct.unpack("<HHH", data[central + 28 : central + 34])
        central += 46 + name_len + extra_len + comment_len
    data[central + 24 : central + 28] = struct.pack("<I", size)
    return bytes(data)
