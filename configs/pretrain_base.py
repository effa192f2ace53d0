"""The paper's pretraining recipe: emma-base, batch 2048, 100K steps, 10K warm-up to a peak of 1e-4.

AdamW (β 0.9/0.999, ε 1e-8, weight decay 0.01 with the original's mask), global-norm clipping 1.0,
no label smoothing, bfloat16 compute with float32 parameters, FSDP over the data axis. Batches
come in two buckets, 1 and 4 frames of 36 objects (clips of more frames need a larger bucket);
the original's `max_lang_tokens` is 512 (reference §8).

    python launch/pretrain.py --config=configs/pretrain_base.py --workdir=DIR \
        --config.data.dir=DATASET --config.data.tokenizer=TOKENIZER

DATASET is the folder `launch/build_dataset.py` wrote; TOKENIZER the released BPE folder or a
sentencepiece model (`launch/train_tokenizer.py`).
"""

from emma_jax.training.run_config import default_config


def get_config():
    config = default_config()
    config.model.preset = "emma-base"
    config.model.dtype = "bfloat16"
    config.model.scan_layers = True
    config.model.remat = True
    config.model.vocab_pad_multiple = 128
    config.data.source = "tfds"
    config.data.bucket_frames = (1, 4)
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
