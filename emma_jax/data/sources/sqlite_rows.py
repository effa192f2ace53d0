"""Rows of the original's SQLite databases (`dataset(data_id, example_id, data)`), read defensively.

Both the pretraining instance database and the SimBot instruction databases store one JSON
object per row, xz-compressed in some rows and sometimes JSON inside a JSON string. These files
come from other people: a file that is not such a database gets a `DatabaseFileError` naming it,
and a row's payload is decompressed only up to `MAX_ROW_BYTES`.
"""

from __future__ import annotations

import contextlib
import json
import lzma
import sqlite3
from pathlib import Path
from typing import Any, Iterator

XZ_MAGIC = b"\xfd7zXZ\x00"
MAX_ROW_BYTES = 64 << 20  # far above any real row (the fixtures' largest is ~40 KB of JSON)
_QUERY = "SELECT data_id, example_id, data FROM dataset ORDER BY data_id"


class DatabaseFileError(ValueError):
    """A file that is not a readable SQLite database with a `dataset(data_id, example_id, data)` table."""


@contextlib.contextmanager
def _connect(path: str | Path, kind: str) -> Iterator[sqlite3.Connection]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{kind} not found: {path}")
    connection = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    try:
        yield connection
    except (sqlite3.Error, UnicodeDecodeError) as error:  # a TEXT cell of invalid UTF-8 raises the latter
        raise DatabaseFileError(
            f"{path}: not a readable {kind} ({error}); expected an SQLite file with a table "
            "dataset(data_id, example_id, data)"
        ) from None
    finally:
        connection.close()


def count_rows(path: str | Path, kind: str = "database") -> int:
    """Number of rows of the `dataset` table; `kind` names the file in errors."""
    with _connect(path, kind) as connection:
        return connection.execute("SELECT COUNT(*) FROM dataset").fetchone()[0]


def iter_rows(path: str | Path, kind: str = "database") -> Iterator[tuple[Any, Any, Any]]:
    """(data_id, example_id, data) of every row, in `data_id` order, streamed from the file."""
    with _connect(path, kind) as connection:
        yield from connection.execute(_QUERY)


def decompress_xz(data: bytes, *, max_bytes: int = MAX_ROW_BYTES) -> bytes:
    """One xz stream, refused (ValueError) if it expands past `max_bytes`, is cut short or has trailing bytes."""
    decompressor = lzma.LZMADecompressor(format=lzma.FORMAT_XZ)
    try:
        out = decompressor.decompress(data, max_length=max_bytes + 1)
    except lzma.LZMAError as error:
        raise ValueError(f"corrupt xz data ({error})") from None
    if len(out) > max_bytes:
        raise ValueError(f"xz data expands past the cap of {max_bytes} bytes")
    if not decompressor.eof or decompressor.unused_data:
        raise ValueError("xz data is cut short or followed by trailing bytes")
    return out


def decode_json_row(data: Any, *, max_bytes: int = MAX_ROW_BYTES) -> Any:
    """A row's `data` cell (bytes or text; xz or plain; JSON, possibly inside JSON strings) -> its value.

    Raises ValueError saying what is wrong.
    """
    if isinstance(data, (bytes, memoryview)):
        data = bytes(data)
        data = decompress_xz(data, max_bytes=max_bytes) if data.startswith(XZ_MAGIC) else data
    if not isinstance(data, (bytes, str)):
        raise ValueError(f"data cell is {type(data).__name__}, expected bytes or text")
    if len(data) > max_bytes:
        raise ValueError(f"data cell holds {len(data)} bytes, over the cap of {max_bytes}")
    try:
        value: Any = json.loads(data)
        while isinstance(value, str):
            value = json.loads(value)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"not JSON ({error})") from None
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None
    return value
