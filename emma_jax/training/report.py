"""What a run tells the person who started it: a progress line (its rate and ETA from
`StepClock`), a closing summary, a loss plot.

All three read the same facts: the scalars the loop writes to metrics.jsonl (`train/loss`,
`train/loss/<task>`, `val/loss/<task>`, `eval/<split>/<task>/<metric>`), so a summary printed
after a resume, or for a run that was already complete, shows what the file holds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import time
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from emma_jax import files
from emma_jax.data.batch import TASK_NAMES

Record = dict[str, Any]
PLOT_FILE = "loss.png"
LOG_STEP_KEY = "train/learning_rate"  # written on log steps only, beside the per-task losses


def duration(seconds: float) -> str:
    """3.2 -> '3s', 95 -> '1m35s', 4000 -> '1h06m'."""
    seconds = max(0, int(round(seconds)))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"


def task_losses(prefix: str, loss_sum: np.ndarray, count: np.ndarray) -> dict[str, float]:
    """{prefix/task: mean loss} for the tasks present."""
    return {f"{prefix}/{TASK_NAMES[i]}": float(loss_sum[i] / count[i]) for i in range(len(TASK_NAMES)) if count[i] > 0}


def log_step_scalars(metrics: Sequence[Mapping[str, Any]], *, param_norm: float, steps_per_s: float | None,
                     eta_s: float | None, batch_size: int) -> dict[str, float]:  # fmt: skip
    """The scalars of a log step from the step metrics fetched since the previous one: the last
    step's rates and norms, the interval's mean target tokens and per-task losses."""
    last = metrics[-1]
    scalars = {
        "train/learning_rate": float(last["learning_rate"]),
        "train/grad_norm": float(last["grad_norm"]),
        "train/param_norm": param_norm,
        "train/target_tokens_per_step": float(np.mean([m["tokens"] for m in metrics])),
    }
    if steps_per_s is not None:
        scalars.update({"train/steps_per_s": steps_per_s, "train/examples_per_s": steps_per_s * batch_size, "train/eta_s": eta_s})
    task_sum = sum(np.asarray(m["task_loss_sum"]) for m in metrics)
    task_count = sum(np.asarray(m["task_count"]) for m in metrics)
    return {**scalars, **task_losses("train/loss", task_sum, task_count)}


def progress_line(step: int, num_steps: int, loss: float, learning_rate: float, steps_per_s: float | None,
                  elapsed_s: float, eta_s: float | None) -> str:
    """`step 100/300  loss 1.655  lr 2.2e-03  12.1 steps/s  elapsed 21s  eta 17s`; rate and ETA
    are None (shown as -) until a rate measured after the first (compiling) step exists."""
    width = len(str(num_steps))
    rate = "-" if steps_per_s is None else f"{steps_per_s:.3g}"
    eta = "-" if eta_s is None else duration(eta_s)
    return (f"step {step:>{width}}/{num_steps}  loss {loss:.4g}  lr {learning_rate:.1e}  "
            f"{rate} steps/s  elapsed {duration(elapsed_s)}  eta {eta}")


def _last(records: Sequence[Record], prefix: str, marker: str | None = None) -> tuple[int | None, dict[str, float]]:
    """(step, {name without prefix: value}) of the last record holding a key under `prefix`
    (and the key `marker`)."""
    for record in reversed(records):
        found = {k[len(prefix):]: v for k, v in record.items() if k.startswith(prefix)}
        if found and (marker is None or marker in record):
            return record["step"], found
    return None, {}


def train_loss_means(records: Sequence[Record]) -> list[tuple[int, float]]:
    """(log step, mean per-step `train/loss` since the previous log step): the overall curve on
    the footing of the per-task losses, which log steps hold as interval means."""
    means, window = [], []
    for record in records:
        if "train/loss" in record:
            window.append(record["train/loss"])
        if LOG_STEP_KEY in record and window:
            means.append((record["step"], sum(window) / len(window)))
            window = []
    return means


@dataclasses.dataclass(frozen=True)
class Figures:
    """The last figures of a run, per task: train and validation loss, evaluation metrics."""

    train_step: int | None
    train: dict[str, float]  # "" is the overall loss
    validation_step: int | None
    validation: dict[str, float]
    evaluation_step: int | None
    evaluation: dict[str, dict[str, float]]  # task -> metric -> value

    @classmethod
    def from_records(cls, records: Sequence[Record], split: str = "validation") -> Figures:
        train_step, train = _last(records, "train/loss", marker=LOG_STEP_KEY)  # a log step: per-task losses
        val_step, val = _last(records, "val/loss")
        eval_step, flat = _last(records, f"eval/{split}/")
        evaluation: dict[str, dict[str, float]] = {}
        for name, value in flat.items():
            if "/" in name:
                task, metric = name.split("/", 1)
                evaluation.setdefault(task, {})[metric] = value
        strip = lambda d: {k.lstrip("/"): v for k, v in d.items()}  # noqa: E731
        train = strip(train)
        means = train_loss_means(records)
        if means and means[-1][0] == train_step:
            train[""] = means[-1][1]
        return cls(train_step, train, val_step, strip(val), eval_step, evaluation)


def _number(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.3f}"


def figures_table(figures: Figures) -> list[str]:
    """One row per task: train loss, validation loss and the evaluation metrics."""
    tasks = sorted((set(figures.train) | set(figures.validation) | set(figures.evaluation)) - {""})
    width = max([len("task")] + [len(t) for t in tasks])
    lines = [f"  {'task':<{width}}  {'train':>7}  {'valid':>7}  metrics"]
    for task in tasks:
        metrics = "  ".join(f"{k} {v:.3f}" for k, v in sorted(figures.evaluation.get(task, {}).items()))
        lines.append(f"  {task:<{width}}  {_number(figures.train.get(task)):>7}  "
                     f"{_number(figures.validation.get(task)):>7}  {metrics}".rstrip())
    lines.append(f"  {'all':<{width}}  {_number(figures.train.get('')):>7}  {_number(figures.validation.get('')):>7}")
    return lines


def summary(*, headline: str, figures: Figures, checkpoint: str | None, plot: str | None,
            next_commands: Sequence[str] = ()) -> str:
    """The closing block: a headline, the per-task figures, where things are, what to run next."""
    steps = [f"train loss at step {figures.train_step}" if figures.train_step else None,
             f"validation at step {figures.validation_step}" if figures.validation_step else None,
             f"generation metrics at step {figures.evaluation_step}" if figures.evaluation_step else None]
    lines = [headline]
    if figures.train or figures.validation:
        lines += ["  (" + ", ".join(s for s in steps if s) + ")"] + figures_table(figures)
    lines += [f"  checkpoint: {checkpoint or 'none saved'}"]
    if plot:
        lines.append(f"  loss plot:  {plot}")
    if next_commands:
        lines += ["next:"] + [f"  {command}" for command in next_commands]
    return "\n".join(lines)


def plot_losses(records: Sequence[Record], path: files.PathLike, *, title: str = "") -> bool:
    """Write train and validation loss per task against steps to a PNG; False when nothing to plot."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib import ticker

    def curves(prefix: str) -> dict[str, tuple[list[int], list[float]]]:
        out: dict[str, tuple[list[int], list[float]]] = {}
        for record in records:
            if prefix.startswith("train") and LOG_STEP_KEY not in record:
                continue  # per-task train losses are on log steps only
            for key, value in record.items():
                if key.startswith(prefix + "/") or (key == prefix and not prefix.startswith("train")):
                    name = key[len(prefix) + 1:] or "all"
                    out.setdefault(name, ([], []))[0].append(record["step"])
                    out[name][1].append(value)
        return out

    train = curves("train/loss")
    means = train_loss_means(records)
    if means:
        train["all"] = ([step for step, _ in means], [mean for _, mean in means])
    panels = [("train", train), ("validation", curves("val/loss"))]
    if not any(c for _, c in panels):
        return False
    figure, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for axis, (name, lines) in zip(axes, panels):
        for task, (steps, values) in sorted(lines.items()):
            style = dict(color="black", linewidth=2) if task == "all" else dict(linewidth=1)
            axis.plot(steps, values, label=task, marker="." if name == "validation" else None, **style)
        axis.set_title(f"{name} loss")
        axis.set_xlabel("step")
        axis.set_yscale("log")
        axis.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
        axis.yaxis.set_major_formatter(ticker.ScalarFormatter())
        axis.yaxis.set_minor_formatter(ticker.NullFormatter())
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("loss (mean per target token)")
    handles, labels = axes[0].get_legend_handles_labels() if panels[0][1] else axes[1].get_legend_handles_labels()
    figure.legend(handles, labels, loc="center right", fontsize="small")
    figure.suptitle(title)
    figure.tight_layout(rect=(0, 0, 0.85, 1))
    image = io.BytesIO()
    figure.savefig(image, format="png", dpi=90)
    plt.close(figure)
    files.write_atomically(files.as_path(path), image.getvalue())
    return True


