"""The README's quick run: emma-tiny on a generated dataset, about a minute on a 2-core CPU.

python launch/pretrain.py --config=configs/tiny.py --workdir=/tmp/emma_tiny
"""

from emma_jax.training.run_config import default_config


def get_config():
    config = default_config()
    config.model.preset = "emma-tiny"
    config.model.scan_layers = True  # compiles faster on CPU
    config.data.num_examples = 32
    config.train.batch_size = 8
    config.train.num_steps = 300
    config.train.log_every = 25
    config.train.eval_every = 100
    config.train.checkpoint_every = 100
    config.optimizer.peak_learning_rate = 3e-3
    config.optimizer.warmup_steps = 0.1
    return config
