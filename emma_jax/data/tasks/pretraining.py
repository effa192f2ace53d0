"""The seven image pretraining tasks as pure functions: instance (+ rng) -> `TaskOutput`.

Each task formats a prompt drawn uniformly from the original's templates and a target framed as
the original frames it (`datamodules/pretrain_dataset.py`):

| task | source text | target text |
|---|---|---|
| mlm | "Denoise: a <mask> on the <mask>" (each word masked with p, at least one) | the unmasked text |
| itm | "Assess the statement: {caption without end dots}" (half from another image) | "true" / "false" |
| captioning | "Caption this image" | the caption |
| dense_captioning | "Caption <vis_token_n>" | the region's caption |
| visual_grounding | "Find the object: {region caption}" | "<vis_token_n>" |
| vqa | "Answer: {question}" | one of the answers |
| relation_detection | "Explain how <vis_token_i> relates to <vis_token_j>" | "{attrs} {subject} {predicate} {attrs} {object}" |

(relation targets carry up to two attributes of each side, drawn without replacement.)

A region is referenced by the visual token of the detected box with the highest IoU with its
annotated box, when that IoU exceeds `match_threshold` (0.5). MLM's texts are the captions and
then the distinct region captions, as the original's instance expansion makes them.
`encode_task_output` tokenizes an output into the batch contract's `EncodedExample`.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Protocol, Sequence

import numpy as np

from emma_jax import vocabulary
from emma_jax.data.batch import PRETRAINING_TASK_NAMES, EncodedExample
from emma_jax.data.instances import Instance, Region
from emma_jax.data.tasks.regions import VisualInputs, match_boxes, visual_inputs

_MASK = vocabulary.SPECIAL_TOKENS[vocabulary.MASK_ID]

PRETRAINING_TASKS = PRETRAINING_TASK_NAMES

# The original's prompt templates (`pretrain_instances/datamodels.py`), sampled uniformly.
TEMPLATES: Mapping[str, tuple[str, ...]] = {
    "mlm": (
        "Denoise: {caption}",
        "Denoise the statement: {caption}",
        "Denoise the description: {caption}",
        "Reconstruct: {caption}",
        "Reconstruct the description: {caption}",
        "Reconstruct the statement: {caption}",
    ),
    "itm": (
        "Assess the statement: {statement}",
        "Assess the description: {statement}",
        "Evaluate the statement: {statement}",
        "Evaluate the description: {statement}",
    ),
    "captioning": (
        "Caption this",
        "Caption the image",
        "Caption this image",
        "Describe this",
        "Describe the image",
        "Describe this image",
    ),
    "dense_captioning": (
        "Caption {region}",
        "Caption object {region}",
        "Describe {region}",
        "Describe object {region}",
    ),
    "visual_grounding": (
        "Find the object: {caption}",
        "Locate the object: {caption}",
        "Pick the object: {caption}",
        "Select the object: {caption}",
    ),
    "vqa": (
        "Answer: {question}",
        "Answer the question: {question}",
        "What is the answer to: {question}",
        "What is the answer to the question: {question}",
    ),
    "relation_detection": (
        "Explain the relationship between: {subject} and {object}",
        "Explain how {subject} relates to {object}",
        "Describe the relationship between {subject} and {object}",
        "Describe how {subject} relates to {object}",
    ),
}


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Knobs of the tasks; defaults are the original's."""

    mlm_probability: float = 0.3
    itm_negative_probability: float = 0.5
    match_threshold: float = 0.5  # a region matches a detected box when IoU > this
    max_negative_draws: int = 1000


@dataclasses.dataclass(frozen=True)
class TaskOutput:
    """One task example before tokenization.

    `referenced_objects` are the rows of `visual.object_*` whose visual tokens the source and
    target texts contain, in order of appearance (source first). `references` are what a
    generation metric scores against beyond the target: all answers of a VQA question
    ("answers"), all captions of the image ("captions", with the image's id: "image"), a grounded
    region's annotated box ("box").
    """

    task: str
    instance_id: str
    source_text: str
    target_text: str
    visual: VisualInputs
    referenced_objects: tuple[int, ...] = ()
    references: Mapping[str, object] = dataclasses.field(default_factory=dict)


