"""Evaluate a checkpoint by generation: `python launch/eval.py --config=configs/tiny.py --checkpoint=DIR`.

DIR is a run's workdir (or its `checkpoints/` folder); its latest complete step unless
--step. Prints the per-task metrics as a table and writes `eval/<split>_step<N>.json` (the
metrics), `eval/<split>_step<N>_samples.txt` and `.html` (predictions beside their inputs; the
HTML draws grounding boxes) and TensorBoard scalars under --workdir (default: the run's
workdir). Decoding: --num_beams, --max_length (decoder length, start token included; default
the config's target length + 1), --min_length, --length_penalty. --tokenizer turns ids into text
(a tokenizer path for `load_tokenizer`; default: the run's); without one, ids are shown as `#id`.

A DTC run (`data.source` simbot or generated_simbot) is scored on its validation instructions
with emma_jax.evaluation.downstream: CR accuracy and macro F1 (first tokens forced), AE exact
match per action and per instruction (prompted with the gold past actions), VG accuracy, and
each per mission type; beams default to `downstream.num_beams`, the decoder length to
`downstream.max_target_tokens` + 1, the tokenizer to the run's.
"""

from __future__ import annotations

import logging

from absl import flags
from ml_collections import config_flags

from emma_jax import cli, files, host_memory

_CONFIG = config_flags.DEFINE_config_file("config", None, "Run config file (configs/*.py).", lock_config=True)
_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "A run's workdir or its checkpoints/ directory.")
_STEP = flags.DEFINE_integer("step", None, "Checkpoint step (default: the latest complete one).")
_WORKDIR = flags.DEFINE_string("workdir", None, "Where results go (default: the run's workdir).")
_SPLIT = flags.DEFINE_string("split", "validation", "Name of the evaluated split, used in file and metric names.")
_NUM_BEAMS = flags.DEFINE_integer("num_beams", 1, "Beam size (1: greedy).")
_MAX_LENGTH = flags.DEFINE_integer("max_length", None, "Decoder length including the start token.")
_MIN_LENGTH = flags.DEFINE_integer("min_length", 0, "Minimum decoder length (HF semantics).")
_LENGTH_PENALTY = flags.DEFINE_float("length_penalty", 1.0, "Beam score = sum log-prob / length ** penalty.")
_TOKENIZER = flags.DEFINE_string("tokenizer", None, "Tokenizer path, to show text instead of ids.")
_SAMPLES = flags.DEFINE_integer("samples_per_task", 5, "Predictions per task written to the samples file.")
flags.mark_flags_as_required(["config", "checkpoint"])


def checkpoint_paths(path: str):
    """(checkpoints directory, run workdir) of a `--checkpoint` argument, as epath.Paths."""
    path = files.as_path(path)
    if (path / "checkpoints").is_dir():
        return path / "checkpoints", path
    return path, path.parent


def main(argv) -> None:
    del argv
    cli.quiet_libraries()
    import dataclasses

    import jax.numpy as jnp

    from emma_jax import vocabulary
    from emma_jax.compilation_cache import use_compilation_cache
    from emma_jax.data.tokenizer import load_tokenizer
    from emma_jax.evaluation import evaluate
    from emma_jax.model import Emma, check_params
    from emma_jax.training import checkpoints, inputs
    from emma_jax.training.downstream_data import DOWNSTREAM_SOURCES
    from emma_jax.training.pretraining_data import run_tokenizer
    from emma_jax.training.run_config import model_config

    config = _CONFIG.value
    use_compilation_cache(config.compilation_cache_dir)
    checkpoint_dir, run_dir = checkpoint_paths(_CHECKPOINT.value)
    params, _, step = checkpoints.load_checkpoint(checkpoint_dir, step=_STEP.value)
    model_cfg = model_config(config)
    # Evaluation parameters come back unscanned with exactly vocab_size rows (load_params).
    model = Emma(model_cfg, dtype=jnp.dtype(config.model.dtype), attention_impl=config.model.attention_impl)
    check_params(params, model)

    log = logging.getLogger("emma_jax.eval")
    if config.data.source in DOWNSTREAM_SOURCES:
        report, decoding_config = _downstream_report(config, model, params, run_dir, step)
    else:
        decoding_config = _decoding_config(config.data.target_length + 1, _NUM_BEAMS.value)
        train, validation = inputs.make_datasets(config, model_cfg, run_dir)  # a generated run's tokenizer is made here
        train.close()
        variant = vocabulary.variant_for_size(model_cfg.vocab_size)
        tokenizer = load_tokenizer(_TOKENIZER.value, variant) if _TOKENIZER.value else run_tokenizer(config, run_dir, variant)
        decode_text = evaluate.ids_to_text if tokenizer is None else evaluate.tokenizer_text_decoder(tokenizer)
        log.info("decoding %d validation batches (the first compiles the decoder)", len(validation.batches))
        report = evaluate.evaluate(model, params, validation.batches, decoding_config, split=_SPLIT.value, step=step,
                                   decode_text=decode_text, references=validation.references, samples_per_task=_SAMPLES.value)
    paths = evaluate.write_report(report, _WORKDIR.value or run_dir)
    settings = {k: v for k, v in dataclasses.asdict(decoding_config).items() if k in ("max_length", "min_length", "num_beams")}
    print(f"{_SPLIT.value} split of {checkpoint_dir / str(step)}: {report.num_examples} examples, decoding {settings}")
    print(evaluate.metrics_table(report))
    print("\n".join(f"{name}: {path}" for name, path in paths.items()))


def _decoding_config(default_max_length: int, default_beams: int):
    from emma_jax.evaluation import decoding

    return decoding.DecodingConfig(
        max_length=_MAX_LENGTH.value or default_max_length, min_length=_MIN_LENGTH.value,
        num_beams=_NUM_BEAMS.value if flags.FLAGS["num_beams"].present else default_beams,
        length_penalty=_LENGTH_PENALTY.value,
    )  # fmt: skip


def _downstream_report(config, model, params, run_dir, step: int):
    """CR / AE / VG scores on the run's validation instructions: CR with its forced first tokens,
    AE prompted with the gold past actions (emma_jax.evaluation.downstream)."""
    from emma_jax.evaluation import decoding, evaluate
    from emma_jax.evaluation import downstream as ev
    from emma_jax.training.downstream_data import validation_examples

    examples, tokenizer, collate_chunk = validation_examples(config, model.config, run_dir)
    model, params = decoding.prepare(model, params)  # evaluate.decode_batches does this on the other path
    decoding_config = _decoding_config(config.downstream.max_target_tokens + 1, config.downstream.num_beams)
    first_tokens = decoding.contextual_routing_first_tokens(token_id=tokenizer.token_to_id)
    predictions = ev.predict(
        examples,
        collate_chunk,
        lambda batch, prefix, allowed: decoding.generate(
            model, params, batch, decoding_config, decoder_prefix=prefix, allowed_tokens=allowed
        ).tokens,
        evaluate.tokenizer_text_decoder(tokenizer),
        routing_allowed=decoding.allowed_token_mask(model.config.vocab_size, first_tokens),
        batch_size=config.train.batch_size,
    )
    report = ev.eval_report(predictions, examples, split=_SPLIT.value, step=step, samples_per_task=_SAMPLES.value)
    return report, decoding_config


if __name__ == "__main__":
    host_memory.restart_with_huge_pages()
    cli.run(main)
