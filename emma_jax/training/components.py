"""A run's parts, built once from its config: the model, optimizer, mesh, shardings and compiled
steps (`build`), the initial state, and a start from another run's parameters (fine-tuning)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from emma_jax import vocabulary
from emma_jax.configs import EmmaConfig
from emma_jax.data.pipeline import Batch
from emma_jax.model import Emma, Runtime, init_variables
from emma_jax.model import params as model_params
from emma_jax.training import parallel
from emma_jax.training.losses import LossTerms
from emma_jax.training.optimizer import Optimizer, make_optimizer
from emma_jax.training.run_config import model_config, optimizer_config, validate
from emma_jax.training.state import TrainState, create_train_state
from emma_jax.training.step import eval_step, train_step


def build_model(config: ml_collections.ConfigDict) -> tuple[Emma, EmmaConfig]:
    cfg = model_config(config)
    m = config.model
    runtime = Runtime(m.dtype, m.param_dtype, scan_layers=m.scan_layers, remat=m.remat, attention_impl=m.attention_impl)
    return Emma(cfg, runtime, vocab_pad_multiple=m.vocab_pad_multiple), cfg


@dataclasses.dataclass
class Setup:
    """Everything a run needs, built once from the config."""

    model: Emma
    model_config: EmmaConfig
    optimizer: Optimizer
    mesh: jax.sharding.Mesh
    state_shardings: Any  # TrainState of NamedShardings (jit mode)
    abstract_state: TrainState  # ShapeDtypeStructs with shardings: the restore target
    step_fn: Callable[[TrainState, Batch], tuple[TrainState, dict]]
    eval_fn: Callable[[Any, Batch], LossTerms]
    to_device: Callable[[Batch], Any]  # this process's rows -> the step's batch argument
    pmap: bool


def _boxed_state(model: Emma, tx, rng) -> TrainState:
    """A train state whose params and optimizer moments keep their logical-axis boxes (for eval_shape)."""
    boxed = init_variables(model, rng)["params"]
    return TrainState(step=jnp.zeros((), jnp.int32), params=boxed, opt_state=tx.init(boxed), rng=rng)


def init_state_fn(model: Emma, tx) -> Callable[[jax.Array], TrainState]:
    """seed key -> fresh TrainState: params from fold_in(key, 0), the run's RNG fold_in(key, 1)."""

    def init(key):
        params = init_variables(model, jax.random.fold_in(key, 0))["params"]
        return create_train_state(params, tx, jax.random.fold_in(key, 1))

    return init


def build(config: ml_collections.ConfigDict, devices: list[jax.Device] | None = None) -> Setup:
    """Validate the config and build the model, optimizer, mesh, shardings and compiled steps.

    `devices` (default: all) is the mesh's devices in jit mode; pmap always uses every device.
    """
    validate(config)
    model, cfg = build_model(config)
    optimizer = make_optimizer(optimizer_config(config, cfg.vocab_size))
    p, t = config.parallel, config.train
    use_pmap = p.mode == "pmap"
    mesh = parallel.create_mesh(p.data, p.model, devices)
    data_size = jax.device_count() if use_pmap else mesh.shape[parallel.DATA_AXIS]
    parallel.check_batch_size(t.batch_size, data_size, t.grad_accum_steps)
    if t.batch_size % jax.process_count():
        raise ValueError(f"batch_size {t.batch_size} is not divisible by the {jax.process_count()} processes")
    rules = parallel.logical_axis_rules(p.rules)
    key = jax.random.PRNGKey(t.seed)
    boxed = jax.eval_shape(lambda k: _boxed_state(model, optimizer.tx, k), key)
    shardings = parallel.tree_shardings(boxed, mesh, rules)
    abstract = jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), nn.meta.unbox(boxed), shardings
    )
    static = dict(model=model, optimizer=optimizer, label_smoothing=t.label_smoothing, grad_accum_steps=t.grad_accum_steps)
    eval_static = dict(model=model, label_smoothing=t.label_smoothing)
    if use_pmap:
        step_fn = parallel.pmap_step(train_step, **static)
        eval_fn = jax.pmap(functools.partial(eval_step, axis_name=parallel.PMAP_AXIS, **eval_static), axis_name=parallel.PMAP_AXIS)
        to_device = parallel.shard_for_pmap
    else:
        batch_sharding = parallel.batch_sharding(mesh)
        step_fn = jax.jit(
            functools.partial(train_step, **static),
            in_shardings=(shardings, batch_sharding),
            out_shardings=(shardings, parallel.replicated(mesh)),
            donate_argnums=(0,),
        )
        eval_fn = jax.jit(
            functools.partial(eval_step, **eval_static),
            in_shardings=(shardings.params, batch_sharding),
            out_shardings=parallel.replicated(mesh),
        )
        to_device = functools.partial(parallel.global_batch, mesh=mesh)
    return Setup(model, cfg, optimizer, mesh, shardings, abstract, step_fn, eval_fn, to_device, use_pmap)


