"""Generation-based evaluation: decode batches, score every task, write the results to a workdir.

`decode_batches` runs `decoding.generate` over batches of the batch contract and keeps, per real
row, what the metrics need; `score` applies each task's metric from `metrics`; `write_report`
puts per-task metrics in JSON and TensorBoard and a readable sample of predictions beside their
inputs (`write_report_files`, which the training loop's evaluator also calls).

References beyond the batch's `labels` come in as one mapping per row (`EvalBatches.references`,
made by the tasks): {"answers": [...]} (a VQA question's human answers, usually
ten), {"captions": [...], "image": id} (all captions of an image, scored once per image),
{"box": (x1, y1, x2, y2)} (a grounded region's annotated box), {"label": ..., "sentence": ...}
(NLVR2: consistency groups by statement). Without them the decoded label is
the one reference, and a grounding target is the box of the object its `<vis_token_n>` names.
"""

from __future__ import annotations

import dataclasses
import html
import json
import logging
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from emma_jax import files, vocabulary
from emma_jax.data.batch import FILLER_TASK_ID, TASK_NAMES, BatchShape, EncodedExample, collate
from emma_jax.evaluation import decoding, metrics
from emma_jax.model import Emma

logger = logging.getLogger(__name__)
TextDecoder = Callable[[Sequence[int]], str]


def ids_to_text(ids: Sequence[int]) -> str:
    """A tokenizer-free rendering: special tokens by name, other ids as `#id`."""
    names = vocabulary.SPECIAL_TOKENS
    return " ".join(names[t] if 0 <= t < len(names) else f"#{t}" for t in map(int, ids))


def tokenizer_text_decoder(tokenizer) -> TextDecoder:
    """Ids -> text with special tokens kept; ids the tokenizer lacks (a small tokenizer beside
    the full vocabulary of a preset) read as <unk>."""
    known = lambda i: i if i < tokenizer.vocab_size else vocabulary.UNK_ID  # noqa: E731
    return lambda ids: tokenizer.decode([known(int(i)) for i in ids], skip_special_tokens=False)


@dataclasses.dataclass(frozen=True)
class DecodedExample:
    """One evaluated row: ids and text of prediction and target, its input text and references."""

    task: str
    predicted_ids: tuple[int, ...]  # the generated row, start token first
    target_ids: tuple[int, ...]  # the labels row
    prediction: str  # decoded content tokens
    target: str
    input_text: str
    references: Mapping[str, Any]
    predicted_box: tuple[float, ...] | None = None  # grounding tasks only
    target_box: tuple[float, ...] | None = None
    frame_boxes: tuple[tuple[float, ...], ...] = ()  # grounding: the region boxes of the frame it names


def _box(value) -> tuple[float, ...] | None:
    return None if value is None else tuple(float(v) for v in value)


def _frame_boxes(batch: Mapping[str, np.ndarray], i: int, tokens: Sequence[int]) -> tuple[tuple[float, ...], ...]:
    """The real region boxes of the frame a grounding answer points into (the first frame when
    it names none)."""
    frame_tokens = batch["object_frame_tokens"][i]
    frames = set(frame_tokens.tolist()) - {vocabulary.PAD_ID}
    named = [t for t in tokens if t in frames]
    frame = named[0] if named else frame_tokens[0]
    real = (frame_tokens == frame) & (batch["visual_token_ids"][i] != vocabulary.PAD_ID)
    return tuple(_box(box) for box in np.asarray(batch["object_coordinates"][i])[real])


