"""`config.evals`: the evaluators a run lists, checked up front, run by the training loop and, on
the checkpoint it saved, by the same objects as launch/eval.py builds them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from emma_jax.model import Emma
from emma_jax.training import checkpoints, evaluators, inputs, loop
from emma_jax.training.metric_writer import read_metrics
from emma_jax.training.run_config import default_config, evaluator, evaluator_specs, model_config, validate

TINY = {"encoder_layers": 1, "decoder_layers": 1, "attention_window": [128], "d_model": 32,
        "encoder_ffn_dim": 64, "decoder_ffn_dim": 64, "encoder_attention_heads": 2, "decoder_attention_heads": 2}  # fmt: skip


def pretraining_config():
    c = default_config()
    c.model.overrides = TINY
    c.data.update(num_examples=8, num_validation_examples=6, num_frames=1, num_objects=3, text_length=5, target_length=4)
    c.train.update(num_steps=4, log_every=2, eval_every=2, checkpoint_every=4, batch_size=8)
    c.optimizer.peak_learning_rate = 1e-2
    c.evals.generation = evaluator("generation")
    c.evals.beam2 = evaluator("generation", num_beams=2, samples_per_task=1)
    return c


def dtc_config():
    c = default_config()
    c.model.update(preset="emma-tiny-combined", overrides=TINY)
    c.data.update(source="generated_simbot", num_examples=24, num_validation_examples=6)
    c.downstream.update(max_frames=2, max_text_tokens=48, max_target_tokens=24, num_beams=1)
    c.train.update(batch_size=8, num_steps=2, log_every=1, checkpoint_every=2, eval_every=2)
    c.evals.dtc = evaluator("dtc")
    return c


def checkpoint_outcomes(config, workdir):
    """What launch/eval.py computes on the run's last checkpoint: the same specs, host params."""
    params, _, step = checkpoints.load_checkpoint(workdir)
    model = Emma(model_config(config))
    train, validation = inputs.make_datasets(config, model.config, str(workdir))
    train.close()
    placement = evaluators.checkpoint_placement(model, config.train.label_smoothing)
    built = evaluators.make_evaluators(config, evaluator_specs(config), model=model, placement=placement,
                                       validation=validation, workdir=workdir)  # fmt: skip
    return step, {e.name: e(step, params) for e in built}


def test_the_loop_and_the_checkpoint_evaluation_agree(tmp_path):
    config = pretraining_config()
    loop.train(config, tmp_path)
    records = {r["step"]: r for r in read_metrics(tmp_path / "metrics.jsonl")}
    step, outcomes = checkpoint_outcomes(config, tmp_path)
    assert step == 4 and list(outcomes) == ["loss", "beam2", "generation"]
    for name, outcome in outcomes.items():
        assert outcome.scalars, name
        for key, value in outcome.scalars.items():
            assert records[4][key] == pytest.approx(value, abs=1e-5), (name, key)
    # A second decoding of the same split carries its name in files and scalars.
    assert outcomes["beam2"].report.split == "validation-beam2"
    assert "eval/validation-beam2/num_examples" in records[2]
    beam2 = json.loads((tmp_path / "eval" / "validation-beam2_step4.json").read_text())
    assert beam2["counts"] == json.loads((tmp_path / "eval" / "validation_step4.json").read_text())["counts"]
    assert records[4]["val/loss"] != records[2]["val/loss"]  # evaluated twice, on different parameters


def test_a_dtc_run_scores_cr_ae_vg_in_the_loop(tmp_path):
    config = dtc_config()
    loop.train(config, tmp_path)
    written = json.loads((tmp_path / "eval" / "validation_step2.json").read_text())
    tasks = {t for t in written["metrics"] if "/" not in t}
    assert tasks == {"contextual_routing", "action_execution", "downstream_visual_grounding"}
    assert 0.0 <= written["metrics"]["contextual_routing"]["accuracy"] <= 1.0
    assert any("/" in t for t in written["metrics"])  # per mission type as well
    records = {r["step"]: r for r in read_metrics(tmp_path / "metrics.jsonl")}
    _, outcomes = checkpoint_outcomes(config, tmp_path)
    for key, value in outcomes["dtc"].scalars.items():
        assert records[2][key] == pytest.approx(value, abs=1e-6), key
    assert np.isfinite(records[2]["val/loss"])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda c: setattr(c.evals, "bad", {"kind": "bleu"}), "evals.bad must be a dict with kind one of"),
        (lambda c: setattr(c.evals, "generation", {"kind": "generation", "num_beam": 2}), "did you mean 'num_beams'?"),
        (lambda c: setattr(c.evals, "loss", {"kind": "loss", "num_beams": 2}), "unknown setting 'num_beams' for kind 'loss'"),
        (lambda c: setattr(c.evals, "dtc", evaluator("dtc")), "kind 'dtc' needs a DTC data.source"),
        (lambda c: setattr(c.evals, "generation", evaluator("generation", num_beams=-1)), "evals.generation.num_beams must be >= 0"),
        (lambda c: setattr(c.evals, "generation", evaluator("generation", weight_format="int4")),
         "evals.generation.weight_format must be one of ('float', 'int8'), got 'int4'"),
    ],
)
def test_bad_evaluator_entries_are_named(change, message):
    config = default_config()
    change(config)
    with pytest.raises(ValueError, match="invalid run config") as error:
        validate(config)
    assert message in str(error.value)


def test_a_dtc_run_refuses_the_pretraining_generation_evaluator():
    config = dtc_config()
    config.evals.generation = evaluator("generation")
    with pytest.raises(ValueError, match="a DTC run \\(generated_simbot\\) uses kind 'dtc'"):
        validate(config)


def test_decoding_defaults_follow_the_source():
    pretraining, dtc = pretraining_config(), dtc_config()
    dtc.downstream.num_beams = 3
    (generation,) = [s for s in evaluator_specs(pretraining) if s.name == "generation"]
    assert evaluators.decoding_config(pretraining, generation).max_length == pretraining.data.target_length + 1
    assert evaluators.decoding_config(pretraining, generation).num_beams == 1
    settings = evaluators.decoding_config(dtc, evaluator_specs(dtc)[-1])
    assert (settings.num_beams, settings.max_length) == (3, dtc.downstream.max_target_tokens + 1)
    assert evaluators.source_decoding_spec(dtc).kind == "dtc"
