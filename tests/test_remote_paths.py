"""A `gs://` workdir: our own run I/O goes through epath (tested on epath's mock filesystem, which
here maps `gs://bucket/...` to a local folder), and the URL reaches orbax unchanged."""

import json
from pathlib import Path

import numpy as np
import orbax.checkpoint as ocp
import pytest
from etils import epath
from etils.epath import testing as epath_testing

from emma_jax import files
from emma_jax.evaluation import evaluate
from emma_jax.training import loop
from emma_jax.training.metric_writer import MetricWriter
from emma_jax.training.pretraining_data import workdir_tokenizer
from emma_jax.training.run_config import default_config

BUCKET = "gs://bucket"
FUNCTIONS = ("copy", "exists", "glob", "isdir", "listdir", "makedirs", "mkdir", "open", "remove", "rename",
             "replace", "rmtree", "stat", "walk")


@pytest.fixture
def fake_bucket(tmp_path):
    """epath calls on `gs://bucket/x` act on `<tmp_path>/bucket/x`; returns that folder."""
    root = tmp_path / "bucket"
    root.mkdir()

    def local(path):
        text = str(path)
        return str(root / text[len(BUCKET) + 1:]) if text.startswith(BUCKET) else path

    def mapped(original, path, *args, **kwargs):
        return original(local(path), *(local(a) for a in args), **kwargs)

    with epath_testing.mock_epath(**{name: mapped for name in FUNCTIONS}):
        yield root


def test_a_url_stays_a_url_and_a_local_path_becomes_absolute(tmp_path, monkeypatch):
    assert str(files.as_path("gs://b/run")) == "gs://b/run"
    assert str(files.as_path("gs://b/run") / "checkpoints") == "gs://b/run/checkpoints"
    monkeypatch.chdir(tmp_path)
    assert str(files.as_path("runs/x")) == str(tmp_path / "runs" / "x")


def test_metrics_are_rewritten_whole_on_a_bucket_and_truncated_on_resume(fake_bucket):
    writer = MetricWriter(f"{BUCKET}/run", resume_step=0)
    for step in (1, 2, 3):
        writer.write(step, {"train/loss": float(step)})
    writer.write(3, {"val/loss": 0.5})
    writer.close()
    assert len(list((fake_bucket / "run" / "tensorboard").iterdir())) == 1  # events copied to the bucket
    lines = (fake_bucket / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x) for x in lines] == [
        {"step": 1, "train/loss": 1.0}, {"step": 2, "train/loss": 2.0}, {"step": 3, "train/loss": 3.0, "val/loss": 0.5}]
    MetricWriter(f"{BUCKET}/run", resume_step=2).close()  # a resume from step 2 drops step 3
    assert [json.loads(x)["step"] for x in (fake_bucket / "run" / "metrics.jsonl").read_text().splitlines()] == [1, 2]


def test_eval_reports_tokenizer_copies_and_set_aside_folders_land_in_the_bucket(fake_bucket):
    report = evaluate.EvalReport(split="validation", step=7, metrics={}, counts={}, samples=[])
    paths = evaluate.write_report(report, f"{BUCKET}/run")
    assert paths["metrics"] == f"{BUCKET}/run/eval/validation_step7.json"
    assert [p.name.endswith(".eval") for p in (fake_bucket / "run" / "tensorboard").iterdir()] == [True]
    assert json.loads((fake_bucket / "run" / "eval" / "validation_step7.json").read_text())["step"] == 7

    rng = np.random.default_rng(0)
    words = ["".join(rng.choice(list("abcdefghijklmnopqrstuvwxyz"), rng.integers(3, 9))) for _ in range(400)]
    lines = [" ".join(rng.choice(words, 10)) for _ in range(500)]
    trained = workdir_tokenizer(lambda: lines, f"{BUCKET}/run")
    assert (fake_bucket / "run" / "tokenizer" / "sentencepiece.model").is_file()
    again = workdir_tokenizer(lambda: pytest.fail("trained twice"), f"{BUCKET}/run")  # read back through epath
    assert again.encode(lines[0]) == trained.encode(lines[0])

    step = epath.Path(f"{BUCKET}/run/checkpoints/80")
    step.mkdir(parents=True)
    moved = files.set_aside(step, "unreadable")
    assert str(moved).startswith(f"{BUCKET}/run/checkpoints/80.unreadable-")
    assert [p.name for p in (fake_bucket / "run" / "checkpoints").iterdir()] == [moved.name]


def test_a_failed_start_on_a_bucket_removes_only_what_it_added(fake_bucket):
    (fake_bucket / "run").mkdir()
    (fake_bucket / "run" / "notes.txt").write_text("mine")
    with pytest.raises(RuntimeError), files.new_entries_removed_on_failure(epath.Path(f"{BUCKET}/run")):
        epath.Path(f"{BUCKET}/run/tokenizer").mkdir()
        raise RuntimeError("failed start")
    assert sorted(p.name for p in (fake_bucket / "run").iterdir()) == ["notes.txt"]


class _Reached(Exception):
    pass


def test_the_workdir_flag_reaches_orbax_unchanged(fake_bucket, monkeypatch):
    seen = []

    def manager(self, directory, *args, **kwargs):
        seen.append(directory)
        raise _Reached

    monkeypatch.setattr(ocp.CheckpointManager, "__init__", manager)
    config = default_config()
    config.model.overrides = {"encoder_layers": 1, "decoder_layers": 1, "attention_window": [128]}
    with pytest.raises(_Reached):
        loop.train(config, f"{BUCKET}/run")
    assert [str(d) for d in seen] == [f"{BUCKET}/run/checkpoints"]
    assert not (fake_bucket / "run").exists() and not Path("gs:").exists()


def test_the_converter_writes_to_and_reads_from_a_bucket(fake_bucket):
    pytest.importorskip("torch")
    import flax.linen as nn
    import jax

    from emma_jax.configs import EMMA_TINY
    from emma_jax.convert import original
    from emma_jax.model import Emma, init_variables

    variables = jax.tree.map(np.asarray, nn.meta.unbox(init_variables(Emma(EMMA_TINY), jax.random.PRNGKey(0))))
    out = original.export_original(variables, EMMA_TINY, f"{BUCKET}/out", formats=["hf"])
    assert str(out) == f"{BUCKET}/out"
    assert {"config.json", "model.safetensors", "pytorch_model.bin"} <= {p.name for p in (fake_bucket / "out" / "hf").iterdir()}
    init = original.load_init_checkpoint(f"{BUCKET}/out/hf")  # copied to a local folder for torch/safetensors
    assert init.source == f"{BUCKET}/out/hf" and init.config == EMMA_TINY
    np.testing.assert_array_equal(init.params["word_embeddings"]["embedding"], variables["params"]["word_embeddings"]["embedding"])