def _row_example(batch: Mapping[str, np.ndarray], i: int, tokens: np.ndarray, decode_text: TextDecoder,
                 references: Mapping[str, Any]) -> DecodedExample:
    task = TASK_NAMES[int(batch["task_id"][i])]
    predicted, target = tuple(int(t) for t in tokens[i]), tuple(int(t) for t in batch["labels"][i])
    text = batch["language_token_ids"][i][batch["language_token_ids"][i] != vocabulary.PAD_ID]
    boxes = {}
    if task == "visual_grounding":
        objects = (batch["visual_token_ids"][i], batch["object_frame_tokens"][i], batch["object_coordinates"][i])
        boxes["predicted_box"] = _box(metrics.predicted_box(predicted, *objects))
        boxes["target_box"] = _box(references.get("box", metrics.predicted_box(target, *objects)))
        boxes["frame_boxes"] = _frame_boxes(batch, i, predicted if boxes["predicted_box"] else target)
    return DecodedExample(
        task=task,
        predicted_ids=predicted,
        target_ids=target,
        prediction=decode_text(metrics.content_tokens(predicted)),
        target=decode_text(metrics.content_tokens(target)),
        input_text=decode_text(text.tolist()),
        references=dict(references),
        **boxes,
    )


def batches_from_examples(examples: Sequence[EncodedExample], shape: BatchShape) -> list[dict[str, np.ndarray]]:
    """Each example exactly once, in order; the last batch is topped up with filler rows."""
    size = shape.batch_size
    return [collate(examples[k : k + size], shape) for k in range(0, len(examples), size)]


def decode_batches(
    model: Emma,
    params: Any,
    batches: Iterable[Mapping[str, np.ndarray]],
    config: decoding.DecodingConfig,
    *,
    decode_text: TextDecoder = ids_to_text,
    references: Iterable[Sequence[Mapping[str, Any]]] | None = None,
    weight_format: str = "float",
) -> list[DecodedExample]:
    """Decode every batch and collect its real rows (filler rows, task_id -1, are skipped), with
    `decoding.prepare`'s pair in `weight_format`."""
    model, params = decoding.prepare(model, params, weight_format=weight_format)
    examples = []
    batches = list(batches)
    per_batch = list(references) if references is not None else [None] * len(batches)
    if len(per_batch) != len(batches):
        raise ValueError(f"{len(per_batch)} reference lists for {len(batches)} batches")
    for batch, refs in zip(batches, per_batch):
        tokens = np.asarray(decoding.generate(model, params, batch, config).tokens)
        examples += decoded_rows(batch, tokens, decode_text, refs)
    return examples


def decoded_rows(batch: Mapping[str, np.ndarray], tokens: np.ndarray, decode_text: TextDecoder = ids_to_text,
                 references: Sequence[Mapping[str, Any]] | None = None) -> list[DecodedExample]:
    """The real rows of one batch (filler rows, task_id -1, are skipped) with their generated `tokens`."""
    real = np.flatnonzero(np.asarray(batch["task_id"]) != FILLER_TASK_ID)
    return [_row_example(batch, int(i), tokens, decode_text, references[i] if references else {}) for i in real]


def task_scores(task: str, examples: Sequence[DecodedExample]) -> dict[str, float]:
    """The metrics of one task over its examples (raises `EmptyEvaluationError` on none)."""
    predictions = [e.prediction for e in examples]
    if task == "vqa":
        answers = [e.references.get("answers", [e.target]) for e in examples]
        return {"accuracy": metrics.vqa_accuracy(predictions, answers)}
    if task == "captioning":
        # Scored once per image against all its captions, as the COCO evaluation does (a
        # validation split has one row per caption).
        first_per_image: dict[Any, DecodedExample] = {}
        for k, e in enumerate(examples):
            first_per_image.setdefault(e.references.get("image", k), e)
        per_image = list(first_per_image.values())
        return metrics.captioning_scores([e.prediction for e in per_image], [e.references.get("captions", [e.target]) for e in per_image])
    if task == "dense_captioning":
        return metrics.captioning_scores(predictions, [[e.target] for e in examples])
    if task == "itm":
        return {"accuracy": metrics.accuracy(predictions, [e.target for e in examples])}
    if task == "nlvr2":
        labels = [e.references.get("label", e.target) for e in examples]
        return metrics.nlvr2_scores(predictions, labels, [e.references.get("sentence", e.input_text) for e in examples])
    if task == "visual_grounding":
        # A row whose target names no object cannot be matched: it counts as a miss.
        predicted = [None if None in (e.predicted_box, e.target_box) else np.asarray(e.predicted_box) for e in examples]
        targets = [np.zeros(4) if e.target_box is None else np.asarray(e.target_box) for e in examples]
        return {"accuracy_iou_0.5": metrics.grounding_accuracy(predicted, targets)}
    predicted_ids, target_ids = [e.predicted_ids for e in examples], [e.target_ids for e in examples]
    if task == "contextual_routing":
        return metrics.contextual_routing_scores(predicted_ids, target_ids)
    return {"exact_match": metrics.exact_match(predicted_ids, target_ids)}