def _template(task: str, rng: np.random.Generator) -> str:
    options = TEMPLATES[task]
    return options[int(rng.integers(len(options)))]


def _visual(instance: Instance) -> VisualInputs:
    return visual_inputs(instance.frames, item=f"instance {instance.instance_id!r}")


def _vis_token(visual: VisualInputs, row: int) -> str:
    return vocabulary.vis_token(int(visual.visual_token_ids[row]) - vocabulary.FIRST_VIS_TOKEN_ID + 1)


def _output(task: str, instance: Instance, source: str, target: str, references: Mapping[str, object] | None = None) -> TaskOutput:
    return TaskOutput(task, instance.instance_id, source, target, _visual(instance), references=references or {})


# ----------------------------------------------------------------------------- task items


def mlm_texts(instance: Instance) -> tuple[str, ...]:
    """The texts MLM masks: every caption, then each distinct region caption."""
    region_captions = dict.fromkeys(region.caption for region in instance.regions)
    return tuple(instance.captions) + tuple(region_captions)


def task_items(instance: Instance) -> list[tuple[str, int]]:
    """(task, index) pairs an image instance expands into, as the original's pretrain instances.

    One per caption (mlm also per distinct region caption; itm, captioning), per QA pair (vqa),
    one per instance with regions (dense captioning, visual grounding) or relations. Videos
    yield none of these image tasks.
    """
    if instance.media_type != "image":
        return []
    sizes = {
        "mlm": len(mlm_texts(instance)),
        "itm": len(instance.captions),
        "captioning": len(instance.captions),
        "dense_captioning": int(bool(instance.regions)),
        "visual_grounding": int(bool(instance.regions)),
        "vqa": len(instance.qa_pairs),
        "relation_detection": int(bool(instance.relations)),
    }
    return [(task, index) for task in PRETRAINING_TASKS for index in range(sizes[task])]


# ----------------------------------------------------------------------------- the tasks


def mask_words(text: str, rng: np.random.Generator, probability: float) -> str | None:
    """Replace each whitespace-separated word by `<mask>` with `probability` (at least one word)."""
    words = text.split()
    if len(text) < 2 or not words:
        return None
    masked = rng.random(len(words)) < probability
    if not masked.any():
        masked[int(rng.integers(len(words)))] = True
    return " ".join(_MASK if m else w for w, m in zip(words, masked))


def mlm(
    instance: Instance, rng: np.random.Generator, index: int = 0, config: TaskConfig = TaskConfig()
) -> TaskOutput | None:
    """Masked language modelling of text `index` of `mlm_texts`; None if the text is under 2 characters."""
    text = mlm_texts(instance)[index]
    masked = mask_words(text, rng, config.mlm_probability)
    if masked is None:
        return None
    return _output("mlm", instance, _template("mlm", rng).format(caption=masked), text)


def draw_negative_caption(
    instance: Instance, negatives: Sequence[Instance], rng: np.random.Generator, max_draws: int
) -> str:
    """A caption of a random image instance of `negatives` that shows none of `instance`'s images."""
    own = set(instance.image_ids) | {instance.instance_id}
    for _ in range(max_draws if negatives else 0):
        other = negatives[int(rng.integers(len(negatives)))]
        if other.media_type == "image" and other.captions and own.isdisjoint({*other.image_ids, other.instance_id}):
            return other.captions[int(rng.integers(len(other.captions)))]
    raise ValueError(
        f"ITM for instance {instance.instance_id!r}: no captioned image from another picture among "
        f"{len(negatives)} negative candidates after {max_draws} draws"
    )


