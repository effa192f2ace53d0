"""Task metrics for EMMA's pretraining and downstream evaluations: small pure functions.

Each corpus-level function takes per-example predictions and references (Python lists or
numpy arrays) and returns a float, or a dict of floats; none of them looks at a model.
A corpus with no examples raises `EmptyEvaluationError` instead of dividing by zero, so the
evaluation loop can report the split as empty.

Token-id helpers treat a generated row as `[decoder_start, <s>, w1 … wk, </s>, pad …]` and a
label row as `[<s>, w1 … wk, </s>, -100 …]`; `content_tokens` reduces both to `w1 … wk`.
"""

from __future__ import annotations

import itertools
import re
from typing import Hashable, Iterable, Sequence

import numpy as np
from pycocoevalcap.bleu.bleu import Bleu
from pycocoevalcap.cider.cider import Cider

from emma_jax import vocabulary
from emma_jax.evaluation.ptb_tokenizer import coco_caption_tokens

IGNORE_LABEL = -100


class EmptyEvaluationError(ValueError):
    """A metric was asked for over zero examples."""


def _check_lengths(name: str, predictions: Sequence, references: Sequence) -> None:
    if len(predictions) != len(references):
        raise ValueError(f"{name}: {len(predictions)} predictions but {len(references)} references")
    if not len(predictions):
        raise EmptyEvaluationError(f"{name}: no examples to evaluate")


def mean(scores: Sequence[float], *, name: str) -> float:
    """Mean of per-example scores; an empty list is an `EmptyEvaluationError` naming the metric."""
    if not len(scores):
        raise EmptyEvaluationError(f"{name}: no examples to evaluate")
    return float(np.mean(np.asarray(scores, np.float64)))


# --- token ids ---------------------------------------------------------------------------

def content_tokens(token_ids: Iterable[int]) -> tuple[int, ...]:
    """The tokens between the leading start/`<s>` tokens and the first `</s>`, pads dropped.

    Works for generated rows (`2, 0, …, 2, 1, 1`) and label rows (`0, …, 2, -100, …`).
    """
    ids = [int(t) for t in token_ids]
    start = 0
    while start < len(ids) and ids[start] in (vocabulary.EOS_ID, vocabulary.BOS_ID):
        start += 1
    body = ids[start:]
    if vocabulary.EOS_ID in body:
        body = body[: body.index(vocabulary.EOS_ID)]
    return tuple(t for t in body if t not in (vocabulary.PAD_ID, IGNORE_LABEL))


def exact_match(predicted_ids: Sequence[Sequence[int]], target_ids: Sequence[Sequence[int]]) -> float:
    """Share of rows whose generated content tokens equal the target's (action prediction)."""
    _check_lengths("exact_match", predicted_ids, target_ids)
    return mean(
        [content_tokens(p) == content_tokens(t) for p, t in zip(predicted_ids, target_ids)],
        name="exact_match",
    )


def teacher_forced_exact_match(predicted_ids: np.ndarray, labels: np.ndarray) -> float:
    """Share of rows whose argmax tokens (B, T) equal `labels` (B, T) wherever labels are set.

    This is the original's action metric on teacher-forced logits; rows with no labels
    (filler rows) are not counted.
    """
    predicted_ids, labels = np.asarray(predicted_ids), np.asarray(labels)
    if predicted_ids.shape != labels.shape:
        raise ValueError(f"teacher_forced_exact_match: shapes {predicted_ids.shape} and {labels.shape} differ")
    valid = labels != IGNORE_LABEL
    rows = valid.any(axis=-1)
    correct = ((predicted_ids == labels) | ~valid).all(axis=-1)
    return mean(correct[rows], name="teacher_forced_exact_match")


# --- classification (ITM, NLVR2) ---------------------------------------------------------

def _normalize_label(label: Hashable) -> Hashable:
    return label.strip().lower() if isinstance(label, str) else label


def accuracy(predictions: Sequence[Hashable], references: Sequence[Hashable]) -> float:
    """Share of equal pairs; strings compare stripped and lowercased (ITM, NLVR2 'true'/'false')."""
    _check_lengths("accuracy", predictions, references)
    return mean(
        [_normalize_label(p) == _normalize_label(r) for p, r in zip(predictions, references)],
        name="accuracy",
    )


def macro_f1(predictions: Sequence[Hashable], references: Sequence[Hashable]) -> float:
    """F1 averaged over the classes that occur in predictions or references."""
    _check_lengths("macro_f1", predictions, references)
    classes = set(predictions) | set(references)
    scores = []
    for c in classes:
        tp = sum(p == c and r == c for p, r in zip(predictions, references))
        fp = sum(p == c and r != c for p, r in zip(predictions, references))
        fn = sum(p != c and r == c for p, r in zip(predictions, references))
        scores.append(2 * tp / (2 * tp + fp + fn))
    return float(np.mean(scores))


# --- contextual routing ------------------------------------------------------------------

CR_OTHER = "other"


