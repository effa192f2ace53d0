"""Offline DTC evaluator: parsing decoded strings and the CR / AE / VG scores per mission type."""

from __future__ import annotations

import numpy as np
import pytest

from emma_jax.evaluation import downstream as ev
from emma_jax.evaluation.metrics import CR_OTHER, EmptyEvaluationError

CR, AE, VG = "contextual_routing", "action_execution", "downstream_visual_grounding"


def test_parse_action_reads_every_field():
    parsed = ev.parse_action("<s> pickup apple <frame_token_2> <vis_token_5> <stop>.</s><pad>")
    assert parsed == ev.ParsedAction("pickup", "apple", 2, 5, stop=True)
    assert ev.parse_action("goto laser monitor <frame_token_1>.") == ev.ParsedAction("goto", "laser monitor", 1, None)
    assert ev.parse_action("look around.") == ev.ParsedAction("look", "around", None, None)
    assert ev.parse_action("goto lab1 <stop>.") == ev.ParsedAction("goto", "lab1", None, None, stop=True)
    assert ev.parse_action("no full stop") is None


def test_split_and_route():
    assert ev.split_actions("look around. goto desk <frame_token_2>. pickup mug <stop>.</s>") == [
        "look around.", "goto desk <frame_token_2>.", "pickup mug <stop>.",
    ]  # fmt: skip
    assert ev.routing_decision("</s><s><act><no_match> apple</s>") == ("<act>", "<no_match>")
    assert ev.routing_decision("<search> apple") == ("<search>", CR_OTHER)
    assert ev.routing_decision("apple") == (None, CR_OTHER)


def test_routing_scores():
    preds = [
        ev.DownstreamPrediction(CR, "a", "<act><one_match> apple", "<act><one_match> apple"),
        ev.DownstreamPrediction(CR, "b", "<act><one_match> mug", "<act><no_match> mug"),
        ev.DownstreamPrediction(CR, "c", "<search><no_match> mug", "<search><no_match> mug"),
        ev.DownstreamPrediction(CR, "d", "<act><no_match> bowl", "<act><no_match> cup"),
    ]
    scores = ev.routing_scores(preds)
    assert scores["accuracy"] == pytest.approx(0.5)
    assert scores["route_accuracy"] == pytest.approx(1.0)
    # classes: one_match (tp 1, fp 1) F1 2/3; no_match (tp 2, fn 1) F1 0.8
    assert scores["macro_f1"] == pytest.approx((2 / 3 + 0.8) / 2)


def test_action_scores_per_action_and_per_instruction():
    preds = [
        ev.DownstreamPrediction(AE, "x#1", " look around.</s>", "look around."),
        ev.DownstreamPrediction(AE, "x#2", " goto desk <frame_token_2> <vis_token_1>.", "look around. goto desk <frame_token_2> <vis_token_1>."),
        ev.DownstreamPrediction(AE, "y#1", "pickup mug <frame_token_1> <vis_token_2> <stop>.", "pickup mug <frame_token_1> <vis_token_3> <stop>."),
    ]
    scores = ev.action_scores(preds)
    assert scores["action_exact_match"] == pytest.approx(2 / 3)
    assert scores["instruction_exact_match"] == pytest.approx(0.5)
    assert scores["instructions"] == 2


def test_evaluate_breaks_down_by_mission_type():
    preds = [
        ev.DownstreamPrediction(VG, "v1", "<frame_token_1> <vis_token_2> <stop>.", "<frame_token_1> <vis_token_2> <stop>.", "Toggle"),
        ev.DownstreamPrediction(VG, "v2", "no mug <stop>.", "<frame_token_1> <vis_token_1> <stop>.", "Break_Object"),
        ev.DownstreamPrediction(CR, "c1", "<act><one_match> mug", "<act><one_match> mug", "Toggle"),
    ]
    results = ev.evaluate(preds)
    assert results[VG]["accuracy"] == pytest.approx(0.5)
    assert results["by_mission_type"]["Toggle"][VG]["accuracy"] == 1.0
    assert results["by_mission_type"]["Break_Object"][VG]["accuracy"] == 0.0
    assert set(results["by_mission_type"]["Toggle"]) == {CR, VG}
    with pytest.raises(EmptyEvaluationError):
        ev.evaluate([])
    with pytest.raises(ValueError, match="prediction z: unknown task"):
        ev.evaluate([ev.DownstreamPrediction("captioning", "z", "", "")])


def test_predict_prompts_actions_with_their_past(fixtures_dir):
    """`predict` passes the gold past actions as the decoder prefix and strips it from the output."""
    from emma_jax.data.sources.simbot import parse_instance
    from emma_jax.data.tasks import downstream as ds
    from emma_jax.data.tokenizer import load_tokenizer

    tok = load_tokenizer(fixtures_dir / "heriot-watt" / "emma-base", "combined")
    names = ds.synthetic_names()
    row, frames = ds.synthetic_simbot_example(1, seed=0)  # two actions
    prefixes = ds.action_prefixes(parse_instance(row, "g"))
    examples = [ds.format_action_execution(p, frames[: len(p.actions)], tok, names) for p in prefixes]
    seen = []

    def fake_generate(batch, prefix, allowed):
        seen.append(None if prefix is None else prefix.copy())
        ex = examples[len(seen) - 1]
        target = list(ex.encoded.target_token_ids)
        full = [2] + target  # a perfect model
        return np.array([full + [1] * (40 - len(full))])

    preds = ev.predict(examples, lambda chunk: {}, fake_generate, lambda ids: tok.decode(ids), batch_size=1)
    assert seen[0] is not None and list(seen[0][0]) == [2]
    assert list(seen[1][0]) == [2] + list(examples[1].encoded.target_token_ids[: examples[1].label_start])
    assert ev.action_scores(preds)["instruction_exact_match"] == 1.0
