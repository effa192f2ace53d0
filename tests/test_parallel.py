"""One step on 1 device, with pmap on 8, and on (data, model) meshes of 8: the same numbers."""

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from emma_jax.training import components, inputs, parallel
from emma_jax.training.run_config import default_config

STEPS = 2


def _config(mode="jit", data=-1, model=1, rules="data_parallel"):
    c = default_config()
    c.model.overrides = {"encoder_layers": 1, "decoder_layers": 1, "attention_window": [128], "dropout": 0.1}
    c.model.scan_layers = True
    c.model.vocab_pad_multiple = 8
    c.data.update(num_examples=16, num_frames=2, num_objects=4, text_length=6, target_length=5)
    c.train.update(batch_size=8, num_steps=10)
    c.optimizer.update(peak_learning_rate=1e-2, warmup_steps=0)
    c.parallel.update(mode=mode, data=data, model=model, rules=rules)
    return c


def _run(config, devices=None):
    """Losses and final params (host numpy) of STEPS steps."""
    setup = components.build(config, devices)
    state = components.initial_state(setup, config.train.seed)
    data, _ = inputs.make_datasets(config, setup.model_config)
    losses = []
    for _ in range(STEPS):
        state, metrics = setup.step_fn(state, setup.to_device(next(data)))
        losses.append(float(np.asarray(metrics["loss"]).reshape(-1)[0]))
    return losses, jax.device_get(components.host_state(setup, state).params), setup


@pytest.fixture(scope="module")
def one_device():
    return _run(_config(data=1), devices=jax.devices()[:1])


@pytest.mark.parametrize(
    "variant",
    [
        dict(mode="pmap"),
        dict(data=4, model=2, rules="fsdp_tensor_parallel"),
        pytest.param(dict(data=8, rules="fsdp"), marks=pytest.mark.slow),
    ],
    ids=["pmap8", "mesh4x2", "mesh8"],
)
def test_same_loss_and_params_as_one_device(one_device, variant):
    losses_1, params_1, _ = one_device
    losses, params, setup = _run(_config(**variant))
    assert len(setup.mesh.devices.flat) == 8
    np.testing.assert_allclose(losses, losses_1, atol=1e-5, rtol=0)
    assert losses[1] != losses[0]
    flat_1 = jax.tree_util.tree_leaves_with_path(params_1)
    flat = dict((jax.tree_util.keystr(k), v) for k, v in jax.tree_util.tree_leaves_with_path(params))
    for path, value in flat_1:
        np.testing.assert_allclose(flat[jax.tree_util.keystr(path)], value, atol=1e-5, rtol=0, err_msg=jax.tree_util.keystr(path))


def test_mesh_rules_shard_parameters(one_device):
    _, _, _ = one_device
    setup = components.build(_config(data=4, model=2, rules="fsdp_tensor_parallel"))
    params = setup.state_shardings.params
    assert params["word_embeddings"]["embedding"].spec == P("model", "data")
    mu = setup.state_shardings.opt_state
    specs = {s.spec for s in jax.tree.leaves(mu)}
    assert P("model", "data") in specs  # optimizer moments follow their parameters
    assert setup.abstract_state.params["final_logits_bias"].shape == (10256,)  # 10252 padded to 8


def test_rules_and_mesh_errors():
    assert parallel.logical_axis_rules("tensor_parallel") == (("vocab", "model"), ("heads", "model"), ("mlp", "model"))
    assert parallel.logical_axis_rules([["embed", "data"], ["mlp", None]]) == (("embed", "data"), ("mlp", None))
    with pytest.raises(ValueError, match="unknown sharding rules"):
        parallel.logical_axis_rules("zero3")
    with pytest.raises(ValueError, match="mesh axes"):
        parallel.logical_axis_rules([["embed", "tensor"]])
    with pytest.raises(ValueError, match="needs 6 devices"):
        parallel.create_mesh(3, 2)
    with pytest.raises(ValueError, match="batch_size 12 is not divisible by data-parallel size 8"):
        parallel.check_batch_size(12, 8)
    mesh = parallel.create_mesh(4, 2)
    assert parallel._divisible_spec(P("model", "data"), (7, 8), mesh) == P(None, "data")


def test_batch_not_divisible_by_data_parallel_size_fails_at_build():
    config = _config(data=8)
    config.train.batch_size = 12
    with pytest.raises(ValueError, match="batch_size 12 is not divisible by data-parallel size 8"):
        components.build(config)
