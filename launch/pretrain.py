"""Pretrain or fine-tune EMMA: `python launch/pretrain.py --config=configs/tiny.py --workdir=DIR`.

Overrides: `--config.train.batch_size=64`. Fine-tuning: `--init_checkpoint=PATH` (a workdir of this
launcher, or an original checkpoint read by the converter), usually with a downstream vocabulary
(`--config.model.preset=emma-base-action`). Multi-host: `--coordinator_address=HOST:PORT --num_processes=N
--process_id=I` (jax.distributed.initialize); on TPU pods and SLURM, `--distributed` alone.
A run in an existing workdir resumes from its last complete checkpoint.
"""

from __future__ import annotations

import functools
import logging
import sys

from absl import flags
from ml_collections import config_flags

from emma_jax import cli, host_memory

_CONFIG = config_flags.DEFINE_config_file("config", None, "Run config file (configs/*.py).", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for checkpoints, logs and TensorBoard events.")
_INIT = flags.DEFINE_string(
    "init_checkpoint", None,
    "Parameters to start from (default: the config's downstream.init_checkpoint): a workdir of ours "
    "(latest step), or an original checkpoint (.ckpt, .bin, .safetensors, HF folder), e.g. what "
    "launch/convert.py writes. Rows move to this run's vocabulary by token; added tokens start fresh.",
)
_INIT_CONFIG = flags.DEFINE_string(
    "init_config", None,
    "Model config of an original --init_checkpoint when none is found beside it or in the config folder "
    "its hyper_parameters name: a config.json, a folder with one, or a preset (emma-base-combined).",
)
_UNSAFE = flags.DEFINE_bool("allow_unsafe_pickle", False,
                            "Unpickle an original --init_checkpoint fully (runs code from the file).")
_DISTRIBUTED = flags.DEFINE_bool("distributed", False, "Call jax.distributed.initialize() (auto-detected cluster).")
_COORDINATOR = flags.DEFINE_string("coordinator_address", None, "host:port of process 0, for multi-host runs.")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "Number of processes of a multi-host run.")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "This process's index in a multi-host run.")
_CPU_COLLECTIVES = flags.DEFINE_string("cpu_collectives", None, "CPU collectives across processes (e.g. gloo).")
_ALLOW_CHANGE = flags.DEFINE_list(
    "allow_config_change", [],
    "Config keys (or prefixes, e.g. model) a resumed run may change from its checkpoint's config beyond the "
    "safe ones (parallel.*, data.num_workers, train.num_steps and the log/eval/checkpoint intervals).",
)
flags.mark_flags_as_required(["config", "workdir"])


def main(argv) -> None:
    del argv
    import jax

    if _CPU_COLLECTIVES.value:
        jax.config.update("jax_cpu_collectives_implementation", _CPU_COLLECTIVES.value)
    if _COORDINATOR.value:
        jax.distributed.initialize(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
    elif _DISTRIBUTED.value:
        jax.distributed.initialize()
    cli.quiet_libraries()
    host_memory.return_memory_after_compiles()
    if jax.process_index() > 0:
        logging.getLogger("emma_jax").setLevel(logging.WARNING)

    from emma_jax.compilation_cache import use_compilation_cache
    from emma_jax.convert import load_init_checkpoint
    from emma_jax.training import loop

    config = _CONFIG.value
    use_compilation_cache(config.compilation_cache_dir)
    path = _INIT.value or config.downstream.init_checkpoint
    load_init = functools.partial(load_init_checkpoint, path, _INIT_CONFIG.value, allow_unsafe_pickle=_UNSAFE.value)
    result = loop.train(config, _WORKDIR.value, load_init=load_init if path else None,
                        allow_config_change=tuple(_ALLOW_CHANGE.value))
    if jax.process_index() == 0:
        print(_summary(result, config), flush=True)


def _summary(result, config) -> str:
    """The closing block: the run's last figures (from its metrics.jsonl) and what to run next."""
    import shlex

    from emma_jax import files
    from emma_jax.training import pretraining_data, report
    from emma_jax.training.metric_writer import METRICS_FILE, read_metrics

    workdir = files.as_path(_WORKDIR.value)
    overrides = [a for a in sys.argv[1:] if a.startswith("--config.")]
    config_file = config_flags.get_config_filename(flags.FLAGS["config"])
    evaluate = ["python", "launch/eval.py", f"--config={config_file}", f"--checkpoint={workdir}", *overrides]
    convert = ["python", "launch/convert.py", "--direction=to_original", f"--input={workdir}",
               f"--output={workdir / 'original'}"]
    generated = pretraining_data.generated_tokenizer_path(workdir)
    tokenizer = config.data.tokenizer or (generated if generated.exists() else None)
    if tokenizer:
        convert.append(f"--tokenizer={tokenizer}")
    plot = workdir / report.PLOT_FILE
    head = report.headline(step=result.step, num_steps=config.train.num_steps, start_step=result.start_step,
                           wall_s=result.wall_s, compile_s=result.compile_s, stopped_by=result.stopped_by)
    return report.summary(
        headline=head,
        figures=report.Figures.from_records(read_metrics(workdir / METRICS_FILE)),
        checkpoint=result.checkpoint,
        plot=str(plot) if plot.exists() else None,
        next_commands=[shlex.join(evaluate), shlex.join(convert) + "   # needs the torch extra"],
    )


if __name__ == "__main__":
    host_memory.restart_with_malloc_tunables()
    cli.run(main)
