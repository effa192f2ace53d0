"""AdamW as the original trains EMMA: decay mask, frozen entries, HF schedules, torch's numerics.

Reference §5 and §8: torch AdamW (β 0.9/0.999, ε 1e-8, weight decay 0.01) with no decay on
parameters whose name contains "bias" (EMMA's layer-norm weights ARE decayed), HF's schedules
(`get_linear_schedule_with_warmup` by default) and global-norm clipping at 1.0.
`final_logits_bias` is a buffer there, so it is never trained. The word embedding's pad row IS
trained (reference §2): `padding_idx` drops only its lookup gradient, and the tied LM head still
sends it the softmax gradient of every labelled position.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

Params = Any
DECAY_MASKS = ("original", "conventional")
SCHEDULES = ("linear", "constant", "constant_with_warmup")  # HF `get_scheduler` names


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
    schedule: str = "linear"
    clip_norm: float = 1.0
    freeze_pad_row: bool = False  # True keeps the pad row fixed; the original trains it
    pad_token_id: int = 1
    vocab_size: int | None = None  # rows of the word embedding at or beyond it are vocabulary padding

    def __post_init__(self):
        if self.decay_mask not in DECAY_MASKS:
            raise ValueError(f"decay_mask must be one of {DECAY_MASKS}, got {self.decay_mask!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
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
    """HF's schedules by name: `linear` (0 → peak over warm-up, then linearly to 0 at the end),
    `constant_with_warmup` (0 → peak over warm-up, then peak) and `constant` (peak throughout)."""
    warmup = float(resolve_warmup_steps(config.warmup_steps, config.total_steps))
    peak, total = config.peak_learning_rate, float(config.total_steps)  # floats: no int32 overflow

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        if config.schedule == "constant":
            return jnp.full_like(step, peak)
        rise = step / max(warmup, 1.0)
        after = 1.0 if config.schedule == "constant_with_warmup" else jnp.maximum(0.0, (total - step) / max(total - warmup, 1.0))
        return peak * jnp.where(step < warmup, rise, after)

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


def scale_by_adam_as_torch(b1: float, b2: float, eps: float) -> optax.GradientTransformation:
    """Adam's rescaling with torch's bias corrections: 1 − β^t to float32 precision.

    optax computes β^t in float32 and subtracts it from 1, which cancels: at β2 = 0.999 each
    update comes out 6.6e-6 (relative) small. torch takes β^t in double. −expm1(t·log β) keeps
    full float32 precision. The state is optax's `ScaleByAdamState`, so checkpoints are unchanged.
    """
    log_b1, log_b2 = math.log(b1), math.log(b2)

    def init_fn(params):
        zeros = lambda: jax.tree.map(jnp.zeros_like, params)  # noqa: E731
        return optax.ScaleByAdamState(count=jnp.zeros([], jnp.int32), mu=zeros(), nu=zeros())

    def update_fn(updates, state, params=None):
        del params
        mu = jax.tree.map(lambda m, g: b1 * m + (1 - b1) * g, state.mu, updates)
        nu = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * g * g, state.nu, updates)
        count = optax.safe_increment(state.count)
        t = count.astype(jnp.float32)
        correction1, correction2 = -jnp.expm1(t * log_b1), -jnp.expm1(t * log_b2)
        updates = jax.tree.map(lambda m, v: (m / correction1) / (jnp.sqrt(v) / jnp.sqrt(correction2) + eps), mu, nu)
        return updates, optax.ScaleByAdamState(count=count, mu=mu, nu=nu)

    return optax.GradientTransformation(init_fn, update_fn)


def adamw_as_torch(config: OptimizerConfig, schedule: optax.Schedule) -> optax.GradientTransformation:
    """torch's AdamW (decoupled decay on the `decay_mask` parameters) in optax.adamw's state layout."""
    return optax.chain(
        scale_by_adam_as_torch(config.b1, config.b2, config.eps),
        optax.add_decayed_weights(config.weight_decay, mask=lambda params: decay_mask(params, config.decay_mask)),
        optax.scale_by_learning_rate(schedule),
    )


class Optimizer(NamedTuple):
    """tx: the optax chain; schedule: step -> learning rate; trainable: grads with frozen entries zeroed."""

    tx: optax.GradientTransformation
    schedule: optax.Schedule
    trainable: Callable[[Params], Params]


def make_optimizer(config: OptimizerConfig) -> Optimizer:
    """The full chain: freeze → clip → AdamW(schedule, mask) → freeze.

    Freezing the gradient first keeps the global norm as torch computes it (the buffer, and a
    frozen pad row, have no gradient there); freezing the update last also stops weight decay on them.
    """
    freeze = zero_frozen_entries(config.vocab_size, config.pad_token_id, config.freeze_pad_row)
    schedule = learning_rate_schedule(config)
    tx = optax.chain(freeze, clip_by_global_norm_as_torch(config.clip_norm), adamw_as_torch(config, schedule), freeze)
    return Optimizer(tx, schedule, lambda grads: freeze.update(grads, optax.EmptyState())[0])
