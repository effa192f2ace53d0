"""Offline evaluation of the DTC tasks: CR accuracy and macro F1, AE exact match, VG accuracy.

Predictions and targets are decoded strings (special tokens kept). `evaluate` scores a list of
`DownstreamPrediction`s per task, overall and per mission type (the paper's tables); `predict`
produces them from a model with `emma_jax.evaluation.decoding.generate`. AE examples follow the
training formulation: the decoder is prompted with the gold past actions and the prediction is
the next action, so an instruction counts as correct when all of its actions are.
"""

from __future__ import annotations

import collections
import dataclasses
import re
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from emma_jax import vocabulary
from emma_jax.data.tasks.downstream import ACTION_TASK, GROUNDING_TASK, ROUTING_TASK, DownstreamExample
from emma_jax.evaluation import metrics
from emma_jax.evaluation.evaluate import DecodedExample, EvalReport

_SPECIAL_STRINGS = ("<s>", "</s>", "<pad>")
_ACTION_RE = re.compile(
    r"^(?P<action>\S+)(?: (?P<object>[^<]+?))?"
    r"(?: <frame_token_(?P<frame>\d+)>)?(?: <vis_token_(?P<vis>\d+)>)?(?P<stop> <stop>)?\.$"
)
_ROUTE_RE = re.compile(r"^(<act>|<search>)(<one_match>|<no_match>|<too_many_matches>|<missing_inventory>)?")


@dataclasses.dataclass(frozen=True)
class ParsedAction:
    """One decoded action: `pickup apple <frame_token_2> <vis_token_5>.` -> ("pickup", "apple", 2, 5)."""

    action: str
    object: str | None
    frame_index: int | None  # k of <frame_token_k> (1-based, as the tokens)
    visual_token_index: int | None  # n of <vis_token_n> (1-based, within the frame)
    stop: bool = False


@dataclasses.dataclass(frozen=True)
class DownstreamPrediction:
    """One decoded output and its target; AE ids `instruction#k` group the actions of an instruction."""

    task: str
    instance_id: str
    predicted: str
    target: str
    mission_type: str | None = None


# --- strings ------------------------------------------------------------------------------

def clean(text: str) -> str:
    """Drop `<s>`, `</s>`, `<pad>` and surrounding blanks from a decoded string."""
    for special in _SPECIAL_STRINGS:
        text = text.replace(special, "")
    return text.strip()


def split_actions(text: str) -> list[str]:
    """The actions of a target or prediction: each ends in `.`, joined by single spaces."""
    return [a for a in re.split(r"(?<=\.)\s+", clean(text)) if a]


def parse_action(text: str) -> ParsedAction | None:
    """Parse one action string; None when it is not in the target format."""
    found = _ACTION_RE.match(clean(text))
    if found is None:
        return None
    return ParsedAction(
        action=found["action"],
        object=found["object"] or None,
        frame_index=_optional_int(found["frame"]),
        visual_token_index=_optional_int(found["vis"]),
        stop=bool(found["stop"]),
    )


def _optional_int(text: str | None) -> int | None:
    return int(text) if text else None


def routing_decision(text: str) -> tuple[str | None, str]:
    """(`<act>`/`<search>` or None, match class or `metrics.CR_OTHER`) of a CR output."""
    found = _ROUTE_RE.match(clean(text))
    if found is None:
        return None, metrics.CR_OTHER
    return found[1], found[2] or metrics.CR_OTHER


def instruction_id(instance_id: str) -> str:
    """The instruction an AE example belongs to (`x#k` -> `x`)."""
    return instance_id.split("#", 1)[0]


# --- scores -------------------------------------------------------------------------------

def routing_scores(predictions: Sequence[DownstreamPrediction]) -> dict[str, float]:
    """Exact match of the whole CR output, macro F1 of its match class, route (act/search) accuracy."""
    predicted, target = [clean(p.predicted) for p in predictions], [clean(p.target) for p in predictions]
    return {
        "accuracy": metrics.mean([p == t for p, t in zip(predicted, target)], name="cr_accuracy"),
        "macro_f1": metrics.macro_f1([routing_decision(p)[1] for p in predicted], [routing_decision(t)[1] for t in target]),
        "route_accuracy": metrics.mean(
            [routing_decision(p)[0] == routing_decision(t)[0] for p, t in zip(predicted, target)], name="cr_route"
        ),
        "count": float(len(predictions)),
    }


def _next_action_correct(p: DownstreamPrediction) -> bool:
    predicted, target = split_actions(p.predicted), split_actions(p.target)
    return bool(predicted) and bool(target) and predicted[0] == target[-1]


def action_scores(predictions: Sequence[DownstreamPrediction]) -> dict[str, float]:
    """Exact match per action (the predicted next action equals the target's last) and per instruction."""
    correct = [_next_action_correct(p) for p in predictions]
    by_instruction: dict[str, list[bool]] = collections.defaultdict(list)
    for p, c in zip(predictions, correct):
        by_instruction[instruction_id(p.instance_id)].append(c)
    return {
        "action_exact_match": metrics.mean(correct, name="ae_action_exact_match"),
        "instruction_exact_match": metrics.mean([all(v) for v in by_instruction.values()], name="ae_instruction"),
        "count": float(len(predictions)),
        "instructions": float(len(by_instruction)),
    }


def grounding_scores(predictions: Sequence[DownstreamPrediction]) -> dict[str, float]:
    """Accuracy: the predicted frame/visual token (or `no X`) equals the target."""
    return {
        "accuracy": metrics.mean([clean(p.predicted) == clean(p.target) for p in predictions], name="vg_accuracy"),
        "count": float(len(predictions)),
    }


