"""Evaluate a checkpoint: `python launch/eval.py --config=configs/tiny.py --checkpoint=DIR`.

DIR is a run's workdir (or its `checkpoints/` folder); its latest complete step unless --step.
It runs the config's evaluators (`config.evals`, the objects the training loop runs; see
emma_jax.training.evaluators), with the data source's decoding evaluator added when the config
lists none: "generation" for the pretraining and NLVR2 sources, "dtc" for a DTC run (CR accuracy
and macro F1 with the first tokens forced, AE exact match per action and per instruction prompted
with the gold past actions, VG accuracy, each also per mission type).

Prints the validation loss and each decoding evaluator's metrics as tables, and writes
`eval/<split>_step<N>_loss.json` (the loss per task), `eval/<split>_step<N>.json` (the metrics),
`..._samples.txt` and `.html` (predictions beside their inputs; the HTML draws grounding boxes)
and TensorBoard scalars under --workdir (default: the run's workdir). --num_beams, --max_length (decoder length, start token included), --min_length,
--length_penalty, --samples_per_task and --weight_format (int8: decode with int8 weights, to see
what they change), when given, replace every decoding evaluator's setting.
--tokenizer shows generation's ids as text (default: the run's; without one, ids are `#id`).
"""

from __future__ import annotations

import dataclasses

from absl import flags
from ml_collections import config_flags

from emma_jax import cli, files, host_memory

_CONFIG = config_flags.DEFINE_config_file("config", None, "Run config file (configs/*.py).", lock_config=True)
_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "A run's workdir or its checkpoints/ directory.")
_STEP = flags.DEFINE_integer("step", None, "Checkpoint step (default: the latest complete one).")
_WORKDIR = flags.DEFINE_string("workdir", None, "Where results go (default: the run's workdir).")
_SPLIT = flags.DEFINE_string("split", "validation", "Name of the evaluated split, used in file and metric names.")
_NUM_BEAMS = flags.DEFINE_integer("num_beams", None, "Beam size (1: greedy).")
_MAX_LENGTH = flags.DEFINE_integer("max_length", None, "Decoder length including the start token.")
_MIN_LENGTH = flags.DEFINE_integer("min_length", None, "Minimum decoder length (HF semantics).")
_LENGTH_PENALTY = flags.DEFINE_float("length_penalty", None, "Beam score = sum log-prob / length ** penalty.")
_SAMPLES = flags.DEFINE_integer("samples_per_task", None, "Predictions per task written to the samples file.")
_WEIGHT_FORMAT = flags.DEFINE_enum(
    "weight_format", None, ["float", "int8"], "Decode with float or int8 weights (model.runtime.WEIGHT_FORMATS)."
)
_TOKENIZER = flags.DEFINE_string("tokenizer", None, "Tokenizer path, to show text instead of ids.")
_DECODING_FLAGS = {"num_beams": _NUM_BEAMS, "max_length": _MAX_LENGTH, "min_length": _MIN_LENGTH,
                   "length_penalty": _LENGTH_PENALTY, "samples_per_task": _SAMPLES, "weight_format": _WEIGHT_FORMAT}  # fmt: skip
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
    host_memory.return_memory_after_compiles()
    from emma_jax import vocabulary
    from emma_jax.compilation_cache import use_compilation_cache
    from emma_jax.data.tokenizer import load_tokenizer
    from emma_jax.evaluation import evaluate
    from emma_jax.model import Emma, Runtime, check_params
    from emma_jax.training import checkpoints, evaluators, inputs
    from emma_jax.training.pretraining_data import run_tokenizer
    from emma_jax.training.run_config import model_config

    config = _CONFIG.value
    use_compilation_cache(config.compilation_cache_dir)
    checkpoint_dir, run_dir = checkpoint_paths(_CHECKPOINT.value)
    params, _, step = checkpoints.load_checkpoint(checkpoint_dir, step=_STEP.value)
    model_cfg = model_config(config)
    # Evaluation parameters come back unscanned with exactly vocab_size rows (load_params).
    model = Emma(model_cfg, Runtime(config.model.dtype, attention_impl=config.model.attention_impl))
    check_params(params, model)

    train, validation = inputs.make_datasets(config, model_cfg, run_dir)  # a generated run's tokenizer is made here
    train.close()
    variant = vocabulary.variant_for_size(model_cfg.vocab_size)
    tokenizer = load_tokenizer(_TOKENIZER.value, variant) if _TOKENIZER.value else run_tokenizer(config, run_dir, variant)
    placement = evaluators.checkpoint_placement(model, config.train.label_smoothing)
    run = evaluators.make_evaluators(config, _specs(config), model=model, placement=placement, validation=validation,
                                     workdir=run_dir, split=_SPLIT.value, tokenizer=tokenizer)  # fmt: skip
    out_dir = _WORKDIR.value or run_dir
    print(f"{_SPLIT.value} split of {checkpoint_dir / str(step)}")
    for evaluator in run:
        outcome = evaluator(step, params)
        if outcome.report is None:
            path = evaluators.write_loss(outcome.scalars, out_dir, _SPLIT.value, step)
            print(f"{evaluator.name}: {evaluators.loss_line(outcome.scalars)}\n{evaluator.name}: {path}")
            continue
        paths = evaluate.write_report(outcome.report, out_dir)
        settings = {k: getattr(evaluator.decoding, k) for k in ("max_length", "min_length", "num_beams")}
        settings["weight_format"] = evaluator.weight_format
        print(f"\n{evaluator.name}: {outcome.report.num_examples} examples, decoding {settings}")
        print(evaluate.metrics_table(outcome.report))
        print("\n".join(f"{name}: {path}" for name, path in paths.items()))


def _specs(config):
    """The config's evaluators, the source's decoding one added if none decodes, with the
    decoding flags that were given applied to every decoding evaluator."""
    from emma_jax.training import evaluators
    from emma_jax.training.run_config import evaluator_specs

    specs = evaluator_specs(config)
    if not any(s.kind in evaluators.DECODING_KINDS for s in specs):
        specs.append(evaluators.source_decoding_spec(config))
    given = {name: flag.value for name, flag in _DECODING_FLAGS.items() if flag.value is not None}
    return [dataclasses.replace(s, **given) if s.kind in evaluators.DECODING_KINDS else s for s in specs]


if __name__ == "__main__":
    host_memory.restart_with_malloc_tunables()
    cli.run(main)
