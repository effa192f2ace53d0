"""metrics.jsonl and TensorBoard across restarts: one line per step, in order; a resume drops the
steps past it, a kill's cut-off line is dropped, and TensorBoard reopens with a purge step."""

import json
import struct

from tensorboardX.proto import event_pb2

from emma_jax.training.metric_writer import MetricWriter


def _events(path):
    """The Event protos of a TensorBoard event file (TFRecord framing: length, crc, data, crc)."""
    data, events, at = path.read_bytes(), [], 0
    while at < len(data):
        (length,) = struct.unpack("<Q", data[at:at + 8])
        events.append(event_pb2.Event.FromString(data[at + 12:at + 12 + length]))
        at += 12 + length + 4
    return events


def _steps(workdir):
    return [json.loads(line)["step"] for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def test_scalars_of_a_step_merge_into_one_line_and_a_resume_truncates(tmp_path):
    writer = MetricWriter(tmp_path, resume_step=0)
    for step in range(1, 6):
        writer.write(step, {"train/loss": float(step)})
        if step == 5:
            writer.write(step, {"train/learning_rate": 0.1})
            writer.write(step, {"val/loss": 2.0})
    writer.close()
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5]
    assert records[-1] == {"step": 5, "train/loss": 5.0, "train/learning_rate": 0.1, "val/loss": 2.0}

    with (tmp_path / "metrics.jsonl").open("a") as f:
        f.write('{"step": 6, "train/lo')  # a kill in the middle of a line
    writer = MetricWriter(tmp_path, resume_step=3)  # the checkpoint the run resumes from
    assert _steps(tmp_path) == [1, 2, 3]
    for step in (4, 5):
        writer.write(step, {"train/loss": 10.0 + step})
    writer.close()
    assert _steps(tmp_path) == [1, 2, 3, 4, 5]
    assert json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[3])["train/loss"] == 14.0


def test_tensorboard_reopens_with_a_purge_of_the_steps_past_the_resume(tmp_path):
    MetricWriter(tmp_path, resume_step=0).close()
    writer = MetricWriter(tmp_path, resume_step=7)
    writer.write(8, {"train/loss": 1.0})
    writer.close()
    files = sorted((tmp_path / "tensorboard").iterdir(), key=lambda p: p.stat().st_mtime_ns)
    assert len(files) == 2
    first, resumed = (_events(f) for f in files)
    assert not any(e.HasField("session_log") for e in first)
    starts = [e for e in resumed if e.HasField("session_log")]
    assert [(e.session_log.status, e.step) for e in starts] == [(event_pb2.SessionLog.START, 8)]
    assert [(e.step, v.tag, v.simple_value) for e in resumed for v in e.summary.value] == [(8, "train/loss", 1.0)]
