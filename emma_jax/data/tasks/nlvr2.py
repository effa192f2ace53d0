"""NLVR2 as the original fine-tunes it (`datamodules/nlvr2_dataset.py`): two images, one statement.

The two images are two frames (`<frame_token_1>` left, `<frame_token_2>` right, 36 regions each
in the released features); the input text is the statement, `<s> {sentence} </s>` (the original's
default, `use_task_prefix=False`; with it, an ITM prompt is drawn); the target is the label as
the annotation spells it, trailing whitespace stripped (`True` / `False`). Accuracy compares the
lowercased prediction with the label; consistency counts a statement right only when all its
image pairs are (`metrics.nlvr2_scores`).

`generated_instances` makes a learnable stand-in for tests and demos: frames of coloured objects
(`emma_jax.data.synthetic`) and statements whose truth follows from them, labelled `true` / `false`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from emma_jax.data import synthetic
from emma_jax.data.batch import EncodedExample
from emma_jax.data.instances import Frame
from emma_jax.data.tasks.pretraining import TEMPLATES, LengthLimits, TextEncoder
from emma_jax.data.tasks.regions import visual_inputs

TASK = "nlvr2"
# The generated stand-in's labels, spelled as ITM's targets (so pretraining's ITM carries over);
# the real annotations spell them `True` / `False`, which metrics compare without case.
LABELS = ("true", "false")


@dataclasses.dataclass(frozen=True)
class Nlvr2Instance:
    """One NLVR2 example: its identifier (`split-set-pair-sentence`), statement, label, and the
    left and right images' frames."""

    identifier: str
    sentence: str
    label: str
    frames: tuple[Frame, Frame]

    @property
    def feature_id(self) -> str:
        return feature_id(self.identifier)


def feature_id(identifier: str) -> str:
    """`split-set-pair` of `split-set-pair-sentence`: the image pair, named by its feature file `{feature_id}.pt`."""
    return identifier.rsplit("-", 1)[0]


def source_text(instance: Nlvr2Instance, rng: np.random.Generator | None = None, *, task_prefix: bool = False) -> str:
    """The statement, or with `task_prefix` an ITM prompt around it (drawn with `rng`, else the first)."""
    if not task_prefix:
        return instance.sentence
    templates = TEMPLATES["itm"]
    template = templates[int(rng.integers(len(templates)))] if rng is not None else templates[0]
    return template.format(statement=instance.sentence)


def nlvr2_example(
    instance: Nlvr2Instance,
    tokenizer: TextEncoder,
    limits: LengthLimits,
    rng: np.random.Generator | None = None,
    *,
    task_prefix: bool = False,
) -> EncodedExample:
    """The encoded example; its references carry the label and the statement (for consistency)."""
    source = tokenizer.encode(source_text(instance, rng, task_prefix=task_prefix), max_length=limits.max_text_tokens)
    target = tokenizer.encode(instance.label.rstrip(), max_length=limits.max_target_tokens)
    return EncodedExample(
        **visual_inputs(instance.frames, item=f"NLVR2 example {instance.identifier!r}").arrays(),
        language_token_ids=np.asarray(source, np.int32),
        target_token_ids=np.asarray(target, np.int32),
        task=TASK,
        references={"label": instance.label.rstrip(), "sentence": instance.sentence},
    )


def _statement(rng: np.random.Generator, frames: list[tuple[list[str], list[str]]]) -> tuple[str, bool]:
    """A statement about two frames' (nouns, colours) and whether it holds: about an object that is
    there with probability 1/2, else about any noun and colour."""
    present = [(n, c) for nouns, colours in frames for n, c in zip(nouns, colours)]
    if rng.random() < 0.5:
        noun, colour = present[int(rng.integers(len(present)))]
    else:
        noun, colour = synthetic.NOUNS[int(rng.integers(len(synthetic.NOUNS)))], synthetic.COLOURS[int(rng.integers(len(synthetic.COLOURS)))]
    kind = int(rng.integers(3))
    if kind == 0:
        return f"both images contain a {noun}", all(noun in nouns for nouns, _ in frames)
    if kind == 1:
        side = int(rng.integers(2))
        return f"the {('left', 'right')[side]} image contains a {noun}", noun in frames[side][0]
    return f"there is a {colour} {noun} in one of the images", (noun, colour) in present


def generated_instances(num_instances: int, *, seed: int = 0, max_regions: int = 6, split: str = "generated") -> list[Nlvr2Instance]:
    """The first `num_instances` examples of image pairs of 2..`max_regions` generated objects each,
    two statements per pair (NLVR2 also states several things of one pair; a statement such as
    "both images contain a dog" recurs across pairs, so consistency has groups to count)."""
    out: list[Nlvr2Instance] = []
    for pair in range(-(-num_instances // 2)):
        rng = np.random.default_rng([seed, pair])
        drawn = [synthetic.synthetic_frame(rng, int(rng.integers(2, max_regions + 1))) for _ in range(2)]
        frames, objects = (drawn[0][0], drawn[1][0]), [(nouns, colours) for _, nouns, colours in drawn]
        for k in range(2):
            sentence, holds = _statement(rng, objects)
            out.append(Nlvr2Instance(f"{split}-{seed}-{pair}-{k}", sentence, LABELS[0] if holds else LABELS[1], frames))
    return out[:num_instances]
