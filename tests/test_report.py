"""What a run prints and draws: the progress line, the closing summary, the loss plot, and
eval's console table and HTML samples."""

from __future__ import annotations

import numpy as np

from emma_jax.evaluation import evaluate
from emma_jax.training import report

RECORDS = [
    {"step": 1, "train/loss": 9.0},
    {"step": 50, "train/loss": 4.0, "train/loss/vqa": 3.5, "train/loss/itm": 4.5, "train/learning_rate": 1e-3},
    {"step": 100, "train/loss": 2.0, "train/loss/vqa": 1.5, "train/loss/itm": 2.5, "train/learning_rate": 9e-4,
     "val/loss": 2.2, "val/loss/vqa": 1.7, "val/loss/itm": 2.7,
     "eval/validation/vqa/accuracy": 0.75, "eval/validation/itm/accuracy": 0.875, "eval/validation/num_examples": 16.0},
    {"step": 101, "train/loss": 1.9},
]


def test_durations_and_the_progress_line():
    assert [report.duration(s) for s in (3.2, 95, 4000)] == ["3s", "1m35s", "1h06m"]
    line = report.progress_line(100, 300, 1.6549, 2.2e-3, 12.1, 21.0, 17.0)
    assert line == "step 100/300  loss 1.655  lr 2.2e-03  12.1 steps/s  elapsed 21s  eta 17s"
    assert report.progress_line(1, 300, 9.0, 0.0, None, 14.0, None).endswith("elapsed 14s  eta -")
    assert len(line) < 100


def test_the_overall_train_loss_is_averaged_over_each_log_interval():
    assert report.train_loss_means(RECORDS) == [(50, 6.5), (100, 2.0)]  # step 101 is not a log step


def test_figures_are_the_last_of_each_kind():
    figures = report.Figures.from_records(RECORDS)
    assert figures.train_step == 100  # the last log step (step 101 holds only its own loss)
    assert figures.train == {"": 2.0, "vqa": 1.5, "itm": 2.5}
    assert (figures.validation_step, figures.validation) == (100, {"": 2.2, "vqa": 1.7, "itm": 2.7})
    assert figures.evaluation == {"vqa": {"accuracy": 0.75}, "itm": {"accuracy": 0.875}}


def test_the_summary_names_every_task_the_checkpoint_the_plot_and_the_next_commands():
    text = report.summary(headline="run complete: 100 steps in 21s", figures=report.Figures.from_records(RECORDS),
                          checkpoint="runs/x/checkpoints/100", plot="runs/x/loss.png",
                          next_commands=["python launch/eval.py --config=c.py --checkpoint=runs/x"])
    lines = text.splitlines()
    assert lines[0] == "run complete: 100 steps in 21s"
    vqa = next(line for line in lines if line.strip().startswith("vqa"))
    assert vqa.split() == ["vqa", "1.500", "1.700", "accuracy", "0.750"]
    assert any(line.split()[:3] == ["all", "2.000", "2.200"] for line in lines)
    assert "  checkpoint: runs/x/checkpoints/100" in lines and "  loss plot:  runs/x/loss.png" in lines
    assert lines[-2:] == ["next:", "  python launch/eval.py --config=c.py --checkpoint=runs/x"]


def test_headlines():
    done = report.headline(step=300, num_steps=300, start_step=0, wall_s=95, compile_s=12, stopped_by=None)
    assert done == "run complete: 300 steps in 1m35s (12s of it compiling the first step)"
    again = report.headline(step=300, num_steps=300, start_step=300, wall_s=1, compile_s=0, stopped_by=None)
    assert again.startswith("run already complete: step 300 of 300")
    stopped = report.headline(step=120, num_steps=300, start_step=0, wall_s=9, compile_s=3, stopped_by="SIGTERM")
    assert "stopped by SIGTERM at step 120 of 300" in stopped


def test_the_loss_plot_is_a_png(tmp_path):
    path = tmp_path / "loss.png"
    assert report.plot_losses(RECORDS, path, title="test")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert not report.plot_losses([{"step": 1, "train/learning_rate": 1.0}], tmp_path / "none.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loss.png"]  # no temporary file left


