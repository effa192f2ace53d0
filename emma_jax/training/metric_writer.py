"""Scalars of a run: `metrics.jsonl` (one line per step, steps ascending) and TensorBoard events.

Only process 0 writes. Scalars written for the same step (the per-step loss, the log line, the
validation loss) merge into that step's one line. A run that resumes from step S first drops
every line past S (a killed run may have logged steps its checkpoint does not hold) and opens
TensorBoard with `purge_step=S + 1`, so a curve never shows a step twice.
"""

from __future__ import annotations

import json
import uuid
from typing import Any

import jax
from etils import epath

from emma_jax import files

METRICS_FILE = "metrics.jsonl"


def read_metrics(path: epath.Path) -> list[dict[str, Any]]:
    """The step records of a metrics.jsonl; a line cut short by a kill is dropped."""
    records = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int):
            records.append(record)
    return records


def records_up_to(records: list[dict[str, Any]], last_step: int) -> list[dict[str, Any]]:
    """One merged record per step <= `last_step`, ascending (later values win)."""
    merged: dict[int, dict[str, Any]] = {}
    for record in records:
        if record["step"] <= last_step:
            merged.setdefault(record["step"], {}).update(record)
    return [merged[s] for s in sorted(merged)]


class MetricWriter:
    """Writes scalars to `<workdir>/metrics.jsonl` and `<workdir>/tensorboard`; no-op off process 0.

    Locally each finished step's line is appended at once. A bucket cannot append: there the
    file is rewritten at each `sync()` (the loop's log steps) and at close.
    """

    def __init__(self, workdir: files.PathLike, *, resume_step: int):
        self.enabled = jax.process_index() == 0
        self._step: int | None = None
        self._row: dict[str, float] = {}
        if not self.enabled:
            return
        workdir = files.as_path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        self._path = workdir / METRICS_FILE
        self._remote = files.is_url(workdir)
        self._lines = [json.dumps(r) for r in records_up_to(read_metrics(self._path), resume_step)]
        files.write_atomically(self._path, "".join(line + "\n" for line in self._lines))
        self._tb = files.tensorboard_writer(  # a unique name: two starts within a second must not share a file
            workdir / "tensorboard", resume_step + 1 if resume_step else None, filename_suffix=f".{uuid.uuid4().hex[:8]}"
        )

    def write(self, step: int, scalars: dict[str, float]) -> None:
        """Add `scalars` to `step`'s line; the line is finished when a later step begins, or at `sync`."""
        if not self.enabled:
            return
        if self._step is not None and step != self._step:
            self._finish_step()
        self._step = step
        self._row.update(scalars)

    def _finish_step(self) -> None:
        line = json.dumps({"step": self._step, **self._row})
        self._lines.append(line)
        if not self._remote:
            with self._path.open("a") as f:
                f.write(line + "\n")
        for name, value in self._row.items():
            self._tb.add_scalar(name, value, self._step)
        self._step, self._row = None, {}

    def records(self) -> list[dict[str, Any]]:
        """Every finished step's scalars, as metrics.jsonl holds them."""
        return [json.loads(line) for line in self._lines] if self.enabled else []

    def sync(self) -> None:
        """Finish the current step's line and make every line visible where the workdir is (a
        bucket: rewrite the file, copy the events). The loop calls it before each checkpoint."""
        if not self.enabled:
            return
        if self._step is not None:
            self._finish_step()
        if self._remote:
            files.write_atomically(self._path, "".join(line + "\n" for line in self._lines))
            self._tb.flush()

    def close(self) -> None:
        if self.enabled:
            self.sync()
            self._tb.close()
