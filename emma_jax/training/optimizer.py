"""AdamW as the original trains EMMA: decay mask, frozen entries, linear warm-up and decay, clipping.

Reference §5 and §8: torch AdamW (β 0.9/0.999, ε 1e-8, weight decay 0.01) with no decay on
parameters whose name contains "bias" (EMMA's layer-norm weights ARE decayed), HF's
`get_linear_schedule_with_warmup` and global-norm clipping at 1.0. `final_logits_bias` is a
buffer there, so it is never trained; the word embedding's pad row has `padding_idx` in
pretraining (no gradient) and loses it after a vocabulary resize.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

Params = Any
DECAY_MASKS = ("original", "conventional")


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """Everything that defines the optimizer; `warmup_steps` < 1 is a fraction of `total_steps`."""

    peak_learning_rate: float = 1e-4
    total_steps: int = 100_000
    warmup_steps: float = 10_000
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.01
    decay_mask: str = "original"
    clip_norm: float = 1.0
    freeze_pad_row: bool = True
    pad_token_id: int = 1
    vocab_size: int | None = None  # rows of the word embedding at or beyond it are vocabulary padding

    def __post_init__(self):
        if self.decay_mask not in DECAY_MASKS:
            raise ValueError(f"decay_mask must be one of {DECAY_MASKS}, got {self.decay_mask!r}")
        if self.total_steps <= 0:
            raise ValueError(f"total_steps must be positive, got {self.total_steps}")
        if self.warmup_steps < 0 or resolve_warmup_steps(self.warmup_steps, self.total_steps) > self.total_steps:
            raise ValueError(f"warmup_steps {self.warmup_steps} must lie in [0, total_steps={self.total_steps}]")


def resolve_warmup_steps(warmup: float, total_steps: int) -> int:
    """Warm-up in steps: a value below 1 is a fraction of the run (as HF's float `num_warmup_steps`)."""
    if 0 < warmup < 1:
        return int(warmup * total_steps)
    return int(warmup)


def learning_rate_schedule(config: OptimizerConfig) -> optax.Schedule:
    """HF `get_linear_schedule_with_warmup`: 0 → peak over warm-up, then linearly to 0 at the end."""
    warmup = resolve_warmup_steps(config.warmup_steps, config.total_steps)
    peak, total = config.peak_learning_rate, config.total_steps

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        rise = step / max(warmup, 1)
        fall = jnp.maximum(0.0, (total - step) / max(total - warmup, 1))
        return peak * jnp.where(step < warmup, rise, fall)

    return schedule


def _path_names(path) -> tuple[str, ...]:
    return tuple(str(getattr(k, "key", getattr(k, "name", k))) for k in path)


def decay_mask(params: Params, kind: str = "original") -> Params:
    """True where weight decay applies.

    "original": every parameter except biases (a name containing "bias"); layer-norm scales are
    decayed, as in the original. "conventional": biases and layer-norm scales excluded.
    """
    if kind not in DECAY_MASKS:
        raise ValueError(f"decay_mask must be one of {DECAY_MASKS}, got {kind!r}")

    def decays(path, _) -> bool:
        name = _path_names(path)[-1]
        if "bias" in name:
            return False
        return not (kind == "conventional" and name == "scale")

    return jax.tree_util.tree_map_with_path(decays, params)


def _frozen_entries_filter(vocab_size: int | None, pad_token_id: int, freeze_pad_row: bool) -> Callable:
    """A per-leaf function (path, update) -> update with the untrainable entries set to 0."""

    def apply(path, update):
        names = _path_names(path)
        if names and names[-1] == "final_logits_bias":
            return jnp.zeros_like(update)
        if names[-2:] == ("word_embeddings", "embedding"):
            rows = jnp.arange(update.shape[0])[:, None]
            keep = jnp.ones_like(rows, dtype=bool)
            if freeze_pad_row:
                keep &= rows != pad_token_id
            if vocab_size is not None:
                keep &= rows < vocab_size
            return jnp.where(keep, update, jnp.zeros_like(update))
        return update

    return apply


def zero_frozen_entries(vocab_size: int | None, pad_token_id: int, freeze_pad_row: bool) -> optax.GradientTransformation:
    """Sets to zero the updates of `final_logits_bias`, the pad row (if frozen) and vocabulary padding."""
    apply = _frozen_entries_filter(vocab_size, pad_token_id, freeze_pad_row)

    def update_fn(updates, state, params=None):
        del params
        return jax.tree_util.tree_map_with_path(apply, updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update_fn)


def clip_by_global_norm_as_torch(max_norm: float) -> optax.GradientTransformation:
    """`torch.nn.utils.clip_grad_norm_`: every gradient times min(1, max_norm / (norm + 1e-6)).

    A multiply by one scalar, where optax's `clip_by_global_norm` divides: XLA fuses the multiply
    into the AdamW moment updates, while the divide took a pass over all gradients of its own.
    """

    def update_fn(updates, state, params=None):
        del params
        scale = jnp.minimum(1.0, max_norm / (optax.global_norm(updates) + 1e-6))
        return jax.tree_util.tree_map(lambda g: g * scale.astype(g.dtype), updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update_fn)


class Optimizer(NamedTuple):
    """tx: the optax chain; schedule: step -> learning rate; trainable: grads with frozen entries zeroed."""

    tx: optax.GradientTransformation
    schedule: optax.Schedule
    trainable: Callable[[Params], Params]


def make_optimizer(config: OptimizerConfig) -> Optimizer:
    """The full chain: freeze → clip → AdamW(schedule, mask) → freeze.

    Freezing the gradient first keeps the global norm as torch computes it (the pad row and the
    buffer have no gradient there); freezing the update last also stops weight decay on them.
    """
    freeze = zero_frozen_entries(config.vocab_size, config.pad_token_id, config.freeze_pad_row)
    schedule = learning_rate_schedule(config)
    adamw = optax.adamw(
        schedule,
        b1=config.b1,
        b2=config.b2,
        eps=config.eps,
        weight_decay=config.weight_decay,
        mask=lambda params: decay_mask(params, config.decay_mask),
    )
    tx = optax.chain(freeze, clip_by_global_norm_as_torch(config.clip_norm), adamw, freeze)
    return Optimizer(tx, schedule, lambda grads: freeze.update(grads, optax.EmptyState())[0])
