"""DTC modular recipe, Action Execution expert (with its visual-grounding instances): emma-base
with the action vocabulary (10253, `<stop>`).

`get_config("paper")` (default): the paper's fine-tuning (10K steps, batch 256, AdamW 1e-4,
weight decay 0.01, 1K warm-up, label smoothing 0.1). `get_config("original")`: the original's
`simbot_downstream.yaml` (lr 1e-4, 1% warm-up, label smoothing 0.1, batch 32, 5 beams, 25
generated tokens, 128 text tokens, 15 frames, action-type weighted sampling at T = 1.3; it
trains 20 epochs, here the paper's step count). Start from `downstream.init_checkpoint`.

Run: `python launch/pretrain.py --config=configs/dtc_modular_action.py --workdir=DIR
--config.downstream.train_db=TRAIN.db --config.downstream.valid_db=VALID.db
--config.downstream.features_dir=FEATURES --config.downstream.arena_definitions=arena_definitions.json
--config.data.tokenizer=TOKENIZER --config.downstream.init_checkpoint=PRETRAINED`.
"""

import ml_collections

from emma_jax.data.tasks.downstream import ACTION_TASK, GROUNDING_TASK, downstream_settings
from emma_jax.training.run_config import default_config

RECIPES = ("paper", "original")


def get_config(recipe: str = "paper") -> ml_collections.ConfigDict:
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; expected one of {RECIPES}")
    c = default_config()
    c.model.preset = "emma-base-action"
    c.data.source = "simbot"  # with downstream.train_db/valid_db/features_dir/arena_definitions, data.tokenizer
    c.train.num_steps, c.train.batch_size, c.train.label_smoothing = 10_000, 256, 0.1
    c.optimizer.peak_learning_rate, c.optimizer.warmup_steps, c.optimizer.weight_decay = 1e-4, 1_000, 0.01
    c.optimizer.freeze_pad_row = False
    settings = dict(
        tasks=(ACTION_TASK, GROUNDING_TASK), max_text_tokens=128, max_target_tokens=128,
        weight_temperature=1.3, num_beams=5, max_generated_length=25,
    )  # fmt: skip
    if recipe == "original":
        c.train.batch_size = 32
        c.optimizer.warmup_steps = 0.01
    c.downstream.update(downstream_settings(**settings))
    return c
