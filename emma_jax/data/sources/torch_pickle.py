"""Read torch's zip-format `.pt` files (tensors, dicts, ints) into numpy, without torch.

A `.pt` is a stored zip: `<prefix>/data.pkl` (the object graph) and `<prefix>/data/<key>` (raw
little-endian tensor storages). The unpickler is restricted: it resolves only the globals a
tensor dict needs, so a file cannot run code while it is read.
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile
from pathlib import Path

import numpy as np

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


class TorchFileError(ValueError):
    """A `.pt` file that is not a torch zip pickle of plain tensors and Python values."""


class _StorageType:
    def __init__(self, name: str) -> None:
        self.dtype = _STORAGE_DTYPES[name]


def _rebuild_tensor(storage: np.ndarray, offset: int, size, stride, *_unused) -> np.ndarray:
    """A copy of the `size`/`stride` view (in elements) of a flat storage, starting at `offset`."""
    size, stride = tuple(size), tuple(stride)
    extent = offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1 if all(size) else 0
    if extent > len(storage):
        raise TorchFileError(f"tensor of size {size} and stride {stride} overruns its storage of {len(storage)}")
    itemsize = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage[offset:], shape=size, strides=tuple(s * itemsize for s in stride), writeable=False
    )
    return np.array(view)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, data: bytes, archive: zipfile.ZipFile, prefix: str, path: str) -> None:
        super().__init__(io.BytesIO(data))
        self._archive, self._prefix, self._path = archive, prefix, path

    def find_class(self, module: str, name: str):
        if (module, name) in (("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_tensor")):
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        raise TorchFileError(f"{self._path}: refuses to load global {module}.{name}")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and pid and pid[0] == "storage" and isinstance(pid[1], _StorageType)):
            raise TorchFileError(f"{self._path}: unexpected persistent id {pid!r}")
        _, storage_type, key, _location, numel = pid
        raw = self._archive.read(f"{self._prefix}data/{key}")
        storage = np.frombuffer(raw, dtype=storage_type.dtype)
        if len(storage) < numel:
            raise TorchFileError(f"{self._path}: storage {key} holds {len(storage)} of {numel} elements")
        return storage


def load_torch_file(path: str | Path):
    """The object saved in a torch zip `.pt` file, with tensors as numpy arrays."""
    path = str(path)
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [n for n in archive.namelist() if n.endswith("data.pkl")]
            if len(pickles) != 1:
                raise TorchFileError(f"{path}: expected one data.pkl in the zip, found {pickles}")
            prefix = pickles[0][: -len("data.pkl")]
            return _RestrictedUnpickler(archive.read(pickles[0]), archive, prefix, path).load()
    except (zipfile.BadZipFile, pickle.UnpicklingError, EOFError, KeyError) as error:
        raise TorchFileError(f"{path}: not a readable torch zip file ({error!r})") from None
