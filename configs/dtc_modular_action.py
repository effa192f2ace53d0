"""DTC modular recipe, Action Execution expert (with its visual-grounding instances): emma-base
with the action vocabulary (10253, `<stop>`).

`get_config("paper")` (default): the paper's fine-tuning (`run_config.dtc_config`).
`get_config("original")`: the original's
`simbot_downstream.yaml` (lr 1e-4, 1% warm-up, label smoothing 0.1, batch 32, 5 beams, 25
generated tokens, 128 text tokens, 15 frames, action-type weighted sampling at T = 1.3; it
trains 20 epochs, here the paper's step count). Start from `downstream.init_checkpoint`.

Run as the README's "DTC fine-tuning" lines show (databases, features, object names, tokenizer,
`--init_checkpoint`).
"""

import ml_collections

from emma_jax.data.tasks.downstream import ACTION_TASK, GROUNDING_TASK
from emma_jax.training.run_config import dtc_config


def get_config(recipe: str = "paper") -> ml_collections.ConfigDict:
    c = dtc_config(
        "emma-base-action", recipe,
        tasks=(ACTION_TASK, GROUNDING_TASK), max_text_tokens=128, max_target_tokens=128, weight_temperature=1.3, num_beams=5, max_generated_length=25,
    )  # fmt: skip
    if recipe == "original":
        c.train.batch_size = 32
        c.optimizer.warmup_steps = 0.01
    return c