def nlvr2_scores(predictions: Sequence[str], labels: Sequence[str], sentences: Sequence[str]) -> dict[str, float]:
    """NLVR2's accuracy, and consistency: the share of statements whose every image pair is right.

    Labels compare case-insensitively (the original lowercases the prediction only, which would
    miss a `True` label spelled as the annotation spells it)."""
    _check_lengths("nlvr2", predictions, labels)
    _check_lengths("nlvr2", predictions, sentences)
    right = [_normalize_label(p) == _normalize_label(label) for p, label in zip(predictions, labels)]
    by_sentence: dict[str, bool] = {}
    for sentence, ok in zip(sentences, right):
        by_sentence[sentence] = by_sentence.get(sentence, True) and ok
    return {"accuracy": mean(right, name="nlvr2 accuracy"), "consistency": mean(list(by_sentence.values()), name="nlvr2 consistency")}


def cr_class(token_ids: Sequence[int], variant: str = "cr") -> str:
    """The match class of a CR output: the token right after the first `<act>`/`<search>`.

    Returns `<one_match>`, `<no_match>`, `<too_many_matches>`, `<missing_inventory>` or
    `CR_OTHER` when the output has no such pair.
    """
    vocab = vocabulary.variant(variant)
    routes = {vocab.token_id("<act>"), vocab.token_id("<search>")}
    matches = {vocab.token_id(t): t for t in vocabulary.CR_TOKENS[2:]}
    ids = content_tokens(token_ids)
    for i, t in enumerate(ids[:-1]):
        if t in routes:
            return matches.get(ids[i + 1], CR_OTHER)
    return CR_OTHER


def contextual_routing_scores(
    predicted_ids: Sequence[Sequence[int]], target_ids: Sequence[Sequence[int]], variant: str = "cr"
) -> dict[str, float]:
    """Exact match of the whole output and macro F1 of its match class (reference policy metrics)."""
    _check_lengths("contextual_routing", predicted_ids, target_ids)
    return {
        "accuracy": exact_match(predicted_ids, target_ids),
        "macro_f1": macro_f1([cr_class(p, variant) for p in predicted_ids], [cr_class(t, variant) for t in target_ids]),
    }


# --- VQA ---------------------------------------------------------------------------------

_PUNCTUATION = ";/[]\"{}()=+\\_-><@`,?!"
_NUMBER_WORDS = {
    "none": "0", "zero": "0", "one": "1", "two": "2", "three": "3", "four": "4",
    "five": "5", "six": "6", "seven": "7", "eight": "8", "nine": "9", "ten": "10",
}  # fmt: skip
_ARTICLES = frozenset({"a", "an", "the"})
# The contracted forms of the VQA evaluation; every spelling with some apostrophes dropped maps
# to the form with all of them.
_CONTRACTED = (
    "ain't aren't can't could've couldn't couldn't've didn't doesn't don't hadn't hadn't've hasn't "
    "haven't he'd he'd've he's how'd how'll how's i'd've i'm i've isn't it'd it'd've it'll let's "
    "ma'am mightn't mightn't've might've mustn't must've needn't not've o'clock oughtn't "
    "'ow's'at shan't she'd've she's should've shouldn't shouldn't've somebody'd somebody'd've "
    "somebody'll somebody's someone'd someone'd've someone'll someone's something'd something'd've "
    "something'll that's there'd there'd've there're there's they'd they'd've they'll they're "
    "they've 'twas wasn't we'd've we've weren't what'll what're what's what've when's where'd "
    "where's where've who'd who'd've who'll who's who've why'll why're why's won't would've "
    "wouldn't wouldn't've y'all y'all'll y'all'd've you'd you'd've you'll you're you've"
).split()


def _spellings_without_apostrophes(word: str) -> list[str]:
    """All spellings of `word` with a non-empty subset of its apostrophes removed."""
    parts = word.split("'")
    spellings = []
    for keep in itertools.product(("'", ""), repeat=len(parts) - 1):
        spelled = parts[0] + "".join(sep + part for sep, part in zip(keep, parts[1:]))
        if spelled != word:
            spellings.append(spelled)
    return spellings


_CONTRACTIONS = {s: w for w in _CONTRACTED for s in _spellings_without_apostrophes(w)}
_COMMA_BETWEEN_DIGITS = re.compile(r"(\d)(,)(\d)")
_PERIOD_NOT_IN_NUMBER = re.compile(r"(?<!\d)\.(?!\d)")


def normalize_vqa_answer(answer: str) -> str:
    """The VQA evaluation's answer normalisation: punctuation, number words, articles, contractions."""
    text = original = answer.replace("\n", " ").replace("\t", " ").strip()
    drop = bool(_COMMA_BETWEEN_DIGITS.search(original))
    for p in _PUNCTUATION:
        text = text.replace(p, "" if drop or p + " " in original or " " + p in original else " ")
    text = _PERIOD_NOT_IN_NUMBER.sub("", text)
    words = [_NUMBER_WORDS.get(w, w) for w in text.lower().split()]
    words = [_CONTRACTIONS.get(w, w) for w in words if w not in _ARTICLES]
    return " ".join(words)


