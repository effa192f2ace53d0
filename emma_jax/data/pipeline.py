"""The pretraining input pipeline: sampler draws -> records -> task examples -> fixed-shape batches.

Every process runs the same `TaskSampler`, so all agree on the global batch of each step; a
process reads only its contiguous block of slots (`sampler.process_slots`). The bucket (a
`BatchShape`) is the smallest whose frame and object counts hold every example of the *global*
batch, read from the `SplitIndex` rather than the records, so every process pads to the same
shape and jit compiles once per bucket. A slot's randomness (template, masking, ITM negative)
comes from (seed, step, global slot), so a batch depends on neither the process count nor the
prefetching. Steps are a grain `MapDataset` mapped by `StepBatches` and prefetched by threads or
grain worker processes.

The position is the sampler's `SamplerState` (`state`, `restore`): a few integers to store in the
training checkpoint. `ordered_batches` reads a split once, in order, for evaluation.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from typing import Any, Callable, Iterator, Mapping, Protocol, Sequence

import grain.python as grain
import numpy as np

from emma_jax.data import instances as inst
from emma_jax.data.batch import FILLER_TASK_ID, BatchShape, EncodedExample, collate, filler_batch
from emma_jax.data.sampler import GlobalDraw, Mixing, SamplerState, TaskSampler, process_slots
from emma_jax.data.tasks import pretraining as tasks_lib
from emma_jax.data.tfds_builder import SplitIndex

# SeedSequence stream ids of example randomness (the sampler uses 0 and 1).
TRAIN_STREAM = 2
ORDERED_STREAM = 3

Batch = dict[str, np.ndarray]


class RecordSource(Protocol):
    """Random access to records by index (`tfds` `as_data_source()[split]` is one)."""

    def __len__(self) -> int: ...

    def __getitem__(self, key: int) -> dict: ...

    def __getitems__(self, keys: Sequence[int]) -> Sequence[dict]: ...


@dataclasses.dataclass(frozen=True)
class ExampleRequest:
    """One example to make: item `item` of `task` on record `record`, for global slot `slot` of
    `step` (in ordered reading, step 0 and slot the example's position in the split)."""

    task: str
    record: int
    item: int
    step: int
    slot: int


ExampleFn = Callable[[inst.Instance, ExampleRequest, np.random.Generator], "EncodedExample | None"]
"""Makes a request's example from its instance with the slot's random stream; None: unusable."""


def slot_rng(seed: int, stream: int, step: int, slot: int) -> np.random.Generator:
    """The random stream of one global batch slot, the same whichever process reads it."""
    return np.random.Generator(np.random.Philox(np.random.SeedSequence([seed, stream, step, slot])))


class LazyInstances(Sequence[inst.Instance]):
    """Instances of a record source (all, or those of `records`), decoded on access: ITM's pool
    of negatives, which `negative_pool` restricts to captioned records."""

    def __init__(self, source: RecordSource, records: Sequence[int] | None = None):
        self.source = source
        self.records = np.arange(len(source)) if records is None else np.asarray(records)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i):  # type: ignore[override]
        return inst.record_to_instance(self.source[int(self.records[i])])


def negative_pool(source: RecordSource, index: SplitIndex) -> LazyInstances:
    """The records ITM draws negative captions from: those with a caption (an ITM example).

    Uniform over them is what rejection from all records gives, without reading the rest.
    """
    return LazyInstances(source, np.unique(index.task_examples["itm"][:, 0]))


def pretraining_example_fn(
    tokenizer: tasks_lib.TextEncoder,
    negatives: Sequence[inst.Instance],
    *,
    limits: tasks_lib.LengthLimits,
    task_config: tasks_lib.TaskConfig = tasks_lib.TaskConfig(),
) -> ExampleFn:
    """The `ExampleFn` of the seven pretraining tasks: `make_task_output`, then tokenization.

    `limits` should be the buckets' text and target lengths; ITM negatives come from `negatives`
    (usually `negative_pool` of the same split).
    """

    def make(instance: inst.Instance, request: ExampleRequest, rng: np.random.Generator) -> EncodedExample | None:
        output = tasks_lib.make_task_output(
            request.task, instance, rng, request.item, config=task_config, negatives=negatives
        )
        return None if output is None else tasks_lib.encode_task_output(output, tokenizer, limits)

    return make


