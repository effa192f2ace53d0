"""Read torch's zip-format `.pt` files (tensors, dicts, ints) into numpy, without torch.

A `.pt` is a zip: `<prefix>/data.pkl` (the object graph) and `<prefix>/data/<key>` (raw
little-endian tensor storages). Files come from other people, so nothing in them is trusted:

- the unpickler resolves only the globals a tensor dict needs, so a file cannot run code;
- a tensor is built only in a layout torch itself writes for plain tensors: non-negative offset
  and strides, its whole strided extent inside its storage, and no zero stride on a dimension
  longer than 1 (an expanded tensor) unless `allow_expanded`;
- a storage's member must hold exactly its declared elements, stored or deflated, with its
  uncompressed size checked against the caps before it is read;
- the storages, and the tensors built from them, hold at most `max_elements` elements per file.

Every refusal is a `TorchFileError` naming the file, the storage key or member, and the rule.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import math
import pickle
import pickletools
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from emma_jax.data.sources.zip_members import member_problem, read_member

# Elements per file: far above the largest VinVL feature file (36 regions: ~135K elements) and a
# SimBot action file of many frames, far below what would exhaust a host (512 MiB of float64).
DEFAULT_MAX_ELEMENTS = 1 << 26
MAX_PICKLE_BYTES = 64 << 20

# torch storage class name -> numpy dtype of its raw bytes
_STORAGE_DTYPES = {
    "FloatStorage": np.dtype("<f4"),
    "DoubleStorage": np.dtype("<f8"),
    "HalfStorage": np.dtype("<f2"),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}
_REBUILD_GLOBALS = (("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_tensor"))
_MEMO_OPCODES = frozenset({"PUT", "BINPUT", "LONG_BINPUT", "GET", "BINGET", "LONG_BINGET"})


class TorchFileError(ValueError):
    """A `.pt` file that is not a torch zip pickle of plain tensors and Python values."""


@dataclasses.dataclass(frozen=True)
class _StorageType:
    name: str

    @property
    def dtype(self) -> np.dtype:
        return _STORAGE_DTYPES[self.name]


@dataclasses.dataclass(frozen=True)
class _Storage:
    key: str
    values: np.ndarray  # flat, read-only


def _is_index(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def tensor_layout_problem(
    storage_len: int, offset: Any, size: Any, stride: Any, *, allow_expanded: bool = False
) -> str | None:
    """Why a `size`/`stride` view at `offset` (in elements) of a storage is not a plain tensor
    torch writes, or None if it is one that lies wholly inside the storage."""
    if not _is_index(offset):
        return f"storage offset {offset!r} is not a non-negative integer"
    if not (isinstance(size, tuple) and isinstance(stride, tuple) and len(size) == len(stride)):
        return f"size {size!r} and stride {stride!r} are not tuples of one length"
    if not all(map(_is_index, size)):
        return f"size {size} has an entry that is not a non-negative integer"
    if not all(map(_is_index, stride)):
        return f"stride {stride} has an entry that is not a non-negative integer"
    if 0 in size:  # no elements: only the offset must lie within the storage
        return None if offset <= storage_len else f"offset {offset} lies past the storage of {storage_len}"
    if not allow_expanded and any(n > 1 and s == 0 for n, s in zip(size, stride)):
        return f"stride {stride} is zero on a dimension of size > 1 (an expanded tensor) in size {size}"
    end = offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1
    if end > storage_len:
        return f"size {size}, stride {stride} at offset {offset} reach element {end - 1} of a storage of {storage_len}"
    return None


def memo_problem(data: bytes) -> str | None:
    """Why a pickle's memo indices are unsafe, or None. pickle numbers its memo 0, 1, 2, ... so
    an index is below the number of opcodes; a larger one makes the C unpickler allocate (and
    zero) a memo table that large: 32 GB for one 6-byte LONG_BINPUT."""
    opcodes = list(pickletools.genops(data))
    for opcode, arg, position in opcodes:
        if opcode.name in _MEMO_OPCODES and not (isinstance(arg, int) and 0 <= arg < len(opcodes)):
            return f"data.pkl: {opcode.name} at byte {position} uses memo index {arg!r} in a pickle of {len(opcodes)} opcodes"
    return None


class _Reader(pickle.Unpickler):
    """Unpickles `data.pkl`, loading each storage once and building tensors under the caps."""

    def __init__(self, archive: zipfile.ZipFile, prefix: str, path: str, *, max_elements: int, allow_expanded: bool):
        info = archive.getinfo(f"{prefix}data.pkl")
        self._path = path
        self._check_member(info, MAX_PICKLE_BYTES)
        data = read_member(archive, info)
        problem = memo_problem(data)
        if problem:
            raise self._fail(problem)
        super().__init__(io.BytesIO(data))
        self._archive, self._prefix = archive, prefix
        self._max_elements, self._allow_expanded = max_elements, allow_expanded
        self._storages: dict[str, _Storage] = {}
        self._storage_elements = self._tensor_elements = 0

    def _fail(self, message: str) -> TorchFileError:
        return TorchFileError(f"{self._path}: {message}")

    def _check_member(self, info: zipfile.ZipInfo, max_bytes: int) -> None:
        problem = member_problem(info, max_bytes=max_bytes)
        if problem:
            raise self._fail(problem)

    def find_class(self, module: str, name: str):
        if (module, name) in _REBUILD_GLOBALS:
            return self._rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        raise self._fail(f"refuses to load global {module}.{name}")

    def persistent_load(self, pid: Any) -> _Storage:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage" and isinstance(pid[1], _StorageType)):
            raise self._fail(f"unexpected persistent id {pid!r}; expected ('storage', <torch storage type>, key, location, numel)")
        _, storage_type, key, _location, numel = pid
        if not isinstance(key, str) or not _is_index(numel):
            raise self._fail(f"storage key {key!r} with element count {numel!r}; expected a string and a non-negative integer")
        if key in self._storages:
            storage = self._storages[key]
            if storage.values.dtype != storage_type.dtype or len(storage.values) != numel:
                raise self._fail(f"storage {key!r} is referenced as {numel} x {storage_type.name} and as "
                                 f"{len(storage.values)} x {storage.values.dtype}")
            return storage
        self._storage_elements += numel
        if self._storage_elements > self._max_elements:
            raise self._fail(f"storage {key!r} takes the file's storages past the cap of {self._max_elements} elements")
        name = f"{self._prefix}data/{key}"
        try:
            info = self._archive.getinfo(name)
        except KeyError:
            raise self._fail(f"storage {key!r} has no member {name}") from None
        expected_bytes = numel * storage_type.dtype.itemsize
        if info.file_size != expected_bytes:
            raise self._fail(f"storage {key!r} declares {numel} x {storage_type.name} ({expected_bytes} bytes) "
                             f"but its member {name} holds {info.file_size} bytes")
        self._check_member(info, expected_bytes)
        values = np.frombuffer(read_member(self._archive, info), dtype=storage_type.dtype)
        self._storages[key] = _Storage(key, values)
        return self._storages[key]

    def _rebuild_tensor(self, storage: Any, offset: Any, size: Any, stride: Any, *_rest: Any) -> np.ndarray:
        """A copy of the `size`/`stride` view (in elements) of `storage`, starting at `offset`."""
        if not isinstance(storage, _Storage):
            raise self._fail(f"a tensor is rebuilt from {type(storage).__name__}, not a storage")
        problem = tensor_layout_problem(len(storage.values), offset, size, stride, allow_expanded=self._allow_expanded)
        if problem:
            raise self._fail(f"tensor on storage {storage.key!r}: {problem}")
        self._tensor_elements += math.prod(size)
        if self._tensor_elements > self._max_elements:
            raise self._fail(f"tensor of size {size} on storage {storage.key!r} takes the file's tensors past "
                             f"the cap of {self._max_elements} elements")
        itemsize = storage.values.dtype.itemsize
        view = np.lib.stride_tricks.as_strided(
            storage.values[offset:], shape=size, strides=tuple(s * itemsize for s in stride), writeable=False
        )
        return np.array(view)


def load_torch_file(path: str | Path, *, max_elements: int = DEFAULT_MAX_ELEMENTS, allow_expanded: bool = False) -> Any:
    """The object saved in a torch zip `.pt` file, with tensors as numpy arrays (see the module doc)."""
    path = str(path)
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [n for n in archive.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
            if len(pickles) != 1:
                raise TorchFileError(f"{path}: expected one data.pkl in the zip, found {pickles}")
            prefix = pickles[0][: -len("data.pkl")]
            return _Reader(archive, prefix, path, max_elements=max_elements, allow_expanded=allow_expanded).load()
    except (TorchFileError, MemoryError):  # a MemoryError means the caps are too loose for this host
        raise
    except Exception as error:  # anything else that parsing hostile bytes raises is the file's fault
        raise TorchFileError(f"{path}: not a readable torch zip file ({error!r})") from None
