"""NLVR2: the original's database and feature-file formats, the example as the original formats
it, the generated stand-in, accuracy and consistency, and a fine-tuning run scored by generation."""

import json

import numpy as np
import pytest
from test_downstream_pipeline import write_action_file
from test_instances import write_db

from emma_jax import vocabulary
from emma_jax.data.instances import InvalidInstanceError
from emma_jax.data.sources import SkipReport
from emma_jax.data.sources.errors import LENIENT
from emma_jax.data.sources.nlvr2 import read_nlvr2_db
from emma_jax.data.synthetic import NOUNS
from emma_jax.data.tasks import nlvr2
from emma_jax.data.tasks.pretraining import TEMPLATES, LengthLimits
from emma_jax.data.tokenizer import load_tokenizer
from emma_jax.evaluation import metrics

LIMITS = LengthLimits(max_text_tokens=40, max_target_tokens=8)


def nlvr_row(identifier: str, sentence: str, label: str) -> dict:
    """A row as emma-datasets' NlvrInstance serialises it."""
    return {"identifier": identifier, "sentence": sentence, "label": label, "synset": "dog",
            "left_url": "http://x/left.jpg", "right_url": "http://x/right.jpg"}


@pytest.fixture(scope="module")
def tokenizer(fixtures_dir):
    return load_tokenizer(fixtures_dir / "heriot-watt" / "emma-base")


def test_reader_pairs_each_statement_with_its_image_pairs_features(tmp_path):
    rng = np.random.default_rng(0)
    written = {pair: write_action_file(tmp_path / f"{pair}.pt", 2, rng, num_regions=5) for pair in ("dev-1-0", "dev-1-1")}
    rows = [nlvr_row("dev-1-0-0", "Two dogs.", "True"), nlvr_row("dev-1-0-1", "No dogs.", "False"),
            nlvr_row("dev-1-1-0", "Two dogs.", "False"), nlvr_row("dev-1-9-0", "Gone.", "True")]
    write_db(tmp_path / "nlvr_valid.db", rows)
    report = SkipReport()
    read = list(read_nlvr2_db(tmp_path / "nlvr_valid.db", tmp_path, report=report))
    assert [(x.identifier, x.sentence, x.label) for x in read] == [(r["identifier"], r["sentence"], r["label"]) for r in rows[:3]]
    assert report.counts == {"missing_features": 1} and "dev-1-9.pt" in report.messages["missing_features"][0]
    for x in read:
        frames = written[x.feature_id]
        for frame, raw in zip(x.frames, frames):  # left then right, boxes normalised by the image size
            np.testing.assert_array_equal(frame.region_features, raw["features"]["bbox_features"].numpy())
            np.testing.assert_allclose(frame.boxes * 300, raw["features"]["bbox_coords"].numpy(), rtol=1e-6)


def test_reader_names_the_row_and_file_of_bad_input(tmp_path):
    write_action_file(tmp_path / "dev-2-0.pt", 3, np.random.default_rng(1))
    write_db(tmp_path / "three.db", [nlvr_row("dev-2-0-0", "x", "True")])
    with pytest.raises(InvalidInstanceError, match=r"three.db row data_id=0 .*dev-2-0.pt has 3 frames; an NLVR2 pair has 2"):
        list(read_nlvr2_db(tmp_path / "three.db", tmp_path))
    write_db(tmp_path / "bad.db", [{**nlvr_row("dev-2-0-0", "x", "True"), "sentence": ""}, nlvr_row("dev20", "x", "True")])
    with pytest.raises(InvalidInstanceError, match=r"bad.db row data_id=0 .*\['sentence'\] are missing or empty"):
        list(read_nlvr2_db(tmp_path / "bad.db", tmp_path))
    report = SkipReport()
    assert list(read_nlvr2_db(tmp_path / "bad.db", tmp_path, policy=LENIENT, report=report)) == []
    assert report.counts == {"invalid": 2} and "'dev20' is not split-set-pair-sentence" in report.messages["invalid"][1]


def test_example_is_the_originals_two_frames_statement_and_label(tokenizer):
    (instance,) = nlvr2.generated_instances(1, seed=3)
    example = nlvr2.nlvr2_example(instance, tokenizer, LIMITS)
    counts = [f.num_regions for f in instance.frames]
    np.testing.assert_array_equal(example.scene_frame_tokens, [vocabulary.frame_token_id(1), vocabulary.frame_token_id(2)])
    np.testing.assert_array_equal(example.object_frame_tokens, np.repeat([vocabulary.frame_token_id(1), vocabulary.frame_token_id(2)], counts))
    assert list(example.language_token_ids) == tokenizer.encode(instance.sentence)  # no prompt: use_task_prefix=False
    assert list(example.target_token_ids) == tokenizer.encode(instance.label) and instance.label in nlvr2.LABELS
    assert example.task == "nlvr2" and example.references == {"label": instance.label, "sentence": instance.sentence}
    prompted = nlvr2.source_text(instance, np.random.default_rng(0), task_prefix=True)
    assert prompted in [t.format(statement=instance.sentence) for t in TEMPLATES["itm"]]


def test_generated_labels_follow_from_the_frames():
    instances = nlvr2.generated_instances(300, seed=5)
    checked = 0
    for x in instances:
        present = [{NOUNS[c - 1] for c in f.region_classes} for f in x.frames]
        noun = x.sentence.split(" ")[-1] if "contain" in x.sentence else x.sentence.split(" ")[4]
        truth = {"both images contain": all(noun in p for p in present), "the left image contains": noun in present[0],
                 "the right image contains": noun in present[1]}
        head = x.sentence.rsplit(" a ", 1)[0]
        if head in truth:
            assert x.label == ("true" if truth[head] else "false"), x
            checked += 1
        elif noun not in present[0] | present[1]:  # "there is a <colour> <noun> in one of the images"
            assert x.label == "false", x
    assert checked > 150 and 0.3 < np.mean([x.label == "true" for x in instances]) < 0.6
    assert len({x.identifier for x in instances}) == 300 and instances[0].feature_id == instances[1].feature_id


def test_accuracy_and_consistency_by_hand():
    sentences = ["a", "a", "b", "c", "c"]
    labels = ["True", "False", "True", "False", "False"]
    predictions = ["true", "false", "False", "false", "true"]  # a: both right; b: wrong; c: one wrong
    assert metrics.nlvr2_scores(predictions, labels, sentences) == {"accuracy": 3 / 5, "consistency": 1 / 3}


@pytest.mark.slow
def test_fine_tuning_run_scores_nlvr2_by_generation(tmp_path):
    from emma_jax.training import loop
    from emma_jax.training.run_config import default_config, evaluator

    c = default_config()
    c.model.preset = "emma-tiny"
    c.data.update(source="generated_nlvr2", num_examples=64, num_validation_examples=12, text_length=24, target_length=4,
                  objects_per_frame=6)
    c.train.update(num_steps=6, eval_every=6, checkpoint_every=6, log_every=3)
    c.evals.generation = evaluator("generation")
    result = loop.train(c, str(tmp_path))
    assert result.step == 6
    report = json.loads((tmp_path / "eval" / "validation_step6.json").read_text())
    assert report["counts"] == {"nlvr2": 12}
    assert set(report["metrics"]["nlvr2"]) == {"accuracy", "consistency"}
    assert all(0.0 <= v <= 1.0 for v in report["metrics"]["nlvr2"].values())
    samples = (tmp_path / "eval" / "validation_step6_samples.txt").read_text()
    assert "contain" in samples or "there is" in samples  # inputs shown as text through the run's tokenizer
