"""The loop on the real pretraining path: generated instances, the seven tasks, the sampler."""

import pytest

from emma_jax.training import checkpoints, loop
from emma_jax.training.run_config import default_config

STEPS = 4


def generated_config(num_steps: int):
    c = default_config()
    c.model.overrides = {"encoder_layers": 1, "decoder_layers": 1, "attention_window": [128]}
    c.data.update(source="generated", num_examples=12, num_validation_examples=4, objects_per_frame=4, text_length=40, target_length=24)
    c.train.update(batch_size=8, num_steps=num_steps, log_every=1, checkpoint_every=2, eval_every=2)
    c.optimizer.update(peak_learning_rate=1e-2, warmup_steps=0, schedule_steps=STEPS)  # one schedule for both runs
    return c


def test_generated_source_trains_and_resumes_on_the_same_sequence(tmp_path):
    straight = loop.train(generated_config(STEPS), str(tmp_path / "straight"))
    half = loop.train(generated_config(STEPS // 2), str(tmp_path / "resumed"))
    resumed = loop.train(generated_config(STEPS), str(tmp_path / "resumed"))
    assert sorted(straight.losses) == list(range(1, STEPS + 1))
    curve = {**half.losses, **resumed.losses}
    assert [curve[s] for s in sorted(curve)] == [straight.losses[s] for s in sorted(straight.losses)]
    assert (tmp_path / "straight" / "tokenizer" / "sentencepiece.model").exists()
    metrics = [line for line in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines() if "val/loss" in line]
    assert metrics, "validation loss was not written"
    params, model_config = checkpoints.load_params(tmp_path / "straight")  # a workdir is enough
    assert params["word_embeddings"]["embedding"].shape[0] == model_config.vocab_size


def test_tfds_source_needs_a_directory_and_a_tokenizer(tmp_path):
    c = generated_config(1)
    c.data.source = "tfds"
    with pytest.raises(ValueError, match="needs data.dir"):
        loop.train(c, str(tmp_path))
