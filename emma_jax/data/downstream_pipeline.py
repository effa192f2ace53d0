"""Fine-tuning batches of the DTC tasks (CR, AE, VG): items, on-the-fly formatting, sampling.

A split is a list of SimBot instances with a way to read each action's frames. `split_items`
turns it into example slots (`DownstreamItem`: CR on every instruction, VG on Search
instructions, AE on every action of the others) and their weighted-sampler groups, read from the
labels alone, before any feature file is opened. `DownstreamBatches` draws global batch k from
(seed, k) only (weighted with replacement at temperature T, as the original's
`WeightedRandomSampler`, or shuffled epochs), formats this process's rows with the slot's own
random stream (negatives, shuffled visual tokens, the clarification) and collates them into the
smallest frame bucket that holds the global batch; its position is {"next_batch": k}.
`ordered_batches` gives each item once, unaugmented, for validation.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from emma_jax.data.batch import BatchShape, IndexedBatches, collate, filler_batch
from emma_jax.data.instances import Frame
from emma_jax.data.pipeline import choose_bucket, slot_rng
from emma_jax.data.sources.simbot import ObjectNames, SimBotInstance, feature_paths, read_action_frames
from emma_jax.data.tasks import downstream as ds

Batch = dict[str, np.ndarray]
TRAIN_STREAM, SHUFFLE_STREAM = 11, 12  # random streams of the slots and of the epoch orders
FRAME_CACHE_SIZE = 256  # instances whose frames stay loaded


@dataclasses.dataclass(frozen=True)
class DownstreamItem:
    """One example slot: `task` on instance `instance`, over its actions [first_action, stop_action)."""

    task: str
    instance: int
    first_action: int
    stop_action: int
    group: str  # the weighted sampler's group, "task/label group"

    @property
    def num_frames(self) -> int:
        """Frames the example shows: one per action for AE, one for CR and VG."""
        return self.stop_action - self.first_action if self.task == ds.ACTION_TASK else 1


@dataclasses.dataclass(frozen=True)
class FormatSettings:
    """What the formatters need from a recipe's `downstream` settings."""

    max_text_tokens: int = ds.MAX_TEXT_TOKENS
    max_target_tokens: int = ds.MAX_TEXT_TOKENS
    shuffle_objects: bool = False
    negative_proba: float = 0.5
    missing_inventory_proba: tuple[float, float] = (0.0, 0.0)
    temporal_masks: bool = False
    writer: ds.InstructionWriter | None = None  # paraphrases and CDF instructions (training only)


@dataclasses.dataclass
class DownstreamSplit:
    """Instances, each action's frames (`action_frames(i)` for instance i), the negative pool."""

    instances: Sequence[SimBotInstance]
    action_frames: Callable[[int], list[list[Frame]]]
    negative_pool: Sequence[Frame]
    names: ObjectNames


# --- splits ---------------------------------------------------------------------------------


class FileFramePool(Sequence[Frame]):
    """Every colour image of a split's actions, read from its feature file when drawn."""

    def __init__(self, frames: Sequence[tuple[Path, int, str, int]]):
        self._frames = list(frames)  # (file, frame index, item named in errors, frames expected)

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, i):  # type: ignore[override]
        path, index, item, expected = self._frames[i]
        return _read_frames(path, item, expected)[index]


@functools.lru_cache(maxsize=FRAME_CACHE_SIZE)
def _read_frames(path: Path, item: str, expected: int | None) -> list[Frame]:
    return read_action_frames(path, item=item, expected=expected)


def _action_files(x: SimBotInstance, features_dir: Path) -> list[tuple[Path, str, int | None]]:
    """(file, item named in errors, colour images) of each action of an instance."""
    return [
        (path, f"instance {x.instance_id} action {a.id}", len(a.color_images) or None)
        for a, path in zip(x.actions, feature_paths(x, features_dir))
    ]


def file_split(instances: Sequence[SimBotInstance], features_dir: Path, names: ObjectNames) -> DownstreamSplit:
    """A split whose frames are the `{mission_id}_action{id}.pt` files under `features_dir`."""
    files = [_action_files(x, features_dir) for x in instances]
    pool = [(path, k, item, count) for per_instance in files for path, item, count in per_instance for k in range(count or 1)]
    return DownstreamSplit(
        instances, lambda i: [_read_frames(*f) for f in files[i]], FileFramePool(pool), names
    )


