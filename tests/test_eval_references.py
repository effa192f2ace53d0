"""References travel from the instances through the evaluation batches into the metrics: every
answer of a question, every caption of an image (scored once per image), a region's annotated box."""

import numpy as np
import pytest

from emma_jax import vocabulary
from emma_jax.data import pipeline as pl
from emma_jax.data.batch import BatchShape, EvalBatches
from emma_jax.data.instances import instance_to_record
from emma_jax.data.sources import read_instance_db
from emma_jax.data.synthetic import InMemoryRecords
from emma_jax.data.tasks.pretraining import LengthLimits
from emma_jax.data.tfds_builder import SplitIndex
from emma_jax.data.tokenizer import load_tokenizer
from emma_jax.evaluation import evaluate, metrics
from emma_jax.evaluation.evaluate import DecodedExample

TASKS = ("captioning", "vqa", "visual_grounding")


def oracle_tokens(labels: np.ndarray) -> np.ndarray:
    """Generated rows that say exactly the labels: the decoder start, then the labels, padded."""
    rows = np.where(labels == metrics.IGNORE_LABEL, vocabulary.PAD_ID, labels)
    return np.concatenate([np.full((len(rows), 1), vocabulary.EOS_ID), rows], axis=1)


@pytest.fixture(scope="module")
def fixture_eval(fixtures_dir):
    instances = list(read_instance_db(fixtures_dir / "storage/fixtures/instances.db", fixtures_dir))
    records, index = InMemoryRecords([instance_to_record(x) for x in instances]), SplitIndex.from_instances(instances)
    tokenizer = load_tokenizer(fixtures_dir / "heriot-watt/emma-base")
    example_fn = pl.pretraining_example_fn(tokenizer, pl.negative_pool(records, index), limits=LengthLimits(64, 48))
    split = EvalBatches.of(pl.ordered_batches(records, index, example_fn, [BatchShape(4, 1, 36, 64, 48)], tasks=TASKS))
    return instances, split, evaluate.tokenizer_text_decoder(tokenizer)


def test_fixture_references_reach_the_scores(fixture_eval):
    instances, split, decode_text = fixture_eval
    rows = [r for b, refs in zip(split.batches, split.references) for r in evaluate.decoded_rows(b, oracle_tokens(b["labels"]), decode_text, refs)]
    by_task = {t: [r for r in rows if r.task == t] for t in TASKS}
    captioned = [x for x in instances if x.captions]
    assert len(by_task["captioning"]) == sum(len(x.captions) for x in captioned) > len(captioned)
    assert {r.references["image"] for r in by_task["captioning"]} == {x.instance_id for x in captioned}
    assert all(r.references["answers"] and r.target in r.references["answers"] for r in by_task["vqa"])
    # grounding is scored against the annotated box, which the oracle's detected box overlaps by IoU > 0.5
    grounding = by_task["visual_grounding"]
    assert grounding and all(r.target_box == r.references["box"] != r.predicted_box for r in grounding)
    report = evaluate.score(rows)
    assert report.metrics["vqa"]["accuracy"] == 1.0
    assert report.metrics["visual_grounding"]["accuracy_iou_0.5"] == 1.0
    # one prediction per image: the same figures as scoring each captioned image once by hand
    first = {}
    for r in by_task["captioning"]:
        first.setdefault(r.references["image"], r)
    by_hand = metrics.captioning_scores([r.prediction for r in first.values()], [r.references["captions"] for r in first.values()])
    assert report.metrics["captioning"] == by_hand and by_hand["cider"] > 0


def _row(task: str, prediction: str, references: dict, **boxes) -> DecodedExample:
    return DecodedExample(task, (), (), prediction, prediction, "", references, **boxes)


def test_vqa_scores_against_all_ten_answers():
    answers = ["red"] * 4 + ["blue"] * 3 + ["green"] * 3
    rows = [_row("vqa", p, {"answers": answers}) for p in ("Red", "blue", "yellow")]
    # red: every 9-answer subset keeps >= 3 reds -> 1; blue: 3 subsets keep 2 (2/3), 7 keep 3 (1) -> 0.9; yellow: 0
    assert evaluate.task_scores("vqa", rows)["accuracy"] == pytest.approx((1 + 0.9 + 0) / 3)


def test_captioning_counts_each_image_once_against_all_its_captions():
    captions = ("a dog on the grass", "a brown dog runs on grass")
    other = ("a red car",)
    rows = [_row("captioning", "a dog on the grass", {"captions": captions, "image": "dog"}) for _ in captions]
    rows.append(_row("captioning", "a car", {"captions": other, "image": "car"}))
    assert evaluate.task_scores("captioning", rows) == metrics.captioning_scores(["a dog on the grass", "a car"], [captions, other])
    assert evaluate.task_scores("captioning", rows) != metrics.captioning_scores([r.prediction for r in rows], [captions, captions, other])


def test_grounding_hits_by_iou_with_the_annotated_box():
    annotated = (0.1, 0.1, 0.5, 0.5)
    near, far = (0.12, 0.1, 0.5, 0.52), (0.3, 0.3, 0.9, 0.9)
    rows = [_row("visual_grounding", "", {"box": annotated}, predicted_box=b, target_box=annotated) for b in (near, far)]
    assert evaluate.task_scores("visual_grounding", rows)["accuracy_iou_0.5"] == 0.5