def itm(
    instance: Instance,
    rng: np.random.Generator,
    index: int = 0,
    config: TaskConfig = TaskConfig(),
    negatives: Sequence[Instance] = (),
) -> TaskOutput:
    """Image-text matching of caption `index`, replaced with p=0.5 by one of another image ("false")."""
    caption, target = instance.captions[index], "true"
    if rng.random() < config.itm_negative_probability:
        caption, target = draw_negative_caption(instance, negatives, rng, config.max_negative_draws), "false"
    return _output("itm", instance, _template("itm", rng).format(statement=caption.strip(".")), target)


def captioning(
    instance: Instance, rng: np.random.Generator, index: int = 0, config: TaskConfig = TaskConfig()
) -> TaskOutput:
    """Caption `index` as the target of a captioning prompt."""
    references = {"captions": tuple(instance.captions), "image": instance.instance_id}
    return _output("captioning", instance, _template("captioning", rng), instance.captions[index], references)


def vqa(instance: Instance, rng: np.random.Generator, index: int = 0, config: TaskConfig = TaskConfig()) -> TaskOutput:
    """QA pair `index`: the question in a prompt, one of its answers (uniformly) as the target."""
    qa = instance.qa_pairs[index]
    answer = qa.answers[int(rng.integers(len(qa.answers)))]
    return _output("vqa", instance, _template("vqa", rng).format(question=qa.question), answer, {"answers": qa.answers})


def matched_regions(instance: Instance, visual: VisualInputs, threshold: float) -> list[tuple[int, int]]:
    """(region index, object row) of each region whose caption has > 1 character and that matches a box."""
    boxes = np.array([region.box for region in instance.regions]).reshape(-1, 4)
    rows, ok = match_boxes(boxes, visual.object_coordinates, threshold)
    return [(k, int(rows[k])) for k, region in enumerate(instance.regions) if ok[k] and len(region.caption) > 1]


def _pick_region(
    instance: Instance, rng: np.random.Generator, config: TaskConfig
) -> tuple[Region, int, VisualInputs] | None:
    """A random matched region, its object row, and the instance's visual inputs."""
    visual = _visual(instance)
    candidates = matched_regions(instance, visual, config.match_threshold)
    if not candidates:
        return None
    region_index, row = candidates[int(rng.integers(len(candidates)))]
    return instance.regions[region_index], row, visual


def visual_grounding(
    instance: Instance, rng: np.random.Generator, index: int = 0, config: TaskConfig = TaskConfig()
) -> TaskOutput | None:
    """A random matched region's caption -> the visual token of its box; None if no region matches."""
    picked = _pick_region(instance, rng, config)
    if picked is None:
        return None
    region, row, visual = picked
    source = _template("visual_grounding", rng).format(caption=region.caption)
    target, box = _vis_token(visual, row), {"box": tuple(region.box)}
    return TaskOutput("visual_grounding", instance.instance_id, source, target, visual, (row,), references=box)


def dense_captioning(
    instance: Instance, rng: np.random.Generator, index: int = 0, config: TaskConfig = TaskConfig()
) -> TaskOutput | None:
    """The visual token of a random matched region -> its caption; None if no region matches."""
    picked = _pick_region(instance, rng, config)
    if picked is None:
        return None
    region, row, visual = picked
    source = _template("dense_captioning", rng).format(region=_vis_token(visual, row))
    return TaskOutput("dense_captioning", instance.instance_id, source, region.caption, visual, (row,))


def _some_attributes(attributes: Sequence[str], rng: np.random.Generator) -> list[str]:
    """Up to two attributes, drawn without replacement in random order."""
    if not attributes:
        return []
    chosen = rng.choice(len(attributes), size=min(2, len(attributes)), replace=False)
    return [attributes[int(k)] for k in chosen]


