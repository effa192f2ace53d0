"""One pure train step, `(state, batch) -> (state, metrics)`, for one device or many.

Written per device: with `axis_name` set (pmap, shard_map) gradients and loss terms are summed
over that axis; without it (one device, or jit over a mesh where GSPMD does the reduction) the
batch is the global one. Randomness: the dropout key is fold_in(state.rng, state.step) on every
device and the model folds it with each example's index in the global batch, so a step draws the
same numbers whatever the device count.
"""

from __future__ import annotations

from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from jax import lax

from emma_jax.training.losses import LossTerms, sequence_loss_terms
from emma_jax.training.optimizer import Optimizer
from emma_jax.training.state import TrainState, model_inputs

Batch = Mapping[str, jax.Array]


def microbatch_grads(
    model: nn.Module,
    params: Any,
    batch: Batch,
    rng: jax.Array,
    first_example_id: jax.Array | int,
    *,
    label_smoothing: float,
    grad_accum_steps: int,
) -> tuple[Any, LossTerms]:
    """Gradient of the loss *sum* and the LossTerms, accumulated over contiguous micro-batches."""
    size = batch["labels"].shape[0]
    if size % grad_accum_steps:
        raise ValueError(f"batch of {size} examples does not split into {grad_accum_steps} micro-batches")
    micro_size = size // grad_accum_steps

    def loss_fn(p, micro, ids):
        out = model.apply(
            {"params": p}, **model_inputs(micro), example_ids=ids, deterministic=False, rngs={"dropout": rng}
        )
        terms = sequence_loss_terms(out.logits, micro["labels"], micro.get("task_id"), label_smoothing=label_smoothing)
        return terms.loss_sum, terms

    grad_fn = jax.grad(loss_fn, has_aux=True)
    ids = first_example_id + jnp.arange(size, dtype=jnp.int32)
    if grad_accum_steps == 1:
        return grad_fn(params, batch, ids)

    split = lambda x: x.reshape((grad_accum_steps, micro_size) + x.shape[1:])
    micro_batches = jax.tree.map(split, (dict(batch), ids))

    def body(carry, micro):
        grads, terms = grad_fn(params, *micro)
        return jax.tree.map(jnp.add, carry, (grads, terms)), None

    zeros = jax.tree.map(jnp.zeros_like, jax.eval_shape(grad_fn, params, *jax.tree.map(lambda x: x[0], micro_batches)))
    (grads, terms), _ = lax.scan(body, zeros, micro_batches)
    return grads, terms


def train_step(
    state: TrainState,
    batch: Batch,
    *,
    model: nn.Module,
    optimizer: Optimizer,
    label_smoothing: float = 0.0,
    grad_accum_steps: int = 1,
    axis_name: str | None = None,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimizer step on `batch` (this device's shard when `axis_name` is set)."""
    rng = jax.random.fold_in(state.rng, state.step)
    local_size = batch["labels"].shape[0]
    first_id = 0 if axis_name is None else lax.axis_index(axis_name) * local_size
    grads, terms = microbatch_grads(
        model, state.params, batch, rng, first_id, label_smoothing=label_smoothing, grad_accum_steps=grad_accum_steps
    )
    if axis_name is not None:
        grads, terms = lax.psum((grads, terms), axis_name)
    grads = jax.tree.map(lambda g: g / jnp.maximum(terms.normaliser, 1.0).astype(g.dtype), grads)
    updates, opt_state = optimizer.tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {
        "loss": terms.mean(),
        "task_loss_sum": terms.task_loss_sum,
        "task_count": terms.task_count,
        "examples": terms.normaliser,
        "tokens": terms.num_tokens,
        "grad_norm": optax.global_norm(optimizer.trainable(grads)),
        "learning_rate": optimizer.schedule(state.step),
    }
    new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
    return new_state, metrics


def eval_step(
    params: Any, batch: Batch, *, model: nn.Module, label_smoothing: float = 0.0, axis_name: str | None = None
) -> LossTerms:
    """LossTerms of `batch` without dropout (validation loss)."""
    out = model.apply({"params": params}, **model_inputs(batch), deterministic=True)
    terms = sequence_loss_terms(out.logits, batch["labels"], batch.get("task_id"), label_smoothing=label_smoothing)
    return terms if axis_name is None else lax.psum(terms, axis_name)
