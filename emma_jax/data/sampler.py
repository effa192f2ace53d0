"""The capped temperature task sampler: which task and which example fills each batch slot.

Task i is drawn with probability p_i ∝ min(n_i, R·n_min)^(1/T) (paper: R=3, T=1; the original
code's `balancing_ratio` was R=2). Three mixing modes:

- `"example"`: every slot of the global batch draws its own task, independently.
- `"epoch"` (the original's capped mode, `balance_datasets`): the stream is cut into mixture
  epochs of E = Σ q_i examples, task i contributing exactly q_i = min(n_i, ⌊R·n_min⌋) (for T≠1,
  p_i·E rounded), shuffled together.
- `"batch"` (the original's proportional mode, which is R=None, T=1): one task per global batch.

Draws are pure functions of (seed, step): a Philox stream keyed by (seed, step) draws the tasks
of all G global slots, identically on every process; `"epoch"` uses one keyed by (seed, epoch).
Within a task, examples are read without replacement along a per-(task, pass) permutation: the
k-th draw of task i reads example perm_{i, k // n_i}[k % n_i]. The position is
`SamplerState(step, task_counts)`, a few integers independent of the number of processes (in
`"epoch"` mode the counters follow from the step). Each process reads its contiguous block of
the global slots (`process_slots`).

Unlike the original, which picks a fresh random subset of a capped task in every epoch, a
capped task here keeps walking its permutation: the same share, but every example is seen once
before any is seen twice.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Mapping, Sequence

import numpy as np

Mixing = Literal["example", "epoch", "batch"]

# SeedSequence stream ids, so task draws and permutations never share bits (pipeline uses 2, 3).
_TASK_STREAM = 0
_PERMUTATION_STREAM = 1
_MIXTURE_STREAM = 4


def capped_temperature_probabilities(
    sizes: Sequence[int], *, cap_ratio: float | None = 3.0, temperature: float = 1.0
) -> np.ndarray:
    """p_i ∝ min(n_i, R·n_min)^(1/T) over the tasks' sizes n_i; `cap_ratio=None` means no cap."""
    n = np.asarray(sizes, np.float64)
    if n.ndim != 1 or len(n) == 0 or np.any(n <= 0):
        raise ValueError(f"task sizes must be a non-empty list of positive counts, got {list(sizes)}")
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    if cap_ratio is not None:
        if cap_ratio < 1:
            raise ValueError(f"cap_ratio must be >= 1 (or None for no cap), got {cap_ratio}")
        n = np.minimum(n, cap_ratio * n.min())
    weights = n ** (1.0 / temperature)
    return weights / weights.sum()


@dataclasses.dataclass(frozen=True)
class SamplerState:
    """Position of the sampler: the next global step and how often each task has been drawn."""

    step: int
    task_counts: tuple[int, ...]

    def to_dict(self) -> dict:
        """A JSON-able form for the training checkpoint."""
        return {"step": self.step, "task_counts": list(self.task_counts)}

    @classmethod
    def from_dict(cls, d: Mapping) -> "SamplerState":
        return cls(step=int(d["step"]), task_counts=tuple(int(c) for c in d["task_counts"]))


@dataclasses.dataclass(frozen=True)
class GlobalDraw:
    """What every slot of one global batch holds: task index (G,) and example index in it (G,)."""

    step: int
    tasks: np.ndarray
    examples: np.ndarray

    def process_slice(self, process_index: int, process_count: int) -> "GlobalDraw":
        """The contiguous block of slots that one process reads."""
        slots = process_slots(len(self.tasks), process_index, process_count)
        return GlobalDraw(self.step, self.tasks[slots], self.examples[slots])


def process_slots(global_batch_size: int, process_index: int, process_count: int) -> slice:
    """Slots [p·G/P, (p+1)·G/P) of the global batch belong to process p."""
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    if global_batch_size % process_count:
        raise ValueError(f"global batch {global_batch_size} does not split over {process_count} processes")
    per = global_batch_size // process_count
    return slice(process_index * per, (process_index + 1) * per)