def headline(*, step: int, num_steps: int, start_step: int, wall_s: float, compile_s: float,
             stopped_by: str | None) -> str:
    """What this start did, in one line."""
    if start_step >= num_steps:
        return (f"run already complete: step {step} of {num_steps}; nothing to train "
                f"(to train further, raise --config.train.num_steps)")
    if stopped_by is not None:
        return f"run stopped by {stopped_by} at step {step} of {num_steps}; the same command resumes it"
    resumed = f", resumed from step {start_step}" if start_step else ""
    return (f"run complete: {num_steps} steps{resumed} in {duration(wall_s)} "
            f"({duration(compile_s)} of it compiling the first step)")


class StepClock:
    """Wall time of one start, and the training rate measured after its first (compiling) step
    with evaluation time left out: what the progress line's steps/s and ETA use."""

    def __init__(self):
        self.started = time.perf_counter()
        self.compile_s = 0.0
        self._first: tuple[float, int] | None = None  # (time, step) when the first step finished
        self._paused_s = 0.0

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.started

    def first_step_done(self, step: int) -> None:
        now = time.perf_counter()
        self.compile_s, self._first = now - self.started, (now, step)

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        begin = time.perf_counter()
        try:
            yield
        finally:
            self._paused_s += time.perf_counter() - begin

    def steps_per_s(self, step: int) -> float | None:
        if self._first is None or step <= self._first[1]:
            return None
        return (step - self._first[1]) / max(time.perf_counter() - self._first[0] - self._paused_s, 1e-9)

