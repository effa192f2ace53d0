"""DTC unified recipe: one emma-base with the combined vocabulary (10259) for CR, AE and VG.

`get_config("paper")` (default): the paper's fine-tuning (10K steps, batch 256, AdamW 1e-4,
weight decay 0.01, 1K warm-up, label smoothing 0.1). `get_config("original")`: the original's
`simbot_combined.yaml` (lr 1e-4, 10% warm-up, label smoothing 0.1, batch 16 x 16 accumulation,
5 beams, 80 generated tokens, 128 text tokens, 15 frames, shuffled objects, weighted sampling
at T = 1.3; 80 epochs of 2048 batches = 10240 optimizer steps). Start from
`downstream.init_checkpoint`.

Run: `python launch/pretrain.py --config=configs/dtc_unified.py --workdir=DIR
--config.downstream.train_db=TRAIN.db --config.downstream.valid_db=VALID.db
--config.downstream.features_dir=FEATURES --config.downstream.arena_definitions=arena_definitions.json
--config.data.tokenizer=TOKENIZER --config.downstream.init_checkpoint=PRETRAINED`.
"""

import ml_collections

from emma_jax.data.tasks.downstream import downstream_settings
from emma_jax.training.run_config import default_config

RECIPES = ("paper", "original")


def get_config(recipe: str = "paper") -> ml_collections.ConfigDict:
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; expected one of {RECIPES}")
    c = default_config()
    c.model.preset = "emma-base-combined"
    c.data.source = "simbot"  # with downstream.train_db/valid_db/features_dir/arena_definitions, data.tokenizer
    c.train.num_steps, c.train.batch_size, c.train.label_smoothing = 10_000, 256, 0.1
    c.optimizer.peak_learning_rate, c.optimizer.warmup_steps, c.optimizer.weight_decay = 1e-4, 1_000, 0.01
    c.optimizer.freeze_pad_row = False
    settings = dict(
        max_text_tokens=128, max_target_tokens=128, shuffle_objects=True,
        weight_temperature=1.3, num_beams=5, max_generated_length=80,
    )  # fmt: skip
    if recipe == "original":
        c.train.num_steps, c.train.grad_accum_steps = 10_240, 16
        c.optimizer.warmup_steps = 0.1
    c.downstream.update(downstream_settings(**settings))
    return c
