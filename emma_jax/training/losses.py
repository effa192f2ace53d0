"""The training loss: token cross-entropy averaged per sequence, then over examples.

This is the original's `average_task_loss` (reference §5): each example's loss is the mean of its
own valid target tokens, and the batch loss is the mean of those per-example losses. It is
returned as a sum and a normaliser (t5x habit) so that gradient accumulation and reductions over
devices stay exact: divide once, after every part has been summed.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from emma_jax.data.batch import FILLER_TASK_ID, IGNORE_LABEL, TASK_NAMES

NUM_TASKS = len(TASK_NAMES)


class LossTerms(NamedTuple):
    """Summable parts of the loss of one batch (or batch shard).

    loss_sum: sum over counted examples of each example's mean token loss, ().
    normaliser: number of counted examples (filler rows excluded), ().
    task_loss_sum, task_count: the same split by `task_id`, (NUM_TASKS,).
    num_tokens: number of valid target tokens, ().
    """

    loss_sum: jax.Array
    normaliser: jax.Array
    task_loss_sum: jax.Array
    task_count: jax.Array
    num_tokens: jax.Array

    def mean(self) -> jax.Array:
        """The batch loss: loss_sum / normaliser (0 for a batch with nothing counted)."""
        return self.loss_sum / jnp.maximum(self.normaliser, 1.0)

    def task_means(self) -> jax.Array:
        """Per-task mean loss, (NUM_TASKS,); NaN for tasks absent from the batch."""
        return jnp.where(self.task_count > 0, self.task_loss_sum / jnp.maximum(self.task_count, 1.0), jnp.nan)


def token_cross_entropy(logits: jax.Array, labels: jax.Array, label_smoothing: float = 0.0) -> jax.Array:
    """Per-token loss (B, T) in float32 as torch's `cross_entropy(..., reduction="none")` gives it.

    With smoothing ε, torch computes (1 − ε)·(−log p_y) + ε·mean_k(−log p_k); ignored labels
    (IGNORE_LABEL) get 0. logits: (B, T, V); labels: (B, T) int.
    """
    logits = logits.astype(jnp.float32)
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    valid = labels != IGNORE_LABEL
    safe_labels = jnp.where(valid, labels, 0)
    nll = -jnp.take_along_axis(log_probs, safe_labels[..., None], axis=-1)[..., 0]
    if label_smoothing:
        smooth = -jnp.mean(log_probs, axis=-1)
        nll = (1.0 - label_smoothing) * nll + label_smoothing * smooth
    return jnp.where(valid, nll, 0.0)


def sequence_loss_terms(
    logits: jax.Array,
    labels: jax.Array,
    task_id: jax.Array | None = None,
    *,
    label_smoothing: float = 0.0,
) -> LossTerms:
    """LossTerms of a batch: per-example mean token loss, summed over counted examples.

    An example counts unless its `task_id` is FILLER_TASK_ID (−1); with `task_id=None` every
    example counts and all of them are attributed to no task. An example with no valid label
    counts with loss 0, as in the original (its divisor is max(#valid, 1e−13)).
    """
    token_loss = token_cross_entropy(logits, labels, label_smoothing)
    valid = (labels != IGNORE_LABEL).astype(jnp.float32)
    num_valid = jnp.sum(valid, axis=-1)
    example_loss = jnp.sum(token_loss, axis=-1) / jnp.maximum(num_valid, 1e-13)
    if task_id is None:
        counted = jnp.ones(labels.shape[:1], jnp.float32)
        task_one_hot = jnp.zeros(labels.shape[:1] + (NUM_TASKS,), jnp.float32)
    else:
        counted = (task_id != FILLER_TASK_ID).astype(jnp.float32)
        task_one_hot = jax.nn.one_hot(task_id, NUM_TASKS, dtype=jnp.float32)  # −1 gives a zero row
    example_loss = example_loss * counted
    return LossTerms(
        loss_sum=jnp.sum(example_loss),
        normaliser=jnp.sum(counted),
        task_loss_sum=example_loss @ task_one_hot,
        task_count=jnp.sum(task_one_hot, axis=0),
        num_tokens=jnp.sum(valid * counted[:, None]),
    )

