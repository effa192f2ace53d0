"""DTC modular recipe, Contextual Routing expert: emma-base with the CR vocabulary (10258).

`get_config("paper")` (default): the paper's fine-tuning (`run_config.dtc_config`).
`get_config("original")`: the original's
`simbot_cr.yaml` (lr 5e-5, 10% warm-up, label smoothing 0.05, batch 64 x 2 accumulation,
2 beams, 8 generated tokens, 64 text tokens, intent-balanced sampling at T = 1.5; it trains
20 epochs, here the paper's step count). Start from a pretrained or converted checkpoint:
`downstream.init_checkpoint`, its vocabulary rows copied and the new token rows fresh.

Run as the README's "DTC fine-tuning" lines show (databases, features, object names, tokenizer,
`--init_checkpoint`).
"""

import ml_collections

from emma_jax.data.tasks.downstream import ROUTING_TASK
from emma_jax.training.run_config import dtc_config


def get_config(recipe: str = "paper") -> ml_collections.ConfigDict:
    c = dtc_config(
        "emma-base-cr", recipe,
        tasks=(ROUTING_TASK,), max_frames=1, max_target_tokens=16, weight_temperature=1.5, num_beams=2, max_generated_length=8,
    )  # fmt: skip
    if recipe == "original":
        c.train.batch_size, c.train.grad_accum_steps, c.train.label_smoothing = 128, 2, 0.05
        c.optimizer.peak_learning_rate, c.optimizer.warmup_steps = 5e-5, 0.1
    return c
