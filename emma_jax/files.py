"""Run files on any filesystem orbax supports: one path type (etils `epath`) for all of our I/O.

A workdir may be local or remote (`gs://bucket/run`). `as_path` keeps a URL as it is and makes a
local path absolute (orbax refuses relative ones); nothing here turns `gs://b/run` into the local
`<cwd>/gs:/b/run` as `os.path.abspath` would.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import pathlib
import shutil
import tempfile
import uuid
from typing import Iterator

from etils import epath

PathLike = str | os.PathLike


def as_path(path: PathLike) -> epath.Path:
    """`path` as an epath.Path: URLs unchanged, local paths absolute with `~` expanded."""
    text = os.fspath(path)
    if is_url(text):
        return epath.Path(text)
    return epath.Path(os.path.abspath(os.path.expanduser(text)))


def is_url(path: PathLike) -> bool:
    """Whether `path` names a remote filesystem (`gs://`, `s3://`, ...)."""
    return "://" in os.fspath(path)


def write_atomically(path: epath.Path, content: str | bytes) -> None:
    """Write `content` to a temporary file beside `path`, then rename it over `path`."""
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex}.tmp"
    if isinstance(content, bytes):
        tmp.write_bytes(content)
    else:
        tmp.write_text(content)
    tmp.replace(path)


def utc_stamp() -> str:
    """The current UTC time as a compact, sortable, filename-safe stamp (20261217T101500Z)."""
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def set_aside(path: epath.Path, reason: str) -> epath.Path:
    """Rename `path` to `<name>.<reason>-<utc time>` beside it (never deleted); returns the new path."""
    target = path.parent / f"{path.name}.{reason}-{utc_stamp()}"
    suffix = 1
    while target.exists():
        target = path.parent / f"{path.name}.{reason}-{utc_stamp()}-{suffix}"
        suffix += 1
    path.rename(target)
    return target


@contextlib.contextmanager
def new_entries_removed_on_failure(directory: epath.Path, *, enabled: bool = True) -> Iterator[None]:
    """On an exception, remove what the block added at the top of `directory` (the folder itself
    if it did not exist), so that a failed start leaves no half-made run behind. Entries that were
    there before are never touched."""
    existed = directory.exists()
    before = {p.name for p in directory.iterdir()} if existed else set()
    try:
        yield
    except BaseException:
        if enabled and directory.exists():
            added = [directory] if not existed else [p for p in directory.iterdir() if p.name not in before]
            for path in added:
                path.rmtree() if path.is_dir() else path.unlink()
        raise


def copy_tree(local: PathLike, remote: epath.Path) -> None:
    """Copy every file under the local folder `local` to the same place under `remote` (overwriting)."""
    for source in sorted(pathlib.Path(local).rglob("*")):
        if source.is_file():
            target = remote / source.relative_to(local).as_posix()
            target.parent.mkdir(parents=True, exist_ok=True)
            epath.Path(source).copy(target, overwrite=True)


def tensorboard_writer(directory: epath.Path, purge_step: int | None = None, **kwargs):
    """A tensorboardX SummaryWriter on `directory`. For a bucket the events are written to a local
    folder and copied there through epath at every flush and at close."""
    from tensorboardX import SummaryWriter

    if not is_url(directory):
        return SummaryWriter(str(directory), purge_step=purge_step, **kwargs)

    class StagedSummaryWriter(SummaryWriter):
        def flush(self) -> None:
            super().flush()
            copy_tree(self.logdir, directory)

        def close(self) -> None:
            super().close()
            copy_tree(self.logdir, directory)
            shutil.rmtree(self.logdir, ignore_errors=True)

    return StagedSummaryWriter(tempfile.mkdtemp(prefix="emma_tensorboard_"), purge_step=purge_step, **kwargs)


@contextlib.contextmanager
def local_copy(path: PathLike) -> Iterator[pathlib.Path]:
    """`path` itself when it is local; for a URL, a copy of the file (or of a folder's files, one
    level: an HF folder) in a temporary local folder, for readers that need a local file."""
    if not is_url(path):
        yield pathlib.Path(path)
        return
    remote = epath.Path(path)
    if not remote.exists():
        raise FileNotFoundError(f"{remote} does not exist")
    with tempfile.TemporaryDirectory() as local:
        target = pathlib.Path(local) / remote.name
        if remote.is_dir():
            target.mkdir()
            for source in remote.iterdir():
                if source.is_file():
                    source.copy(target / source.name)
        else:
            remote.copy(target)
        yield target
