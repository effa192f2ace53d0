"""Evaluation reports and `launch/eval.py` end to end on a tiny checkpoint."""

import importlib.util
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest
from flax.linen import meta

from emma_jax import vocabulary
from emma_jax.configs import get_preset
from emma_jax.data.batch import FILLER_TASK_ID, BatchShape, synthetic_examples
from emma_jax.evaluation import decoding, evaluate
from emma_jax.model import Emma
from emma_jax.model.emma import init_variables
from emma_jax.training import checkpoints
from emma_jax.training.state import TrainState

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY_CONFIG = os.path.join(REPO, "configs", "tiny.py")
SCRIPT = os.path.join(REPO, "launch", "eval.py")


def example(task, prediction="", target="", predicted_ids=(2, 0, 2), target_ids=(0, 2), **kw):
    return evaluate.DecodedExample(task=task, predicted_ids=tuple(predicted_ids), target_ids=tuple(target_ids),
                                   prediction=prediction, target=target, input_text="", references=kw.pop("references", {}), **kw)


def test_score_applies_each_task_metric():
    cr = vocabulary.variant("cr")
    act, one = cr.token_id("<act>"), cr.token_id("<one_match>")
    examples = [
        example("vqa", "two", "2", references={"answers": ["two"] * 3 + ["one"] * 7}),
        example("vqa", "yes", "no"),
        example("itm", "True", "true"),
        example("itm", "false", "true"),
        example("captioning", "a dog runs", "a dog runs", references={"captions": ["a dog runs on grass", "a dog runs"]}),
        example("visual_grounding", predicted_box=(0, 0, 1, 1), target_box=(0, 0, 1, 0.6)),
        example("visual_grounding", predicted_box=None, target_box=(0, 0, 1, 1)),
        example("contextual_routing", predicted_ids=(2, 0, act, one, 2), target_ids=(0, act, one, 2)),
        example("action_execution", predicted_ids=(2, 0, 9, 2, 1), target_ids=(0, 9, 2, -100)),
        example("action_execution", predicted_ids=(2, 0, 8, 2, 1), target_ids=(0, 9, 2, -100)),
    ]
    report = evaluate.score(examples, step=7, samples_per_task=1)
    assert report.counts == {"action_execution": 2, "captioning": 1, "contextual_routing": 1, "itm": 2,
                             "visual_grounding": 2, "vqa": 2}
    assert report.metrics["vqa"]["accuracy"] == pytest.approx((0.9 + 0.0) / 2)
    assert report.metrics["itm"]["accuracy"] == pytest.approx(0.5)
    assert report.metrics["visual_grounding"]["accuracy_iou_0.5"] == pytest.approx(0.5)
    assert report.metrics["contextual_routing"] == {"accuracy": 1.0, "macro_f1": 1.0}
    assert report.metrics["action_execution"]["exact_match"] == pytest.approx(0.5)
    assert set(report.metrics["captioning"]) == {"bleu4", "cider"}
    assert len(report.samples) == 6
    assert report.scalars()["eval/validation/vqa/accuracy"] == pytest.approx(0.45)
    assert report.scalars()["eval/validation/num_examples"] == 10.0


def test_empty_split_is_reported_not_divided(tmp_path):
    report = evaluate.score([], split="test", step=3)
    assert report.num_examples == 0 and report.metrics == {}
    paths = evaluate.write_report(report, tmp_path)
    written = json.loads(open(paths["metrics"]).read())
    assert written["num_examples"] == 0
    assert "split 'test' has no examples" in written["note"]
    assert "(no examples)" in open(paths["samples"]).read()


def save_checkpoint(directory, preset, step=3, seed=0):
    cfg = get_preset(preset)
    params = meta.unbox(init_variables(Emma(cfg), jax.random.key(seed))["params"])
    state = TrainState(step=jnp.asarray(step, jnp.int32), params=params,
                       opt_state={"count": jnp.zeros((), jnp.int32)}, rng=jnp.zeros(2, jnp.uint32))
    checkpointer = checkpoints.Checkpointer(os.path.join(directory, "checkpoints"), asynchronous=False)
    checkpointer.save(state, {"next_batch": 0}, {"model": cfg.to_dict(), "run": {}})
    checkpointer.close()


def run_launcher(*args, source="synthetic"):
    argv = [sys.executable, SCRIPT, f"--config={TINY_CONFIG}", "--config.model.preset=emma-tiny", f"--config.data.source={source}",
            "--config.data.target_length=6", "--config.data.num_validation_examples=12", *args]
    return subprocess.run(argv, capture_output=True, text=True, timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})


