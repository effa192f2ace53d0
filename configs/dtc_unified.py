"""DTC unified recipe: one emma-base with the combined vocabulary (10259) for CR, AE and VG.

`get_config("paper")` (default): the paper's fine-tuning (`run_config.dtc_config`).
`get_config("original")`: the original's
`simbot_combined.yaml` (lr 1e-4, 10% warm-up, label smoothing 0.1, batch 16 x 16 accumulation,
5 beams, 80 generated tokens, 128 text tokens, 15 frames, shuffled objects, weighted sampling
at T = 1.3; 80 epochs of 2048 batches = 10240 optimizer steps). Start from
`downstream.init_checkpoint`.

Run as the README's "DTC fine-tuning" lines show (databases, features, object names, tokenizer,
`--init_checkpoint`).
"""

import ml_collections

from emma_jax.training.run_config import dtc_config


def get_config(recipe: str = "paper") -> ml_collections.ConfigDict:
    c = dtc_config(
        "emma-base-combined", recipe,
        max_text_tokens=128, max_target_tokens=128, shuffle_objects=True, weight_temperature=1.3, num_beams=5, max_generated_length=80,
    )  # fmt: skip
    if recipe == "original":
        c.train.num_steps, c.train.grad_accum_steps = 10_240, 16
        c.optimizer.warmup_steps = 0.1
    return c