def vqa_score(prediction: str, answers: Sequence[str]) -> float:
    """Soft VQA score of one question: min(#matching humans / 3, 1) averaged over the
    leave-one-out subsets of its (usually 10) human answers."""
    if not answers:
        raise ValueError("vqa_score: a question needs at least one human answer")
    predicted = normalize_vqa_answer(prediction)
    matches = [normalize_vqa_answer(a) == predicted for a in answers]
    if len(matches) == 1:
        return float(matches[0])
    total = sum(matches)
    return float(np.mean([min((total - m) / 3, 1.0) for m in matches]))


def vqa_accuracy(predictions: Sequence[str], answers: Sequence[Sequence[str]]) -> float:
    """Mean `vqa_score` over questions."""
    _check_lengths("vqa_accuracy", predictions, answers)
    return mean([vqa_score(p, a) for p, a in zip(predictions, answers)], name="vqa_accuracy")


# --- captioning --------------------------------------------------------------------------

def captioning_scores(predictions: Sequence[str], references: Sequence[Sequence[str]]) -> dict[str, float]:
    """Corpus BLEU-4 and CIDEr-D (pycocoevalcap scorers) over captions tokenized as the COCO
    caption evaluation does (`ptb_tokenizer.coco_caption_tokens`)."""
    _check_lengths("captioning", predictions, references)
    if any(not refs for refs in references):
        raise ValueError("captioning: every prediction needs at least one reference caption")
    res = {i: [coco_caption_tokens(p)] for i, p in enumerate(predictions)}
    gts = {i: [coco_caption_tokens(r) for r in refs] for i, refs in enumerate(references)}
    bleu, _ = Bleu(4).compute_score(gts, res, verbose=0)
    cider, _ = Cider().compute_score(gts, res)
    return {"bleu4": float(bleu[3]), "cider": float(cider)}


# --- visual grounding --------------------------------------------------------------------

def box_iou(box_a: np.ndarray, box_b: np.ndarray) -> float:
    """Intersection over union of two (x1, y1, x2, y2) boxes."""
    ax1, ay1, ax2, ay2 = (float(v) for v in box_a)
    bx1, by1, bx2, by2 = (float(v) for v in box_b)
    inter = max(0.0, min(ax2, bx2) - max(ax1, bx1)) * max(0.0, min(ay2, by2) - max(ay1, by1))
    union = (ax2 - ax1) * (ay2 - ay1) + (bx2 - bx1) * (by2 - by1) - inter
    return inter / union if union > 0 else 0.0


def _is_vis_token(t: int) -> bool:
    return vocabulary.FIRST_VIS_TOKEN_ID <= t < vocabulary.FIRST_VIS_TOKEN_ID + vocabulary.NUM_VIS_TOKENS


def _is_frame_token(t: int) -> bool:
    return vocabulary.FIRST_FRAME_TOKEN_ID <= t < vocabulary.FIRST_FRAME_TOKEN_ID + vocabulary.NUM_FRAME_TOKENS


def predicted_box(
    token_ids: Sequence[int],
    visual_token_ids: np.ndarray,
    object_frame_tokens: np.ndarray,
    object_coordinates: np.ndarray,
) -> np.ndarray | None:
    """The box of the object named by the first `<vis_token_n>` of a generated row.

    A `<frame_token_k>` before it selects the frame; without one the first object carrying that
    visual token is taken. `visual_token_ids`, `object_frame_tokens` (N,) and
    `object_coordinates` (N, 4) are the example's rows of the batch. None if nothing matches.
    """
    frame = None
    for t in content_tokens(token_ids):
        if _is_frame_token(t):
            frame = t
        elif _is_vis_token(t):
            hit = np.asarray(visual_token_ids) == t
            if frame is not None:
                hit &= np.asarray(object_frame_tokens) == frame
            index = np.flatnonzero(hit)
            return np.asarray(object_coordinates)[index[0]] if index.size else None
    return None


def grounding_accuracy(
    predicted_boxes: Sequence[np.ndarray | None], target_boxes: Sequence[np.ndarray], threshold: float = 0.5
) -> float:
    """Share of examples whose predicted box has IoU >= threshold with the target (None = miss)."""
    _check_lengths("grounding_accuracy", predicted_boxes, target_boxes)
    hits = [p is not None and box_iou(p, t) >= threshold for p, t in zip(predicted_boxes, target_boxes)]
    return mean(hits, name="grounding_accuracy")


__all__ = [
    "CR_OTHER",
    "EmptyEvaluationError",
    "accuracy",
    "box_iou",
    "captioning_scores",
    "content_tokens",
    "contextual_routing_scores",
    "cr_class",
    "exact_match",
    "grounding_accuracy",
    "macro_f1",
    "mean",
    "nlvr2_scores",
    "normalize_vqa_answer",
    "predicted_box",
    "teacher_forced_exact_match",
    "vqa_accuracy",
    "vqa_score",
]