def memory_split(
    instances: Sequence[SimBotInstance], frames: Sequence[list[list[Frame]]], names: ObjectNames
) -> DownstreamSplit:
    """A split whose frames are in memory (generated data, tests)."""
    pool = [f for per_instance in frames for per_action in per_instance for f in per_action]
    return DownstreamSplit(instances, lambda i: frames[i], pool, names)


def missing_feature_files(instances: Sequence[SimBotInstance], features_dir: Path) -> list[int]:
    """Indices of the instances with an action whose feature file is absent."""
    return [i for i, x in enumerate(instances) if not all(p.is_file() for p in feature_paths(x, features_dir))]


# --- items ----------------------------------------------------------------------------------


def split_items(
    instances: Sequence[SimBotInstance], names: ObjectNames, tasks: Sequence[str], max_frames: int
) -> list[DownstreamItem]:
    """Example slots of `tasks`: CR per instruction, VG per Search instruction, AE per action of
    the others (history: the last `max_frames` actions, as the original keeps the last frames)."""
    unknown = set(tasks) - {ds.ROUTING_TASK, ds.ACTION_TASK, ds.GROUNDING_TASK}
    if unknown:
        raise ValueError(f"unknown downstream tasks {sorted(unknown)}")
    items = []
    for i, x in enumerate(instances):
        searching = x.actions[0].type == "Search"
        if ds.ROUTING_TASK in tasks:
            intent = ds.routing_intent(ds.routing_target(x, names).lower())
            items.append(DownstreamItem(ds.ROUTING_TASK, i, 0, len(x.actions), f"{ds.ROUTING_TASK}/{intent}"))
        if searching and ds.GROUNDING_TASK in tasks:
            _, box = ds.grounding_object(x.actions[-1], None, instance_id=x.instance_id)
            label = "search_negative" if box is None else "search_positive"
            items.append(DownstreamItem(ds.GROUNDING_TASK, i, 0, len(x.actions), f"{ds.GROUNDING_TASK}/{label}"))
        if not searching and ds.ACTION_TASK in tasks:
            for stop in range(1, len(x.actions) + 1):
                group = f"{ds.ACTION_TASK}/{ds.action_group(x.actions[stop - 1])}"
                items.append(DownstreamItem(ds.ACTION_TASK, i, max(0, stop - max_frames), stop, group))
    return items


def format_item(
    split: DownstreamSplit,
    item: DownstreamItem,
    tokenizer: ds.Tokenizer,
    settings: FormatSettings,
    rng: np.random.Generator | None,
) -> ds.DownstreamExample:
    """The example of one slot; `rng` None: no augmentation (validation)."""
    instance = split.instances[item.instance]
    frames = split.action_frames(item.instance)
    common = dict(rng=rng, shuffle_objects=settings.shuffle_objects and rng is not None, temporal=settings.temporal_masks,
                  max_text_tokens=settings.max_text_tokens, writer=settings.writer)  # fmt: skip
    if item.task == ds.ACTION_TASK:
        window = dataclasses.replace(
            instance,
            instance_id=f"{instance.instance_id}#{item.stop_action}",
            actions=instance.actions[item.first_action : item.stop_action],
        )
        return ds.format_action_execution(
            window, frames[item.first_action : item.stop_action], tokenizer, split.names,
            max_target_tokens=settings.max_target_tokens, **common,
        )  # fmt: skip
    negatives = dict(negative_pool=split.negative_pool, negative_proba=settings.negative_proba if rng is not None else 0.0,
                     max_target_tokens=settings.max_target_tokens)  # fmt: skip
    if item.task == ds.ROUTING_TASK:
        return ds.format_contextual_routing(instance, frames[0], tokenizer, split.names,
                                            missing_inventory_proba=settings.missing_inventory_proba, **negatives, **common)
    return ds.format_visual_grounding(instance, frames[-1], tokenizer, split.names, **negatives, **common)


def sampling_weights(items: Sequence[DownstreamItem], temperature: float) -> np.ndarray:
    """Draw probabilities of the items: the original's per-group weights at `temperature`, normalised."""
    weights = ds.example_weights([item.group for item in items], temperature)
    return weights / weights.sum()


