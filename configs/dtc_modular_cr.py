"""DTC modular recipe, Contextual Routing expert: emma-base with the CR vocabulary (10258).

`get_config("paper")` (default): the paper's fine-tuning (10K steps, batch 256, AdamW 1e-4,
weight decay 0.01, 1K warm-up, label smoothing 0.1). `get_config("original")`: the original's
`simbot_cr.yaml` (lr 5e-5, 10% warm-up, label smoothing 0.05, batch 64 x 2 accumulation,
2 beams, 8 generated tokens, 64 text tokens, intent-balanced sampling at T = 1.5; it trains
20 epochs, here the paper's step count). Start from a pretrained or converted checkpoint:
`downstream.init_checkpoint`, its vocabulary rows copied and the new token rows fresh.

Run: `python launch/pretrain.py --config=configs/dtc_modular_cr.py --workdir=DIR
--config.downstream.train_db=TRAIN.db --config.downstream.valid_db=VALID.db
--config.downstream.features_dir=FEATURES --config.downstream.arena_definitions=arena_definitions.json
--config.data.tokenizer=TOKENIZER --config.downstream.init_checkpoint=PRETRAINED`.
"""

import ml_collections

from emma_jax.data.tasks.downstream import ROUTING_TASK, downstream_settings
from emma_jax.training.run_config import default_config

RECIPES = ("paper", "original")


def get_config(recipe: str = "paper") -> ml_collections.ConfigDict:
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; expected one of {RECIPES}")
    c = default_config()
    c.model.preset = "emma-base-cr"
    c.data.source = "simbot"  # with downstream.train_db/valid_db/features_dir/arena_definitions, data.tokenizer
    c.train.num_steps, c.train.batch_size, c.train.label_smoothing = 10_000, 256, 0.1
    c.optimizer.peak_learning_rate, c.optimizer.warmup_steps, c.optimizer.weight_decay = 1e-4, 1_000, 0.01
    c.optimizer.freeze_pad_row = False  # the resized vocabulary has no padding row
    settings = dict(
        tasks=(ROUTING_TASK,), max_frames=1, max_target_tokens=16, weight_temperature=1.5, num_beams=2, max_generated_length=8,
    )  # fmt: skip
    if recipe == "original":
        c.train.batch_size, c.train.grad_accum_steps, c.train.label_smoothing = 128, 2, 0.05
        c.optimizer.peak_learning_rate, c.optimizer.warmup_steps = 5e-5, 0.1
    c.downstream.update(downstream_settings(**settings))
    return c