def _grounding_example() -> evaluate.DecodedExample:
    return evaluate.DecodedExample(
        task="visual_grounding", predicted_ids=(2, 0, 6, 2), target_ids=(0, 7, 2), prediction="<vis_token_2>",
        target="<vis_token_3>", input_text="Find the object: red <cup>", references={},
        predicted_box=(0.1, 0.1, 0.4, 0.5), target_box=(0.5, 0.5, 0.9, 0.8),
        frame_boxes=((0.0, 0.0, 0.2, 0.2), (0.1, 0.1, 0.4, 0.5), (0.5, 0.5, 0.9, 0.8)),
    )


def test_the_console_table_and_the_html_samples():
    result = evaluate.EvalReport("validation", 100, {"visual_grounding": {"accuracy_iou_0.5": 0.5}, "vqa": {"accuracy": 0.25}},
                                 {"visual_grounding": 2, "vqa": 4}, [_grounding_example()])
    table = evaluate.metrics_table(result).splitlines()
    assert table[0].split() == ["task", "examples", "metrics"]
    assert table[1].split() == ["visual_grounding", "2", "accuracy_iou_0.5", "0.500"]
    assert table[2].split() == ["vqa", "4", "accuracy", "0.250"]
    page = evaluate.samples_html(result)
    assert page.count("<rect") == 5  # three region boxes, the target and the prediction
    assert "red &lt;cup&gt;" in page and "<cup>" not in page  # text is escaped
    assert 'stroke="#2a2"' in page and 'stroke="#d22"' in page


def test_grounding_rows_carry_the_boxes_of_the_frame_they_point_into():
    batch = {
        "task_id": np.array([4]),
        "labels": np.array([[0, 7, 2, -100]]),
        "language_token_ids": np.array([[0, 50, 2, 1]]),
        "visual_token_ids": np.array([[5, 6, 7, 5, 1]]),
        "object_frame_tokens": np.array([[105, 105, 105, 106, 1]]),
        "object_coordinates": np.array([[[0, 0, .1, .1], [.2, .2, .3, .3], [.4, .4, .5, .5], [.6, .6, .7, .7], [0, 0, 0, 0]]]),
    }
    row = evaluate._row_example(batch, 0, np.array([[2, 0, 106, 5, 2]]), evaluate.ids_to_text, {})
    assert row.predicted_box == (0.6, 0.6, 0.7, 0.7)  # <frame_token_2> <vis_token_1>
    assert row.frame_boxes == ((0.6, 0.6, 0.7, 0.7),)  # the frame named, padding left out
    assert row.target_box == (0.4, 0.4, 0.5, 0.5)


def test_a_run_with_generation_evaluators_writes_their_figures_and_its_plot(tmp_path):
    from emma_jax.training import loop
    from emma_jax.training.metric_writer import read_metrics
    from emma_jax.training.run_config import default_config, evaluator

    config = default_config()
    config.model.overrides = {"encoder_layers": 1, "decoder_layers": 1, "attention_window": [128]}
    config.data.update(num_examples=8, num_validation_examples=6, num_frames=1, num_objects=3, text_length=5, target_length=4)
    config.train.update(num_steps=4, log_every=2, eval_every=2, checkpoint_every=4, batch_size=8)
    config.evals.generation = evaluator("generation")
    result = loop.train(config, tmp_path)
    assert (result.start_step, result.step, result.checkpoint) == (0, 4, str(tmp_path / "checkpoints" / "4"))
    records = {r["step"]: r for r in read_metrics(tmp_path / "metrics.jsonl")}
    for step in (2, 4):
        assert records[step]["eval/validation/num_examples"] == 6.0  # each example once
        assert (tmp_path / "eval" / f"validation_step{step}.json").exists()
        assert (tmp_path / "eval" / f"validation_step{step}_samples.html").exists()
    assert not any(k.startswith("eval/") for k in records[1] | records[3])
    assert (tmp_path / report.PLOT_FILE).read_bytes()[:4] == b"\x89PNG"
    figures = report.Figures.from_records(list(records.values()))
    assert figures.evaluation_step == 4 and figures.evaluation and figures.train_step == 4
