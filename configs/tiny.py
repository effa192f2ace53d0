"""The README's quick run: emma-mini pretrained on a generated dataset, about two minutes on a
2-core CPU, its checkpoint then evaluated by generation:

    python launch/pretrain.py --config=configs/tiny.py --workdir=runs/tiny
    python launch/eval.py --config=configs/tiny.py --checkpoint=runs/tiny

The dataset (256 training and 32 validation instances, emma_jax.data.synthetic) is generated
deterministically from `data.seed`: two to four coloured objects a frame, whose region features
follow from their noun and colour, with captions, questions, region descriptions and scene
graphs that follow from those facts and the boxes, so the model has something to learn. A small
sentencepiece tokenizer is trained on its text; all seven pretraining tasks are mixed by the
capped temperature sampler, 1000 steps of 16 examples. The validation split is decoded and
scored at steps 500 and 1000; docs/training.md ("The quick run") has the figures and how these
settings were chosen.
"""

from emma_jax.training.run_config import default_config, evaluator


def get_config():
    config = default_config()
    config.model.preset = "emma-mini"
    config.data.source = "generated"
    config.data.num_examples = 256
    config.data.num_validation_examples = 32
    config.data.objects_per_frame = 4
    config.data.text_length = 32
    config.data.target_length = 16
    config.train.batch_size = 16
    config.train.num_steps = 1000
    config.train.log_every = 100
    config.train.eval_every = 500
    config.train.checkpoint_every = 500
    config.evals.generation = evaluator("generation")
    config.optimizer.peak_learning_rate = 1e-3
    config.optimizer.warmup_steps = 0.1
    return config
