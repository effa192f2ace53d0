"""Orbax checkpoints: round trip, keep K, restore onto another mesh, broken steps, load_params, NaN stop."""

import logging
import os
import re
import shutil

import jax
import numpy as np
import pytest

from emma_jax.training import checkpoints, components, inputs, loop
from emma_jax.training.run_config import default_config


def _config(data=-1, model=1, rules="data_parallel", num_steps=10, mode="jit"):
    c = default_config()
    c.model.overrides = {"encoder_layers": 1, "decoder_layers": 2, "attention_window": [128]}
    c.model.scan_layers = True
    c.model.vocab_pad_multiple = 8
    c.data.update(num_examples=8, num_frames=1, num_objects=3, text_length=5, target_length=4, num_validation_examples=8)
    c.train.update(batch_size=8, num_steps=num_steps, checkpoint_every=2, log_every=1, eval_every=0)
    c.parallel.update(data=data, model=model, rules=rules, mode=mode)
    return c


def _host(tree):
    return jax.tree.map(np.asarray, jax.device_get(tree))


def _assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A fresh emma state (mesh data=8, fsdp) saved at steps 1..4 with keep=2."""
    directory = tmp_path_factory.mktemp("ckpt")
    config = _config(rules="fsdp")
    setup = components.build(config)
    state = components.initial_state(setup, seed=0)
    checkpointer = checkpoints.Checkpointer(directory, keep=2)
    for step in range(1, 5):
        state = state.replace(step=state.step * 0 + step)
        checkpointer.save(state, {"next_batch": step * 10}, {"model": setup.model_config.to_dict(), "run": {}})
    checkpointer.close()
    return directory, _host(state), setup


def test_round_trip_keeps_the_last_k(saved):
    directory, state, setup = saved
    checkpointer = checkpoints.Checkpointer(directory)
    assert checkpointer.complete_steps() == [3, 4]
    restored = checkpointer.restore(setup.abstract_state)
    assert restored.step == 4 and restored.data_position == {"next_batch": 40}
    _assert_trees_equal(_host(restored.state), state)


def test_restore_onto_another_mesh(saved):
    directory, state, _ = saved
    other = components.build(_config(data=4, model=2, rules="fsdp_tensor_parallel"))
    restored = checkpoints.Checkpointer(directory).restore(other.abstract_state)
    table = restored.state.params["word_embeddings"]["embedding"]
    assert table.sharding.spec == jax.sharding.PartitionSpec("model", "data")
    assert table.sharding.mesh.shape == {"data": 4, "model": 2}
    _assert_trees_equal(_host(restored.state), state)


def test_restore_onto_fewer_devices_and_into_pmap(saved):
    directory, state, _ = saved
    two = components.build(_config(data=2), devices=jax.devices()[:2])
    restored = checkpoints.Checkpointer(directory).restore(two.abstract_state)
    assert restored.state.params["word_embeddings"]["embedding"].sharding.mesh.shape == {"data": 2, "model": 1}
    _assert_trees_equal(_host(restored.state), state)
    pmapped = components.build(_config(mode="pmap"))
    restored = checkpoints.Checkpointer(directory).restore(components.restore_target(pmapped))
    replicated = components.device_state(pmapped, restored.state)
    assert replicated.params["final_logits_bias"].shape == (8, 10256)
    _assert_trees_equal(_host(components.host_state(pmapped, replicated)), state)


def _broken_copy(directory, tmp_path):
    """A copy of the saved steps 3 and 4 where step 4 lost its array data and a save of step 6 never finished."""
    copy = tmp_path / "ckpt"
    shutil.copytree(directory, copy)
    (copy / "6.orbax-checkpoint-tmp-1234").mkdir()
    for name in os.listdir(copy / "4" / "params"):
        if name.startswith("ocdbt") or name == "d":
            shutil.rmtree(copy / "4" / "params" / name)
    return copy


def test_readers_skip_an_unreadable_step_and_leave_the_folder_as_it_is(saved, tmp_path, caplog):
    directory, state, setup = saved
    copy = _broken_copy(directory, tmp_path)
    before = sorted(os.listdir(copy))
    with caplog.at_level(logging.WARNING):
        restored = checkpoints.Checkpointer(copy).restore(setup.abstract_state)
        loaded = checkpoints.load_checkpoint(copy)
    assert restored.step == 3 and loaded.step == 3
    assert sorted(os.listdir(copy)) == before
    assert "step 4" in caplog.text and "unreadable" in caplog.text
    with pytest.raises(checkpoints.UnreadableCheckpointError, match=r"step 4 .* is unreadable .*other steps there: \[3\]"):
        checkpoints.load_checkpoint(copy, step=4)


def test_training_sets_aside_an_unreadable_step_and_an_unfinished_save(saved, tmp_path, caplog):
    directory, state, setup = saved
    copy = _broken_copy(directory, tmp_path)
    checkpointer = checkpoints.Checkpointer(copy)
    with caplog.at_level(logging.WARNING):
        restored = checkpointer.restore(setup.abstract_state, set_aside_unreadable=True)
        checkpointer.set_aside_unfinished()
    assert restored.step == 3 and checkpointer.complete_steps() == [3]
    names = sorted(os.listdir(copy))
    assert [n for n in names if n.isdigit()] == ["3"]
    assert any(re.fullmatch(r"4\.unreadable-\d{8}T\d{6}Z", n) for n in names), names
    assert any(re.fullmatch(r"6\.orbax-checkpoint-tmp-1234\.unfinished-\d{8}T\d{6}Z", n) for n in names), names
    assert "set aside as 4.unreadable-" in caplog.text and "step 6" in caplog.text
    checkpointer.save(jax.tree.map(np.asarray, restored.state).replace(step=np.asarray(4)), {"next_batch": 0}, {"run": {}})
    checkpointer.close()  # step 4 can be saved again: the unreadable folder is out of the way
    assert checkpoints.Checkpointer(copy).complete_steps() == [3, 4]


def test_a_step_of_another_model_is_an_error_not_a_corrupt_step(saved, tmp_path):
    directory, state, _ = saved
    other = _config()  # one more encoder layer
    other.model.overrides = {**other.model.overrides, "encoder_layers": 2, "attention_window": [128, 128]}
    wider = components.build(other)
    with pytest.raises(checkpoints.CheckpointShapeError, match=r"step 4 .* another model's parameters \(encoder/layers/.*saved \(1,"):
        checkpoints.Checkpointer(directory).restore(wider.abstract_state, set_aside_unreadable=True)
    assert sorted(os.listdir(directory)) == ["3", "4"]


def test_load_params_strips_vocabulary_padding_and_unstacks_layers(saved):
    directory, state, setup = saved
    params, model_config = checkpoints.load_params(directory)
    assert model_config == setup.model_config
    assert params["word_embeddings"]["embedding"].shape == (10252, model_config.d_model)
    assert params["final_logits_bias"].shape == (10252,)
    assert "layers" not in params["decoder"] and set(k for k in params["decoder"] if k.startswith("layers_")) == {"layers_0", "layers_1"}
    np.testing.assert_array_equal(
        params["decoder"]["layers_1"]["fc1"]["kernel"], state.params["decoder"]["layers"]["fc1"]["kernel"][1]
    )
    np.testing.assert_array_equal(params["word_embeddings"]["embedding"], state.params["word_embeddings"]["embedding"][:10252])
    older, _ = checkpoints.load_params(directory, step=3)
    with pytest.raises(FileNotFoundError, match="no checkpoint step 1"):
        checkpoints.load_params(directory, step=1)
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        checkpoints.load_params(directory / "missing")


def test_nan_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    clean = inputs.SyntheticBatches.batch

    def poisoned(self, k):
        batch = clean(self, k)
        if k == 4:  # the batch of step 5
            batch["scene_features"][0, 0, 0] = np.nan
        return batch

    monkeypatch.setattr(inputs.SyntheticBatches, "batch", poisoned)
    with pytest.raises(loop.NonFiniteLossError, match=r"not finite at step 5; stopping\. Last good checkpoint: step 4"):
        loop.train(_config(num_steps=8), str(tmp_path))
    assert checkpoints.Checkpointer(tmp_path / "checkpoints").complete_steps() == [2, 4]


def test_a_relative_directory_is_taken_from_the_working_directory(tmp_path, monkeypatch):
    """`--workdir=runs/x` must work: orbax itself refuses relative paths."""
    monkeypatch.chdir(tmp_path)
    from emma_jax.training.state import TrainState

    checkpointer = checkpoints.Checkpointer("runs/x/checkpoints", asynchronous=False)
    state = TrainState(step=jax.numpy.asarray(1), params={"w": np.ones(3, np.float32)}, opt_state={}, rng=np.zeros(2, np.uint32))
    checkpointer.save(state, {"next_batch": 1}, {"model": {}, "run": {}})
    assert checkpointer.complete_steps() == [1]
    assert (tmp_path / "runs" / "x" / "checkpoints" / "1").is_dir()
    checkpointer.close()