def check_buckets(buckets: Sequence[BatchShape]) -> tuple[BatchShape, ...]:
    """Buckets sorted by encoder length, all of one batch size, no two of the same frames and objects."""
    buckets = tuple(sorted(buckets, key=lambda b: (b.encoder_length, b.num_frames)))
    if not buckets:
        raise ValueError("at least one bucket (BatchShape) is needed")
    if len({b.batch_size for b in buckets}) != 1:
        raise ValueError(f"buckets must share one (per-process) batch size, got {[b.batch_size for b in buckets]}")
    sizes = [(b.num_frames, b.num_objects) for b in buckets]
    if len(set(sizes)) != len(sizes):
        raise ValueError(f"two buckets have the same (frames, objects): {sizes}")
    return buckets


def choose_bucket(buckets: Sequence[BatchShape], num_frames: int, num_objects: int) -> BatchShape:
    """The shortest bucket (`check_buckets` order) holding `num_frames` frames and `num_objects` objects."""
    for bucket in buckets:
        if num_frames <= bucket.num_frames and num_objects <= bucket.num_objects:
            return bucket
    raise ValueError(
        f"an example has {num_frames} frames and {num_objects} objects; no bucket holds that "
        f"(buckets: {[(b.num_frames, b.num_objects) for b in buckets]})"
    )


class BatchMaker:
    """Reads requests' records, makes their examples and collates them into one bucket."""

    def __init__(self, source: RecordSource, example_fn: ExampleFn, seed: int, stream: int):
        self.source = source
        self.example_fn = example_fn
        self.seed = seed
        self.stream = stream
        self.skipped: collections.Counter[str] = collections.Counter()  # unusable examples per task, this process

    def examples(self, requests: Sequence[ExampleRequest]) -> list[EncodedExample | None]:
        """The examples of `requests`, in order, None where unusable (records read in one call)."""
        records = self.source.__getitems__([r.record for r in requests])
        examples = []
        for request, record in zip(requests, records):
            instance = inst.record_to_instance(record)
            example = self.example_fn(instance, request, slot_rng(self.seed, self.stream, request.step, request.slot))
            if example is None:
                self.skipped[request.task] += 1
                logging.info("no %s example from record %d item %d: a filler row", request.task, request.record, request.item)
            examples.append(example)
        return examples

    def batch(self, requests: Sequence[ExampleRequest], shape: BatchShape) -> Batch:
        """The requests' examples padded into `shape`, row k holding request k; unusable requests
        and rows past the last request are filler rows."""
        return self.collate(requests, self.examples(requests), shape)

    def collate(self, requests: Sequence[ExampleRequest], examples: Sequence[EncodedExample | None], shape: BatchShape) -> Batch:
        """`examples` (of `requests`, None where unusable) as `batch` lays them out."""
        usable = [k for k, ex in enumerate(examples) if ex is not None]
        if not usable:
            return self.fillers(requests, shape)
        batch = collate([examples[k] for k in usable], shape)
        if len(usable) == len(requests):  # the usual case: rows already in request order
            return batch
        rows = usable + [k for k in range(shape.batch_size) if k not in set(usable)]  # collated row -> batch row
        order = np.argsort(rows)
        return {key: value[order] for key, value in batch.items()}

    def fillers(self, templates: Sequence[ExampleRequest], shape: BatchShape) -> Batch:
        """A batch of filler rows only, keyed and shaped like the first usable template's."""
        for request in templates:
            (example,) = self.examples([request])
            if example is not None:
                return filler_batch(example, shape)
        raise ValueError(f"none of {len(templates)} requests gives a usable example to shape a filler batch")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """How to sample and shape pretraining batches (`buckets` hold the per-process batch size).

    `num_threads` threads make batches ahead (`prefetch` each); with `num_workers` > 0, grain
    worker processes make them instead (each process sees the whole step's draw, cheaply replayed).
    """

    global_batch_size: int
    buckets: tuple[BatchShape, ...]
    tasks: tuple[str, ...] = tasks_lib.PRETRAINING_TASKS
    cap_ratio: float | None = 3.0
    temperature: float = 1.0
    mixing: Mixing = "example"
    seed: int = 0
    prefetch: int = 2
    num_threads: int = 1
    num_workers: int = 0