class TaskSampler:
    """Deterministic capped-temperature draws of (task, example) for every global batch slot."""

    def __init__(
        self,
        task_sizes: Sequence[int],
        global_batch_size: int,
        *,
        cap_ratio: float | None = 3.0,
        temperature: float = 1.0,
        mixing: Mixing = "example",
        seed: int = 0,
    ):
        if mixing not in ("example", "epoch", "batch"):
            raise ValueError(f"mixing must be 'example', 'epoch' or 'batch', got {mixing!r}")
        if global_batch_size <= 0:
            raise ValueError(f"global_batch_size must be positive, got {global_batch_size}")
        self.task_sizes = tuple(int(n) for n in task_sizes)
        self.probabilities = capped_temperature_probabilities(
            self.task_sizes, cap_ratio=cap_ratio, temperature=temperature
        )
        self.global_batch_size = global_batch_size
        self.mixing = mixing
        self.seed = seed
        self._cumulative = np.cumsum(self.probabilities)
        self._permutations: dict[int, tuple[int, np.ndarray]] = {}  # task -> (pass, permutation)
        self.epoch_quotas = _epoch_quotas(self.task_sizes, self.probabilities, cap_ratio, temperature)
        self._mixtures: dict[int, np.ndarray] = {}  # mixture epoch -> task of each position

    def initial_state(self) -> SamplerState:
        return SamplerState(step=0, task_counts=(0,) * len(self.task_sizes))

    def tasks_at(self, step: int) -> np.ndarray:
        """Task index of each of the G global slots at `step` (same on every process)."""
        if self.mixing == "epoch":
            return self._epoch_slots(step)[0]
        rng = np.random.Generator(np.random.Philox(np.random.SeedSequence([self.seed, _TASK_STREAM, step])))
        num_draws = self.global_batch_size if self.mixing == "example" else 1
        tasks = np.searchsorted(self._cumulative, rng.random(num_draws), side="right")
        tasks = np.minimum(tasks, len(self.task_sizes) - 1)  # guards cumsum rounding below 1.0
        return np.broadcast_to(tasks, (self.global_batch_size,)).astype(np.int64)

    def advance(self, state: SamplerState) -> SamplerState:
        """The state after `state.step` without looking up its examples (cheap replay)."""
        counts = np.asarray(state.task_counts, np.int64) + np.bincount(self.tasks_at(state.step), minlength=len(self.task_sizes))
        return SamplerState(state.step + 1, tuple(int(c) for c in counts))

    def draw(self, state: SamplerState) -> tuple[GlobalDraw, SamplerState]:
        """The global batch at `state.step` and the state after it."""
        if len(state.task_counts) != len(self.task_sizes):
            raise ValueError(f"state has {len(state.task_counts)} task counters, sampler has {len(self.task_sizes)} tasks")
        counts = np.asarray(state.task_counts, np.int64)
        if self.mixing == "epoch":
            if not np.array_equal(counts, self._epoch_counts(state.step * self.global_batch_size)):
                raise ValueError(f"state {state} is not a position of this sampler's epoch mixing")
            tasks, ordinals = self._epoch_slots(state.step)
        else:
            tasks = self.tasks_at(state.step)
            ordinals = counts[tasks] + _rank_within_task(tasks)
        examples = np.empty_like(ordinals)
        for task in np.unique(tasks):
            in_task = tasks == task
            epochs, positions = np.divmod(ordinals[in_task], self.task_sizes[task])
            chosen = np.empty_like(positions)
            for epoch in np.unique(epochs):
                chosen[epochs == epoch] = self._permutation(int(task), int(epoch))[positions[epochs == epoch]]
            examples[in_task] = chosen
        new_counts = counts + np.bincount(tasks, minlength=len(self.task_sizes))
        return GlobalDraw(state.step, tasks, examples), SamplerState(state.step + 1, tuple(int(c) for c in new_counts))

    def _mixture(self, epoch: int) -> np.ndarray:
        """Task of each position of a mixture epoch: q_i copies of i, shuffled (two epochs cached)."""
        mixture = self._mixtures.get(epoch)
        if mixture is None:
            layout = np.repeat(np.arange(len(self.task_sizes)), self.epoch_quotas)
            seq = np.random.SeedSequence([self.seed, _MIXTURE_STREAM, epoch])
            mixture = np.random.Generator(np.random.Philox(seq)).permutation(layout)
            # One assignment, so a thread reading the cache meanwhile sees the old or the new dict.
            self._mixtures = {**{e: m for e, m in self._mixtures.items() if e == epoch - 1}, epoch: mixture}
        return mixture

    def _epoch_counts(self, position: int) -> np.ndarray:
        """How often each task is drawn before global position `position` in epoch mixing."""
        epoch, offset = divmod(position, int(self.epoch_quotas.sum()))
        before = np.bincount(self._mixture(epoch)[:offset], minlength=len(self.task_sizes))
        return epoch * self.epoch_quotas + before

    def _epoch_slots(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Task and per-task ordinal of each global slot of `step` in epoch mixing."""
        first = step * self.global_batch_size
        positions = first + np.arange(self.global_batch_size)
        epochs, offsets = np.divmod(positions, int(self.epoch_quotas.sum()))
        tasks = np.concatenate([self._mixture(int(e))[offsets[epochs == e]] for e in np.unique(epochs)])
        return tasks, self._epoch_counts(first)[tasks] + _rank_within_task(tasks)

    def _permutation(self, task: int, epoch: int) -> np.ndarray:
        """The order in which `task`'s examples are read in its `epoch` (the last one is cached)."""
        cached = self._permutations.get(task)
        if cached is None or cached[0] != epoch:
            seq = np.random.SeedSequence([self.seed, _PERMUTATION_STREAM, task, epoch])
            cached = (epoch, np.random.Generator(np.random.Philox(seq)).permutation(self.task_sizes[task]))
            self._permutations[task] = cached
        return cached[1]


def _epoch_quotas(sizes: Sequence[int], probabilities: np.ndarray, cap_ratio: float | None, temperature: float) -> np.ndarray:
    """Examples of each task per mixture epoch: min(n_i, ⌊R·n_min⌋), or for T≠1 p_i·Σ of those
    rounded by largest remainder (so the quotas still sum to the epoch length)."""
    n = np.asarray(sizes, np.int64)
    capped = n if cap_ratio is None else np.minimum(n, int(cap_ratio * n.min()))
    if temperature == 1.0:
        return capped
    total = int(capped.sum())
    exact = probabilities * total
    quotas = np.floor(exact).astype(np.int64)
    quotas[np.argsort(quotas - exact)[: total - int(quotas.sum())]] += 1
    return quotas


def _rank_within_task(tasks: np.ndarray) -> np.ndarray:
    """For each slot, how many earlier slots of the same batch hold the same task."""
    order = np.argsort(tasks, kind="stable")
    sorted_tasks = tasks[order]
    starts = np.searchsorted(sorted_tasks, sorted_tasks, side="left")
    ranks = np.empty_like(tasks)
    ranks[order] = np.arange(len(tasks)) - starts
    return ranks