TASK_SCORES: Mapping[str, Callable[[Sequence[DownstreamPrediction]], dict[str, float]]] = {
    ROUTING_TASK: routing_scores,
    ACTION_TASK: action_scores,
    GROUNDING_TASK: grounding_scores,
}


def _scores_by_task(predictions: Sequence[DownstreamPrediction]) -> dict[str, dict[str, float]]:
    by_task: dict[str, list[DownstreamPrediction]] = collections.defaultdict(list)
    for p in predictions:
        if p.task not in TASK_SCORES:
            raise ValueError(f"prediction {p.instance_id}: unknown task {p.task!r}; expected one of {sorted(TASK_SCORES)}")
        by_task[p.task].append(p)
    return {task: TASK_SCORES[task](items) for task, items in sorted(by_task.items())}


def evaluate(predictions: Sequence[DownstreamPrediction]) -> dict[str, Any]:
    """Scores per task, and per mission type under `by_mission_type` when mission types are known."""
    if not predictions:
        raise metrics.EmptyEvaluationError("downstream evaluation: no predictions")
    results: dict[str, Any] = _scores_by_task(predictions)
    by_mission: dict[str, list[DownstreamPrediction]] = collections.defaultdict(list)
    for p in predictions:
        if p.mission_type is not None:
            by_mission[p.mission_type].append(p)
    if by_mission:
        results["by_mission_type"] = {m: _scores_by_task(items) for m, items in sorted(by_mission.items())}
    return results


# --- model -> predictions -----------------------------------------------------------------

GenerateFn = Callable[[Mapping[str, np.ndarray], np.ndarray | None, np.ndarray | None], np.ndarray]


def action_prompt(example: DownstreamExample) -> np.ndarray:
    """Decoder prefix of an AE example: the start token and the target up to its last action."""
    return np.concatenate([[vocabulary.EOS_ID], example.encoded.target_token_ids[: example.label_start]]).astype(np.int32)


def predict(
    examples: Sequence[DownstreamExample],
    batches: Callable[[Sequence[DownstreamExample]], Mapping[str, np.ndarray]],
    generate_fn: GenerateFn,
    decode: Callable[[Sequence[int]], str],
    *,
    routing_allowed: np.ndarray | None = None,
    batch_size: int = 8,
) -> list[DownstreamPrediction]:
    """Decode every example; each chunk of one task shares a decoder prefix length.

    `batches(chunk)` collates a chunk into one fixed-shape batch; `generate_fn(batch, prefix,
    allowed)` returns (B, max_length) token ids (decoding.generate's `tokens`); `decode` turns a
    row into text with special tokens kept. CR chunks get `routing_allowed` as first tokens.
    """
    groups: dict[tuple[str, int], list[DownstreamExample]] = collections.defaultdict(list)
    for ex in examples:
        groups[(ex.encoded.task, ex.label_start if ex.encoded.task == ACTION_TASK else 0)].append(ex)
    predictions = []
    for (task, _), items in sorted(groups.items()):
        for start in range(0, len(items), batch_size):
            chunk = items[start : start + batch_size]
            prompts = np.stack([action_prompt(e) for e in chunk]) if task == ACTION_TASK else None
            if prompts is not None:
                prompts = np.concatenate([prompts, np.repeat(prompts[:1], batch_size - len(chunk), axis=0)])
            tokens = np.asarray(generate_fn(batches(chunk), prompts, routing_allowed if task == ROUTING_TASK else None))
            prefix = 0 if prompts is None else prompts.shape[1]
            predictions += [
                DownstreamPrediction(task, e.instance_id, decode(row[prefix:].tolist()), e.target_text, e.mission_type)
                for e, row in zip(chunk, tokens)
            ]
    return predictions


def eval_report(
    predictions: Sequence[DownstreamPrediction],
    examples: Sequence[DownstreamExample],
    *,
    split: str,
    step: int | None,
    samples_per_task: int = 5,
) -> EvalReport:
    """The eval launcher's report: scores per task and per `task/mission type`, counts, and the
    first predictions of each task beside their inputs. No predictions: a report that says so."""
    if not predictions:
        return EvalReport(split, step, {}, {}, [])
    results = evaluate(predictions)
    scores = {task: values for task, values in results.items() if task != "by_mission_type"}
    for mission, per_task in results.get("by_mission_type", {}).items():
        scores.update({f"{task}/{mission}": values for task, values in per_task.items()})
    sources = {(e.encoded.task, e.instance_id): e.source_text for e in examples}
    shown: collections.Counter[str] = collections.Counter()
    samples = []
    for p in predictions:
        if shown[p.task] < samples_per_task:
            shown[p.task] += 1
            samples.append(DecodedExample(p.task, (), (), clean(p.predicted), p.target, sources[(p.task, p.instance_id)],
                                          {"instance": p.instance_id, "mission_type": p.mission_type}))  # fmt: skip
    return EvalReport(split, step, scores, dict(collections.Counter(p.task for p in predictions)), samples)


__all__ = [
    "DownstreamPrediction",
    "ParsedAction",
    "TASK_SCORES",
    "action_prompt",
    "action_scores",
    "clean",
    "eval_report",
    "evaluate",
    "grounding_scores",
    "instruction_id",
    "parse_action",
    "predict",
    "routing_decision",
    "routing_scores",
    "split_actions",
]
