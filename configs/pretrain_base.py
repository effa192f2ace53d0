"""The paper's pretraining recipe: emma-base, batch 2048, 100K steps, 10K warm-up to a peak of 1e-4.

AdamW (β 0.9/0.999, ε 1e-8, weight decay 0.01 with the original's mask), global-norm clipping 1.0,
no label smoothing, bfloat16 compute with float32 parameters, FSDP over the data axis. The
sequence sizes are a bucket for up to 4 frames of 36 objects; the original's `max_lang_tokens`
is 512 (reference §8).
"""

from emma_jax.training.run_config import default_config


def get_config():
    config = default_config()
    config.model.preset = "emma-base"
    config.model.dtype = "bfloat16"
    config.model.scan_layers = True
    config.model.remat = True
    config.model.vocab_pad_multiple = 128
    config.data.num_frames = 4
    config.data.num_objects = 144
    config.data.text_length = 512
    config.data.target_length = 128
    config.train.batch_size = 2048
    config.train.num_steps = 100_000
    config.train.log_every = 100
    config.train.eval_every = 5_000
    config.train.checkpoint_every = 5_000
    config.train.keep_checkpoints = 5
    config.optimizer.peak_learning_rate = 1e-4
    config.optimizer.warmup_steps = 10_000
    config.parallel.rules = "fsdp"
    return config