class StepBatches:
    """step -> this process's batch: the pure part of the pipeline, picklable for grain workers.

    `__call__(step)` replays the sampler from `start` (counters only) up to `step`; calls for
    increasing steps, as a worker makes them, replay each step once.
    """

    def __init__(
        self, sampler: TaskSampler, start: SamplerState, index: SplitIndex, config: PipelineConfig, slots: slice, maker: BatchMaker
    ):
        self.sampler, self.start, self.index, self.config, self.slots, self.maker = sampler, start, index, config, slots, maker
        self.buckets = check_buckets(config.buckets)
        self._task_examples = [index.task_examples[t] for t in config.tasks]
        self._cursor = start
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_lock"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, _lock=threading.Lock())

    def draw_at(self, step: int) -> GlobalDraw:
        """The global draw of `step` (>= `start.step`)."""
        if step < self.start.step:
            raise ValueError(f"step {step} is before this pipeline's start {self.start.step}")
        with self._lock:
            if self._cursor.step > step:
                self._cursor = self.start
            while self._cursor.step < step:
                self._cursor = self.sampler.advance(self._cursor)
            draw, self._cursor = self.sampler.draw(self._cursor)
        return draw

    def global_examples(self, draw: GlobalDraw) -> np.ndarray:
        """(record, item) of every global slot of a draw, (G, 2)."""
        return np.stack([self._task_examples[t][e] for t, e in zip(draw.tasks, draw.examples)])

    def bucket_for(self, draw: GlobalDraw) -> BatchShape:
        """The bucket of a step: the shortest holding every example of the global batch."""
        records = self.global_examples(draw)[:, 0]
        return choose_bucket(self.buckets, int(self.index.num_frames[records].max()), int(self.index.num_regions[records].max()))

    def local_requests(self, draw: GlobalDraw) -> list[ExampleRequest]:
        """This process's slots of a draw, as requests."""
        rows = self.global_examples(draw)
        return [
            ExampleRequest(self.config.tasks[draw.tasks[s]], int(rows[s, 0]), int(rows[s, 1]), draw.step, s)
            for s in range(self.slots.start, self.slots.stop)
        ]

    def batch_for(self, draw: GlobalDraw) -> Batch:
        """This process's batch of a global draw."""
        return self.maker.batch(self.local_requests(draw), self.bucket_for(draw))

    def __call__(self, step: int) -> Batch:
        return self.batch_for(self.draw_at(step))


_NUM_STEPS = 2**62  # the stream's length for grain: unbounded in practice


class PretrainingPipeline:
    """Infinite iterator of this process's pretraining batches; its position is `state`.

    A grain `MapDataset` over steps, mapped by `StepBatches`, prefetched by threads or worker
    processes; order and content depend only on (seed, step), never on the parallelism.
    """

    def __init__(
        self,
        source: RecordSource,
        index: SplitIndex,
        example_fn: ExampleFn,
        config: PipelineConfig,
        *,
        process_index: int = 0,
        process_count: int = 1,
    ):
        unknown = [t for t in config.tasks if t not in index.task_examples]
        if unknown:
            raise ValueError(f"tasks {unknown} are not in the dataset's index {sorted(index.task_examples)}")
        empty = [t for t in config.tasks if len(index.task_examples[t]) == 0]
        if empty:
            raise ValueError(f"tasks {empty} have no examples in this split; leave them out of `tasks`")
        slots = process_slots(config.global_batch_size, process_index, process_count)
        buckets = check_buckets(config.buckets)
        if buckets[0].batch_size != slots.stop - slots.start:
            raise ValueError(
                f"bucket batch size {buckets[0].batch_size} is not the per-process share "
                f"{config.global_batch_size} / {process_count} of the global batch"
            )
        records = np.unique(np.concatenate([index.task_examples[t][:, 0] for t in config.tasks]))
        choose_bucket(buckets, int(index.num_frames[records].max()), int(index.num_regions[records].max()))
        self.config = config
        self.sampler = TaskSampler(
            [len(index.task_examples[t]) for t in config.tasks],
            config.global_batch_size,
            cap_ratio=config.cap_ratio,
            temperature=config.temperature,
            mixing=config.mixing,
            seed=config.seed,
        )
        self.maker = BatchMaker(source, example_fn, config.seed, TRAIN_STREAM)
        self._index, self._slots = index, slots
        self.restore(self.sampler.initial_state())

    @property
    def state(self) -> SamplerState:
        """Position of the batch the next `next()` returns (store it in the checkpoint)."""
        return self._state

    def restore(self, state: SamplerState) -> None:
        """Continue from a stored `state` (batches made ahead are dropped)."""
        if len(state.task_counts) != len(self.config.tasks):
            raise ValueError(f"state has {len(state.task_counts)} task counters, the pipeline {len(self.config.tasks)} tasks")
        self.close()
        self.steps = StepBatches(self.sampler, state, self._index, self.config, self._slots, self.maker)
        dataset = grain.MapDataset.range(state.step, _NUM_STEPS).map(self.steps).to_iter_dataset(
            grain.ReadOptions(num_threads=self.config.num_threads, prefetch_buffer_size=self.config.prefetch)
        )
        if self.config.num_workers > 0:
            dataset = dataset.mp_prefetch(grain.MultiprocessingOptions(num_workers=self.config.num_workers))
        self._iterator = iter(dataset)
        self._state = state

    def __iter__(self) -> Iterator[Batch]:
        return self

    def __next__(self) -> Batch:
        batch = next(self._iterator)
        if self.config.num_workers > 0:  # out of grain's shared memory, which it frees on deletion
            batch = {key: np.array(value) for key, value in batch.items()}
        self._state = self.sampler.advance(self._state)
        return batch

    def close(self) -> None:
        """Stop prefetching (threads or worker processes)."""
        iterator = getattr(self, "_iterator", None)
        if iterator is not None and hasattr(iterator, "close"):
            iterator.close()


