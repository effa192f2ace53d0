"""The train state: parameters, optimizer state, step and the run's base RNG key."""

from __future__ import annotations

from typing import Any, Mapping

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from emma_jax.model_inputs import MODEL_INPUT_FIELDS

Params = Any


@flax.struct.dataclass
class TrainState:
    """step: () int32; rng: (2,) uint32, the same on every host; per-step keys are fold_in(rng, step)."""

    step: jax.Array
    params: Params
    opt_state: optax.OptState
    rng: jax.Array


def model_inputs(batch: Mapping[str, Any]) -> dict[str, Any]:
    """The model's keyword arguments of a batch (training-only fields dropped)."""
    return {k: batch[k] for k in MODEL_INPUT_FIELDS if k in batch}


def init_params(model: nn.Module, batch: Mapping[str, Any], rng: jax.Array) -> Params:
    """Boxed (logically partitioned) parameters of `model`, initialised on one example of `batch`."""
    example = {k: np.asarray(v)[:1] for k, v in model_inputs(batch).items()}
    return jax.jit(lambda key, inputs: model.init({"params": key}, **inputs)["params"])(rng, example)


def create_train_state(params: Params, tx: optax.GradientTransformation, rng: jax.Array) -> TrainState:
    """A fresh state at step 0 around unboxed `params`."""
    params = nn.meta.unbox(params)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rng=rng)
