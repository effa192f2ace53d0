"""The README's quick run: emma-tiny pretrained on a generated dataset, about a minute on a 2-core CPU.

    python launch/pretrain.py --config=configs/tiny.py --workdir=runs/tiny

The dataset (64 instances with captions, QA pairs, regions and scene graphs over random region
features) and a small sentencepiece tokenizer are generated deterministically from
`data.seed`; all seven pretraining tasks are mixed by the capped temperature sampler.
"""

from emma_jax.training.run_config import default_config


def get_config():
    config = default_config()
    config.model.preset = "emma-tiny"
    config.model.scan_layers = True  # compiles faster on CPU
    config.data.source = "generated"
    config.data.num_examples = 64
    config.data.num_validation_examples = 16
    config.data.objects_per_frame = 8
    config.data.text_length = 40
    config.data.target_length = 24
    config.train.batch_size = 8
    config.train.num_steps = 300
    config.train.log_every = 25
    config.train.eval_every = 100
    config.train.checkpoint_every = 100
    config.optimizer.peak_learning_rate = 3e-3
    config.optimizer.warmup_steps = 0.1
    return config
