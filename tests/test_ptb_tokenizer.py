"""The Python PTB tokenization against the Java PTBTokenizer's output (tests/data/ptb_reference.json)."""

import json
from pathlib import Path

import ptb_cases
import pytest
from pycocoevalcap.tokenizer.ptbtokenizer import PUNCTUATIONS

from emma_jax.evaluation import metrics
from emma_jax.evaluation.ptb_tokenizer import COCO_PUNCTUATION, coco_caption_tokens, ptb_tokenize

REFERENCE = json.loads((Path(__file__).parent / "data" / "ptb_reference.json").read_text())


@pytest.mark.parametrize("text", ptb_cases.HAND_CASES)
def test_hand_cases_match_java(text):
    assert " ".join(ptb_tokenize(text)) == REFERENCE["hand_cases"][text]


def test_fixture_texts_match_java(fixtures_dir):
    texts = ptb_cases.fixture_texts(fixtures_dir / "storage" / "fixtures" / "instances.db")
    assert len(set(texts)) >= 200 and {ptb_cases.text_key(t) for t in texts} == set(REFERENCE["fixture_texts"])
    wrong = [(t, " ".join(ptb_tokenize(t)), REFERENCE["fixture_texts"][ptb_cases.text_key(t)]) for t in texts
             if " ".join(ptb_tokenize(t)) != REFERENCE["fixture_texts"][ptb_cases.text_key(t)]]
    assert not wrong, f"{len(wrong)} of {len(texts)} texts differ from Java, e.g. {wrong[:3]}"


def test_punctuation_filter_is_pycocoevalcaps():
    assert COCO_PUNCTUATION == set(PUNCTUATIONS)
    # The evaluation lowercases before filtering: bracket names survive, as in the COCO scores.
    assert coco_caption_tokens("It isn't (really) red!") == "it is n't -lrb- really -rrb- red"
    assert coco_caption_tokens('A "STOP" sign, on the left...') == "a stop sign on the left"


def test_captioning_scores_use_the_coco_tokenization():
    # Identical after PTB tokenization (case, punctuation, the clitic split) -> a perfect score.
    refs = [["a dog 's bone on the grass", "a bone"]]
    assert metrics.captioning_scores(["A Dog's bone, on the grass."], refs)["bleu4"] == pytest.approx(1.0, abs=1e-6)
    # The old regex dropped brackets; the COCO evaluation keeps them as tokens, so they now count.
    with_brackets = metrics.captioning_scores(["a dog (on the grass)"], [["a dog on the grass"]])
    assert with_brackets["bleu4"] < 0.9