@dataclasses.dataclass
class EvalReport:
    """Per-task metrics and counts of one evaluation, and a readable sample of its rows."""

    split: str
    step: int | None
    metrics: dict[str, dict[str, float]]
    counts: dict[str, int]
    samples: list[DecodedExample]

    @property
    def num_examples(self) -> int:
        return sum(self.counts.values())

    def scalars(self, prefix: str = "eval") -> dict[str, float]:
        """Flat {prefix/split/task/metric: value}, plus the example count."""
        out = {f"{prefix}/{self.split}/num_examples": float(self.num_examples)}
        for task, values in self.metrics.items():
            out.update({f"{prefix}/{self.split}/{task}/{name}": value for name, value in values.items()})
        return out

    def to_json(self) -> dict[str, Any]:
        out = {"split": self.split, "step": self.step, "num_examples": self.num_examples,
               "counts": self.counts, "metrics": self.metrics}
        if not self.num_examples:
            out["note"] = f"split {self.split!r} has no examples; nothing was scored"
        return out


def score(examples: Sequence[DecodedExample], *, split: str = "validation", step: int | None = None,
          samples_per_task: int = 5) -> EvalReport:
    """Group by task and score; an empty split gives a report that says so (no metrics)."""
    by_task: dict[str, list[DecodedExample]] = {}
    for e in examples:
        by_task.setdefault(e.task, []).append(e)
    if not by_task:
        logger.warning("evaluation split %r has no examples; nothing was scored", split)
    scores = {task: task_scores(task, rows) for task, rows in sorted(by_task.items())}
    samples = [e for _, rows in sorted(by_task.items()) for e in rows[:samples_per_task]]
    return EvalReport(split, step, scores, {t: len(r) for t, r in sorted(by_task.items())}, samples)


def evaluate(
    model: Emma,
    params: Any,
    batches: Iterable[Mapping[str, np.ndarray]],
    config: decoding.DecodingConfig,
    *,
    split: str = "validation",
    step: int | None = None,
    decode_text: TextDecoder = ids_to_text,
    references: Iterable[Sequence[Mapping[str, Any]]] | None = None,
    samples_per_task: int = 5,
    weight_format: str = "float",
) -> EvalReport:
    """`decode_batches`, then `score`."""
    examples = decode_batches(model, params, batches, config, decode_text=decode_text, references=references, weight_format=weight_format)
    return score(examples, split=split, step=step, samples_per_task=samples_per_task)


def _sample_text(e: DecodedExample) -> str:
    lines = [f"[{e.task}]", f"  input:      {e.input_text}", f"  target:     {e.target}", f"  prediction: {e.prediction}"]
    if e.task == "visual_grounding":
        lines.append(f"  boxes:      predicted {e.predicted_box}, target {e.target_box}")
    lines += [f"  {k}: {v}" for k, v in e.references.items()]
    return "\n".join(lines)


def metrics_table(report: EvalReport) -> str:
    """The report as a console table: one row per task, its example count and metrics."""
    if not report.metrics:
        return f"{report.split}: no examples"
    width = max(len("task"), *(len(t) for t in report.metrics))
    lines = [f"{'task':<{width}}  {'examples':>8}  metrics"]
    for task, values in report.metrics.items():
        shown = "  ".join(f"{name} {value:.3f}" for name, value in values.items())
        count = report.counts.get(task, "")  # a DTC report also scores each task per mission type
        lines.append(f"{task:<{width}}  {count:>8}  {shown}")
    return "\n".join(lines)