def relation_detection(
    instance: Instance, rng: np.random.Generator, index: int = 0, config: TaskConfig = TaskConfig()
) -> TaskOutput | None:
    """Visual tokens of a random relation's subject and object -> "attrs subject predicate attrs object"."""
    visual = _visual(instance)
    boxes = np.array([obj.box for obj in instance.objects]).reshape(-1, 4)
    rows, ok = match_boxes(boxes, visual.object_coordinates, config.match_threshold)
    candidates = [rel for rel in instance.relations if ok[rel.subject] and ok[rel.object]]
    if not candidates:
        return None
    relation = candidates[int(rng.integers(len(candidates)))]
    subject, obj = instance.objects[relation.subject], instance.objects[relation.object]
    subject_row, object_row = int(rows[relation.subject]), int(rows[relation.object])
    source = _template("relation_detection", rng).format(
        subject=_vis_token(visual, subject_row), object=_vis_token(visual, object_row)
    )
    words = [
        *_some_attributes(subject.attributes, rng),
        subject.name,
        relation.predicate,
        *_some_attributes(obj.attributes, rng),
        obj.name,
    ]
    target = " ".join(w.strip() for w in words if w.strip())
    return TaskOutput("relation_detection", instance.instance_id, source, target, visual, (subject_row, object_row))


TASK_FUNCTIONS = {
    "mlm": mlm,
    "itm": itm,
    "captioning": captioning,
    "dense_captioning": dense_captioning,
    "visual_grounding": visual_grounding,
    "vqa": vqa,
    "relation_detection": relation_detection,
}


def make_task_output(
    task: str,
    instance: Instance,
    rng: np.random.Generator,
    index: int = 0,
    *,
    config: TaskConfig = TaskConfig(),
    negatives: Sequence[Instance] = (),
) -> TaskOutput | None:
    """Run pretraining task `task` on item `index` (see `task_items`) of `instance`.

    Returns None when the item has nothing usable (no region matches a detected box, a text
    under two characters). `negatives`, the instances ITM draws mismatched captions from, may be
    any lazy sequence (e.g. a random-access dataset mapped through `record_to_instance`).
    """
    if task not in TASK_FUNCTIONS:
        raise ValueError(f"unknown pretraining task {task!r}; expected one of {PRETRAINING_TASKS}")
    if instance.media_type != "image":
        raise ValueError(f"{task} needs an image instance; {instance.instance_id!r} is a {instance.media_type}")
    if task == "itm":
        return itm(instance, rng, index, config, negatives)
    return TASK_FUNCTIONS[task](instance, rng, index, config)


# ----------------------------------------------------------------------------- tokenization


class TextEncoder(Protocol):
    """The part of `emma_jax.data.tokenizer.Tokenizer` that encoding needs."""

    def encode(self, text: str, *, add_special_tokens: bool = True, max_length: int | None = None) -> list[int]: ...


@dataclasses.dataclass(frozen=True)
class LengthLimits:
    """Token caps of the source text and the target (each including `<s>` and `</s>`)."""

    max_text_tokens: int = 512
    max_target_tokens: int = 512


def encode_task_output(
    output: TaskOutput, tokenizer: TextEncoder, limits: LengthLimits = LengthLimits()
) -> EncodedExample:
    """Tokenize `<s> source </s>` and `<s> target </s>` (truncated to `limits`) into an `EncodedExample`.

    Raises if truncation would drop a visual token that the example refers to.
    """
    source = np.asarray(tokenizer.encode(output.source_text, max_length=limits.max_text_tokens), np.int32)
    target = np.asarray(tokenizer.encode(output.target_text, max_length=limits.max_target_tokens), np.int32)
    referenced = {int(output.visual.visual_token_ids[row]) for row in output.referenced_objects}
    kept = set(source.tolist()) | set(target.tolist())
    if not referenced <= kept:
        raise ValueError(
            f"{output.task} example of instance {output.instance_id!r}: truncation to {limits} drops "
            f"referenced visual tokens {sorted(referenced - kept)}"
        )
    return EncodedExample(
        **output.visual.arrays(),
        language_token_ids=source,
        target_token_ids=target,
        task=output.task,
        references=output.references,
    )