def initial_state(setup: Setup, seed: int) -> TrainState:
    """A fresh state laid out as the step expects it (sharded on the mesh, or replicated for pmap)."""
    init = init_state_fn(setup.model, setup.optimizer.tx)
    key = jax.random.PRNGKey(seed)
    if setup.pmap:
        return parallel.replicate_state(jax.device_get(jax.jit(init)(key)))
    return jax.jit(init, out_shardings=setup.state_shardings)(key)


def host_state(setup: Setup, state: TrainState) -> TrainState:
    """The state as checkpoints hold it: one copy (the first device's under pmap)."""
    return parallel.unreplicate(state) if setup.pmap else state


def device_state(setup: Setup, state: TrainState) -> TrainState:
    return parallel.replicate_state(jax.device_get(state)) if setup.pmap else state


def restore_target(setup: Setup) -> TrainState:
    """Where a restore lands: the mesh shardings, or one host-side copy to replicate under pmap."""
    if not setup.pmap:
        return setup.abstract_state
    device = jax.local_devices()[0]
    single = jax.sharding.SingleDeviceSharding(device)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=single), setup.abstract_state)


@dataclasses.dataclass(frozen=True)
class InitParams:
    """Parameters a fresh run starts from (fine-tuning): unscanned, exactly `config.vocab_size`
    rows, with the model config they were trained with and where they came from."""

    params: Any
    config: EmmaConfig
    source: str


def architecture_differences(ours: EmmaConfig, theirs: EmmaConfig) -> list[str]:
    """`field ours vs theirs` for every config field but the vocabulary that two models differ in."""
    a, b = ours.to_dict(), theirs.to_dict()
    return [f"{k} {b.get(k)} (init) vs {a.get(k)} (this run)" for k in sorted(set(a) | set(b))
            if k != "vocab_size" and a.get(k) != b.get(k)]


def with_init_params(setup: Setup, state: TrainState, init: InitParams, seed: int) -> TrainState:
    """`state` with the parameters of another run: rows moved to this run's vocabulary by token
    (old rows bitwise, new tokens N(0, init_std), `final_logits_bias` zero), as the original's
    `resize_token_embeddings`."""
    differences = architecture_differences(setup.model_config, init.config)
    if differences:
        raise ValueError(f"init checkpoint {init.source} is another architecture: " + "; ".join(differences))
    vocab_size, multiple = setup.model_config.vocab_size, setup.model.vocab_pad_multiple
    if init.config.vocab_size == vocab_size:
        params = model_params.pad_vocabulary(init.params, vocab_size, multiple)
    else:
        target = vocabulary.variant_for_size(vocab_size)
        params, _ = model_params.resize_vocabulary(init.params, init.config, target, seed=seed, vocab_pad_multiple=multiple)
    if setup.model.runtime.scan_layers:
        params = model_params.stack_layers(params)
    model_params.check_params(params, setup.model)
    host = jax.device_get(host_state(setup, state))
    fresh = create_train_state(jax.tree.map(lambda x, t: np.asarray(x, t.dtype), params, host.params), setup.optimizer.tx, host.rng)
    if setup.pmap:
        return parallel.replicate_state(fresh)
    return jax.device_put(fresh, setup.state_shardings)