def _svg_boxes(e: DecodedExample, size: int = 160) -> str:
    """A frame's region boxes (grey), the target box (green) and the predicted one (red, dashed)."""
    def rect(box, colour, extra=""):
        x1, y1, x2, y2 = (float(v) * size for v in box)
        return (f'<rect x="{x1:.1f}" y="{y1:.1f}" width="{x2 - x1:.1f}" height="{y2 - y1:.1f}" fill="none" '
                f'stroke="{colour}" stroke-width="2" {extra}/>')

    shapes = [rect(b, "#bbb") for b in e.frame_boxes]
    if e.target_box is not None:
        shapes.append(rect(e.target_box, "#2a2"))
    if e.predicted_box is not None:
        shapes.append(rect(e.predicted_box, "#d22", 'stroke-dasharray="5,3"'))
    return (f'<svg width="{size}" height="{size}" style="background:#f6f6f6">{"".join(shapes)}</svg>')


def samples_html(report: EvalReport) -> str:
    """The samples as an HTML page; grounding rows draw their boxes (green target, red prediction)."""
    rows = []
    for e in report.samples:
        match = "" if e.task == "visual_grounding" else ("&#10003;" if e.prediction == e.target else "")
        picture = _svg_boxes(e) if e.task == "visual_grounding" else ""
        rows.append(f"<tr><td>{html.escape(e.task)}</td><td>{html.escape(e.input_text)}</td>"
                    f"<td>{html.escape(e.target)}</td><td>{html.escape(e.prediction)} {match}</td><td>{picture}</td></tr>")
    table = "\n".join(rows) or "<tr><td colspan=5>(no examples)</td></tr>"
    return (f"<!doctype html><meta charset=utf-8><title>{report.split} step {report.step}</title>"
            "<style>body{font-family:sans-serif}td{padding:4px 8px;vertical-align:top;border-bottom:1px solid #ddd}</style>"
            f"<h2>{html.escape(report.split)}, step {report.step}</h2><pre>{html.escape(metrics_table(report))}</pre>"
            "<table><tr><th>task</th><th>input</th><th>target</th><th>prediction</th><th>boxes</th></tr>"
            f"{table}</table>")


def write_report_files(report: EvalReport, workdir: files.PathLike) -> dict[str, str]:
    """Write `eval/<split>_step<N>.json` (metrics), `..._samples.txt` and `..._samples.html`."""
    directory = files.as_path(workdir) / "eval"
    directory.mkdir(parents=True, exist_ok=True)
    stem = f"{report.split}_step{report.step if report.step is not None else 'final'}"
    paths = {"metrics": directory / f"{stem}.json", "samples": directory / f"{stem}_samples.txt",
             "samples_html": directory / f"{stem}_samples.html"}
    files.write_atomically(paths["metrics"], json.dumps(report.to_json(), indent=1))
    samples = "\n\n".join(_sample_text(e) for e in report.samples) or "(no examples)"
    files.write_atomically(paths["samples"], samples + "\n")
    files.write_atomically(paths["samples_html"], samples_html(report))
    return {k: str(v) for k, v in paths.items()}


def write_report(report: EvalReport, workdir: files.PathLike, *, summary_writer=None) -> dict[str, str]:
    """`write_report_files`, and the scalars to TensorBoard; returns the paths.

    `summary_writer` is a tensorboardX SummaryWriter to reuse; by default one is opened on
    `<workdir>/tensorboard` for this call.
    """
    paths = write_report_files(report, workdir)
    writer = summary_writer or files.tensorboard_writer(files.as_path(workdir) / "tensorboard", filename_suffix=".eval")
    for name, value in report.scalars().items():
        writer.add_scalar(name, value, report.step or 0)
    writer.flush()
    if summary_writer is None:
        writer.close()
    return paths
