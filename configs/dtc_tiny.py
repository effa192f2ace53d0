"""A tiny DTC fine-tune (CR, AE and VG in one model) on generated SimBot instructions: 1500
steps of emma-mini, the quick run's model, in about five minutes on a 2-core CPU (measured: 282 s
with nothing else running, then 14 s for launch/eval.py; docs/downstream.md has its scores):

    python launch/pretrain.py --config=configs/dtc_tiny.py --workdir=runs/dtc_tiny

Add `--init_checkpoint=runs/tiny --config.data.tokenizer=runs/tiny/tokenizer/sentencepiece.model`
to start from the README's quick run (configs/tiny.py) with its tokenizer (vocabulary resized to the
combined variant). The instructions follow the original's database schema; their frames carry
a class pattern per object, so routing, actions and grounding can be learnt. The real recipes
are configs/dtc_modular_cr.py, dtc_modular_action.py and dtc_unified.py.
"""

from emma_jax.data.tasks.downstream import downstream_settings
from emma_jax.training.run_config import default_config


def get_config():
    config = default_config()
    config.model.preset = "emma-mini-combined"  # the quick run's model, with the combined vocabulary
    config.data.source = "generated_simbot"
    config.data.num_examples = 300
    config.data.num_validation_examples = 60
    config.train.batch_size = 16
    config.train.num_steps = 1500
    config.train.log_every = 50
    config.train.eval_every = 500
    config.train.checkpoint_every = 500
    config.optimizer.peak_learning_rate = 1e-3
    config.downstream.update(
        downstream_settings(max_frames=2, max_text_tokens=48, max_target_tokens=24, shuffle_objects=True, num_beams=1)
    )
    return config