def frame_buckets(bucket_frames: Sequence[int], max_frames: int, batch_size: int, *, objects_per_frame: int,
                  text_length: int, target_length: int) -> tuple[BatchShape, ...]:  # fmt: skip
    """One bucket per frame count of `bucket_frames` below `max_frames`, and one of `max_frames`."""
    counts = sorted({f for f in bucket_frames if 0 < f < max_frames} | {max_frames})
    return tuple(BatchShape(batch_size, f, f * objects_per_frame, text_length, target_length) for f in counts)


def bucket_for(buckets: Sequence[BatchShape], num_frames: int) -> BatchShape:
    """The smallest bucket with `num_frames` frames (`frame_buckets` give each frame its regions)."""
    return choose_bucket(buckets, num_frames, 0)


def collated(examples: Sequence[ds.DownstreamExample], shape: BatchShape) -> Batch:
    """`examples` padded into `shape`, labels of the past actions ignored."""
    batch = collate([e.encoded for e in examples], shape)
    return ds.mask_past_action_labels(batch, [e.label_start for e in examples])


# --- streams --------------------------------------------------------------------------------


class DownstreamBatches(IndexedBatches):
    """The training stream: global batch k drawn from (seed, k), this process's rows formatted.

    `weights` (sum 1): draws with replacement; None: the items shuffled anew every epoch.
    """

    def __init__(
        self,
        split: DownstreamSplit,
        items: Sequence[DownstreamItem],
        tokenizer: ds.Tokenizer,
        settings: FormatSettings,
        buckets: Sequence[BatchShape],
        *,
        global_batch_size: int,
        rows: slice,
        weights: np.ndarray | None,
        seed: int,
    ):
        if not items:
            raise ValueError("the training split has no examples of the configured tasks")
        self.split, self.items, self.tokenizer, self.settings = split, list(items), tokenizer, settings
        self.buckets, self.global_batch_size, self.rows = tuple(buckets), global_batch_size, rows
        self.weights, self.seed = weights, seed

    def draw(self, k: int) -> np.ndarray:
        """The item indices of global batch k."""
        size, n = self.global_batch_size, len(self.items)
        if self.weights is not None:
            rng = np.random.default_rng([self.seed, TRAIN_STREAM, k])
            return rng.choice(n, size=size, p=self.weights)
        positions = np.arange(k * size, (k + 1) * size)
        epochs = positions // n
        orders = {e: np.random.default_rng([self.seed, SHUFFLE_STREAM, e]).permutation(n) for e in np.unique(epochs)}
        return np.array([orders[e][p % n] for e, p in zip(epochs, positions)])

    def batch(self, k: int) -> Batch:
        drawn = self.draw(k)
        shape = bucket_for(self.buckets, max(self.items[i].num_frames for i in drawn))
        local = range(self.global_batch_size)[self.rows]
        examples = [
            format_item(self.split, self.items[drawn[slot]], self.tokenizer, self.settings,
                        slot_rng(self.seed, TRAIN_STREAM, k, slot))
            for slot in local
        ]  # fmt: skip
        return collated(examples, dataclasses.replace(shape, batch_size=len(local)))


def ordered_batches(
    split: DownstreamSplit,
    items: Sequence[DownstreamItem],
    tokenizer: ds.Tokenizer,
    settings: FormatSettings,
    buckets: Sequence[BatchShape],
    *,
    process_index: int = 0,
    process_count: int = 1,
) -> Iterator[tuple[Batch, list[ds.DownstreamExample]]]:
    """Each item once, unaugmented: (batch, its real examples) per step, with the same number of
    batches of the same shapes on every process (rows past a process's share are fillers).

    `buckets` hold the per-process batch size; items are read in frame-count order, so a
    batch pads to the fewest frames it can.
    """
    order = sorted(range(len(items)), key=lambda i: (items[i].num_frames, i))
    bounds = np.linspace(0, len(order), process_count + 1).round().astype(int)
    shares = [order[bounds[p] : bounds[p + 1]] for p in range(process_count)]
    batch_size = buckets[0].batch_size
    for b in range(-(-max(len(s) for s in shares) // batch_size)):
        parts = [share[b * batch_size : (b + 1) * batch_size] for share in shares]
        shape = bucket_for(buckets, max(items[i].num_frames for part in parts for i in part))
        mine = parts[process_index]
        examples = [format_item(split, items[i], tokenizer, settings, None) for i in mine]
        if examples:
            yield collated(examples, shape), examples
        else:
            template = format_item(split, items[next(i for part in parts for i in part)], tokenizer, settings, None)
            yield filler_batch(template.encoded, shape), []