def ordered_requests(
    index: SplitIndex, tasks: Sequence[str], process_index: int, process_count: int
) -> list[ExampleRequest]:
    """This process's contiguous share of every example of `tasks` in a split, in order.

    Shares differ in length by at most one; `ordered_batches` pads them to equal batch counts.
    """
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    rows = [(t, int(r), int(i)) for t in tasks for r, i in index.task_examples[t]]
    bounds = np.linspace(0, len(rows), process_count + 1).round().astype(int)
    start, stop = bounds[process_index], bounds[process_index + 1]
    return [ExampleRequest(t, r, i, step=0, slot=k) for k, (t, r, i) in enumerate(rows[start:stop], start)]


def ordered_batches(
    source: RecordSource,
    index: SplitIndex,
    example_fn: ExampleFn,
    buckets: Sequence[BatchShape],
    *,
    tasks: Sequence[str] = tasks_lib.PRETRAINING_TASKS,
    seed: int = 0,
    process_index: int = 0,
    process_count: int = 1,
) -> Iterator[tuple[Batch, list[Mapping[str, Any]]]]:
    """Each example of `tasks` once, for evaluation: (batch, each row's references). Every process
    yields the same number of batches, the k-th of the same shape on all; rows past a share's end
    are fillers."""
    buckets = check_buckets(buckets)
    batch_size = buckets[0].batch_size
    shares = [ordered_requests(index, tasks, p, process_count) for p in range(process_count)]
    maker = BatchMaker(source, example_fn, seed, ORDERED_STREAM)
    for b in range(-(-max(len(s) for s in shares) // batch_size)):
        parts = [share[b * batch_size : (b + 1) * batch_size] for share in shares]
        records = [r.record for part in parts for r in part]
        shape = choose_bucket(buckets, int(index.num_frames[records].max()), int(index.num_regions[records].max()))
        mine = parts[process_index]
        if not mine:
            yield maker.fillers([r for part in parts for r in part], shape), [{}] * batch_size
            continue
        examples = maker.examples(mine)
        references = [dict(ex.references) if ex is not None else {} for ex in examples]
        yield maker.collate(mine, examples, shape), references + [{}] * (batch_size - len(mine))


def measure_throughput(batches: Iterator[Batch], *, num_steps: int, warmup_steps: int = 2) -> dict[str, float]:
    """Real examples per second of an iterator after `warmup_steps`: per wall-clock second, and
    per CPU second of this process (all threads; steadier on a shared machine)."""
    for _ in range(warmup_steps):
        next(batches)
    wall, cpu, examples = time.perf_counter(), time.process_time(), 0
    for _ in range(num_steps):
        examples += int((next(batches)["task_id"] != FILLER_TASK_ID).sum())
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {"examples_per_s": examples / wall, "examples_per_cpu_s": examples / cpu, "batches_per_s": num_steps / wall}
