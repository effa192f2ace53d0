"""Task metrics: hand-computed values, normalisation rules and empty-split errors."""

import numpy as np
import pytest

from emma_jax import vocabulary
from emma_jax.evaluation import metrics

CR = vocabulary.variant("cr")
ACT, SEARCH = CR.token_id("<act>"), CR.token_id("<search>")
ONE, NONE_ = CR.token_id("<one_match>"), CR.token_id("<no_match>")


@pytest.mark.parametrize(
    "answer, expected",
    [
        ("The Dog.", "dog"),
        ("two", "2"),
        ("dont", "don't"),
        ("couldnt've", "couldn't've"),
        ("1,000", "1000"),
        ("3.5", "3.5"),
        ("yes!", "yes"),
        ("black/white", "black white"),
        ("  a\tred ball \n", "red ball"),
    ],
)
def test_normalize_vqa_answer(answer, expected):
    assert metrics.normalize_vqa_answer(answer) == expected


def test_vqa_score_leave_one_out():
    # 3 of 10 humans agree: 3 subsets lose a match (2/3), 7 keep all three (1) -> 0.9.
    answers = ["two"] * 3 + ["three"] * 7
    assert metrics.vqa_score("2", answers) == pytest.approx(0.9)
    assert metrics.vqa_score("3", answers) == pytest.approx(1.0)
    # One human: 9 subsets hold it (1/3), one does not (0) -> 0.3.
    assert metrics.vqa_score("two", ["two"] + ["x"] * 9) == pytest.approx(0.3)
    assert metrics.vqa_score("four", answers) == 0.0


def test_vqa_accuracy_means_over_questions():
    acc = metrics.vqa_accuracy(["yes", "no"], [["yes"] * 10, ["yes"] * 10])
    assert acc == pytest.approx(0.5)


def test_captioning_perfect_and_ranked():
    refs = [["a man riding a red bike", "a person on a bike"], ["two dogs play in the snow"]]
    perfect = metrics.captioning_scores(["A man riding a red bike.", "Two dogs play in the snow"], refs)
    assert perfect["bleu4"] == pytest.approx(1.0, abs=1e-6)
    worse = metrics.captioning_scores(["a man riding a horse", "two cats sleep"], refs)
    assert worse["bleu4"] < perfect["bleu4"]
    assert worse["cider"] < perfect["cider"]


def test_box_iou():
    assert metrics.box_iou(np.array([0, 0, 1, 1]), np.array([0, 0, 1, 1])) == pytest.approx(1.0)
    assert metrics.box_iou(np.array([0, 0, 1, 1]), np.array([0.5, 0, 1.5, 1])) == pytest.approx(1 / 3)
    assert metrics.box_iou(np.array([0, 0, 1, 1]), np.array([2, 2, 3, 3])) == 0.0


def test_predicted_box_uses_frame_token_and_counts_misses():
    vis = np.array([vocabulary.vis_token_id(1), vocabulary.vis_token_id(2), vocabulary.vis_token_id(1)])
    frames = np.array([vocabulary.frame_token_id(1)] * 2 + [vocabulary.frame_token_id(2)])
    boxes = np.array([[0, 0, 0.5, 0.5], [0.5, 0.5, 1, 1], [0, 0, 1, 1]], np.float32)
    start = [vocabulary.EOS_ID, vocabulary.BOS_ID]
    second_frame = start + [vocabulary.frame_token_id(2), vocabulary.vis_token_id(1), vocabulary.EOS_ID]
    no_frame = start + [vocabulary.vis_token_id(1), vocabulary.EOS_ID]
    nothing = start + [500, vocabulary.EOS_ID]
    np.testing.assert_array_equal(metrics.predicted_box(second_frame, vis, frames, boxes), boxes[2])
    np.testing.assert_array_equal(metrics.predicted_box(no_frame, vis, frames, boxes), boxes[0])
    assert metrics.predicted_box(nothing, vis, frames, boxes) is None
    predicted = [metrics.predicted_box(r, vis, frames, boxes) for r in (second_frame, no_frame, nothing)]
    # Targets: frame 2's box (hit), a box with IoU 0.25 with box 0 (miss), anything (miss).
    targets = [boxes[2], np.array([0, 0, 1, 1]), boxes[0]]
    assert metrics.grounding_accuracy(predicted, targets) == pytest.approx(1 / 3)


def test_accuracy_and_macro_f1():
    assert metrics.accuracy(["True", "false ", "true"], ["true", "false", "false"]) == pytest.approx(2 / 3)
    assert metrics.macro_f1(["a", "a", "b"], ["a", "b", "b"]) == pytest.approx(2 / 3)
    # a: tp 1, fp 2 -> 0.5; b and c never predicted -> 0.
    assert metrics.macro_f1(["a", "a", "a"], ["a", "b", "c"]) == pytest.approx(1 / 6)


def test_content_tokens_of_generated_and_label_rows():
    assert metrics.content_tokens([2, 0, 7, 8, 2, 1, 1]) == (7, 8)
    assert metrics.content_tokens([0, 7, 8, 2, -100, -100]) == (7, 8)
    assert metrics.content_tokens([2, 0, 7]) == (7,)


def test_contextual_routing_scores():
    target = [[0, ACT, ONE, 2], [0, SEARCH, NONE_, 2], [0, ACT, NONE_, 2]]
    predicted = [[2, 0, ACT, ONE, 2], [2, 0, ACT, NONE_, 2], [2, 0, 500, 2]]
    assert metrics.cr_class(predicted[0]) == "<one_match>"
    assert metrics.cr_class(predicted[2]) == metrics.CR_OTHER
    scores = metrics.contextual_routing_scores(predicted, target)
    assert scores["accuracy"] == pytest.approx(1 / 3)
    # one_match: f1 1; no_match: tp 1, fn 1 -> 2/3; other: fp 1 -> 0.
    assert scores["macro_f1"] == pytest.approx((1 + 2 / 3 + 0) / 3)


def test_exact_match_and_teacher_forced():
    assert metrics.exact_match([[2, 0, 5, 6, 2, 1]], [[0, 5, 6, 2, -100]]) == 1.0
    assert metrics.exact_match([[2, 0, 5, 2]], [[0, 5, 6, 2]]) == 0.0
    labels = np.array([[0, 5, 2, -100], [0, 6, 2, -100], [-100] * 4])
    predicted = np.array([[0, 5, 2, 9], [0, 7, 2, 9], [3, 3, 3, 3]])
    assert metrics.teacher_forced_exact_match(predicted, labels) == pytest.approx(0.5)


@pytest.mark.parametrize(
    "call",
    [
        lambda: metrics.vqa_accuracy([], []),
        lambda: metrics.captioning_scores([], []),
        lambda: metrics.grounding_accuracy([], []),
        lambda: metrics.accuracy([], []),
        lambda: metrics.exact_match([], []),
        lambda: metrics.contextual_routing_scores([], []),
        lambda: metrics.teacher_forced_exact_match(np.full((2, 3), 1), np.full((2, 3), -100)),
    ],
)
def test_empty_split_is_reported(call):
    with pytest.raises(metrics.EmptyEvaluationError, match="no examples"):
        call()


def test_length_mismatch_is_refused():
    with pytest.raises(ValueError, match="2 predictions but 1 references"):
        metrics.accuracy([1, 2], [1])