def test_launch_eval_writes_metrics_samples_and_tensorboard(tmp_path):
    save_checkpoint(tmp_path, "emma-tiny")
    result = run_launcher(f"--checkpoint={tmp_path}", "--num_beams=2", f"--config.compilation_cache_dir={tmp_path / 'xla'}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert any((tmp_path / "xla").iterdir())  # the config's compilation cache holds the decoder
    written = json.loads((tmp_path / "eval" / "validation_step3.json").read_text())
    assert written["num_examples"] == 12  # the filler rows of the last batch are not counted
    assert sum(written["counts"].values()) == 12
    for task, values in written["metrics"].items():
        assert values and all(0.0 <= v <= 10.0 for v in values.values()), (task, values)
    samples = (tmp_path / "eval" / "validation_step3_samples.txt").read_text()
    assert "prediction:" in samples and "input:" in samples
    assert any(name.endswith(".eval") for name in os.listdir(tmp_path / "tensorboard"))
    table = {line.split()[0]: line.split()[1] for line in result.stdout.splitlines()[2:] if line.split()[:1] in ([t] for t in written["counts"])}
    assert table == {task: str(count) for task, count in written["counts"].items()}  # the console table
    assert (tmp_path / "eval" / "validation_step3_samples.html").read_text().startswith("<!doctype html>")
    loss = json.loads((tmp_path / "eval" / "validation_step3_loss.json").read_text())  # the config's loss evaluator
    assert loss["step"] == 3 and loss["scalars"]["val/loss"] > 0
    assert set(loss["scalars"]) - {"val/loss"} == {f"val/loss/{task}" for task in written["counts"]}


def test_launch_eval_decodes_with_int8_weights_when_asked(tmp_path):
    """--weight_format=int8: every decoding evaluator runs decoding.prepare's int8 pair (the printed
    settings say so) and scores the same examples as the float one."""
    save_checkpoint(tmp_path, "emma-tiny")
    result = run_launcher(f"--checkpoint={tmp_path}", "--weight_format=int8", f"--workdir={tmp_path / 'int8'}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "'weight_format': 'int8'" in result.stdout
    written = json.loads((tmp_path / "int8" / "eval" / "validation_step3.json").read_text())
    assert written["num_examples"] == 12 and sum(written["counts"].values()) == 12


def test_launch_eval_on_generated_instances_decodes_with_the_runs_tokenizer(tmp_path):
    """The generated source: the seven tasks' validation examples, text through a tokenizer
    smaller than the model's vocabulary (ids beyond it read as <unk>)."""
    save_checkpoint(tmp_path, "emma-tiny")
    result = run_launcher(f"--checkpoint={tmp_path}", "--config.data.target_length=24", source="generated")
    assert result.returncode == 0, result.stderr[-3000:]
    written = json.loads((tmp_path / "eval" / "validation_step3.json").read_text())
    assert written["num_examples"] == sum(written["counts"].values()) > 12
    assert set(written["counts"]) <= {"mlm", "itm", "captioning", "dense_captioning", "visual_grounding", "vqa", "relation_detection"}
    assert (tmp_path / "tokenizer" / "sentencepiece.model").exists()
    samples = (tmp_path / "eval" / "validation_step3_samples.txt").read_text()
    assert "#" not in samples.split("input:", 1)[1].splitlines()[0]  # inputs shown as text, not ids


def test_launch_eval_refuses_a_checkpoint_of_another_vocabulary(tmp_path):
    save_checkpoint(tmp_path, "emma-tiny-cr")
    result = run_launcher(f"--checkpoint={tmp_path}")
    assert result.returncode != 0
    assert "word_embeddings/embedding has shape (10258, 8), the config expects (10252, 8)" in result.stderr


def tiny_run_config():
    spec = importlib.util.spec_from_file_location("tiny_config", TINY_CONFIG)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    run = module.get_config()
    run.data.target_length = 6
    run.data.num_validation_examples = 12
    return run


def test_each_example_is_evaluated_once_and_the_report_files_are_written(tmp_path):
    cfg = get_preset("emma-tiny")
    model = Emma(cfg)
    params = meta.unbox(init_variables(model, jax.random.key(0))["params"])
    run = tiny_run_config()
    shape = BatchShape(8, run.data.num_frames, run.data.num_objects, run.data.text_length, 6)
    examples = synthetic_examples(12, shape, vocab_size=cfg.vocab_size, scene_features_dim=cfg.scene_features_dim,
                                  object_features_dim=cfg.object_features_dim)
    batches = evaluate.batches_from_examples(examples, shape)
    assert [int((b["task_id"] == FILLER_TASK_ID).sum()) for b in batches] == [0, 4]
    report = evaluate.evaluate(model, params, batches, decoding.DecodingConfig(max_length=7), step=5)
    assert report.num_examples == 12
    paths = evaluate.write_report_files(report, tmp_path)
    assert sorted(paths) == ["metrics", "samples", "samples_html"]
    assert json.loads((tmp_path / "eval" / "validation_step5.json").read_text())["num_examples"] == 12
