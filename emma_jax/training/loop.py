"""The training loop: from a run config's parts (`components`) and inputs (`inputs`), step, log,
validate (`evaluators`), checkpoint.

The jitted step is pure; what happens when (logging, validation, checkpoints, the NaN check) is
decided here, outside it. Only process 0 writes logs and metrics; every process saves its
shards of the checkpoint (orbax coordinates them).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
from typing import Callable

import jax
import ml_collections
import numpy as np
import optax

from emma_jax import files
from emma_jax.errors import RunError
from emma_jax.evaluation import evaluate
from emma_jax.training import checkpoints, components, evaluators, inputs, parallel, preemption, report
from emma_jax.training.components import InitParams, device_state, host_state
from emma_jax.training.metric_writer import MetricWriter
from emma_jax.training.run_config import check_resumed_config
from emma_jax.training.state import TrainState

logger = logging.getLogger(__name__)


class NonFiniteLossError(RunError):
    """The loss became NaN or infinite; the run stopped without saving that state."""


# The parameter norm is only logged, so the loop computes it at log time: one read of the
# parameters per log instead of one per step.
_param_norm = jax.jit(optax.global_norm)


def _first_nonfinite(steps: list[int], losses: np.ndarray) -> int | None:
    bad = np.flatnonzero(~np.isfinite(losses))
    return steps[bad[0]] if len(bad) else None


@dataclasses.dataclass
class TrainResult:
    state: TrainState  # as checkpoints hold it (one copy)
    losses: dict[int, float]  # step (1-based count of updates done) -> training loss
    stopped_by: str | None = None  # the signal that stopped the run early (SIGTERM, SIGINT)
    start_step: int = 0  # the step this start resumed from (0: a fresh run)
    wall_s: float = 0.0  # this start in the loop, the last save included
    compile_s: float = 0.0  # the first step of this start, compilation included
    checkpoint: str | None = None  # the last complete checkpoint's folder

    @property
    def step(self) -> int:
        return int(jax.device_get(self.state.step))


def train(
    config: ml_collections.ConfigDict,
    workdir: files.PathLike,
    *,
    load_init: Callable[[], InitParams] | None = None,
    on_step: Callable[[int], None] | None = None,
    allow_config_change: tuple[str, ...] = (),
) -> TrainResult:
    """Train (or resume from the workdir's checkpoints) to `train.num_steps`.

    A fresh run starts from `load_init()` (e.g. `emma_jax.convert.load_init_checkpoint` of a
    path; a resumed run never calls it), else from random parameters. A resume with another
    config than the checkpoint's is refused (ConfigMismatchError) unless the changed keys are
    safe (`run_config.SAFE_TO_CHANGE`) or in `allow_config_change`. A start that fails leaves
    the workdir as it found it. SIGTERM or SIGINT stops after the current step, with a checkpoint.
    """
    setup = components.build(config)
    t = config.train
    workdir = files.as_path(workdir)
    saved_config = {"model": setup.model_config.to_dict(), "run": json.loads(config.to_json())}
    with files.new_entries_removed_on_failure(workdir, enabled=jax.process_index() == 0):
        checkpointer = checkpoints.Checkpointer(workdir / "checkpoints", keep=t.keep_checkpoints)
        train_data = None
        try:
            check = functools.partial(check_resumed_config, config, checkpointer.directory, tuple(allow_config_change))
            restored = checkpointer.restore(components.restore_target(setup), check_config=check, set_aside_unreadable=True)
            checkpointer.set_aside_unfinished()
            train_data, validation = inputs.make_datasets(config, setup.model_config, workdir)
            if restored is not None:
                state = device_state(setup, restored.state)
                train_data.restore(restored.data_position)
                logger.info("resumed from step %d of %s", restored.step, checkpointer.directory)
            else:
                state = components.initial_state(setup, t.seed)
                if load_init is not None:
                    init = load_init()
                    state = components.with_init_params(setup, state, init, t.seed)
                    logger.info("initialised parameters from %s", init.source)
        except BaseException:
            if train_data is not None:
                train_data.close()
            checkpointer.close()
            raise
    step = start_step = int(jax.device_get(host_state(setup, state).step))
    writer = MetricWriter(workdir, resume_step=step)
    last_saved = restored.step if restored is not None else None
    placement = evaluators.Placement(setup.eval_fn, setup.to_device, setup.pmap)
    run_evaluators = evaluators.training_evaluators(config, setup.model, placement, validation, workdir)
    clock = report.StepClock()

    losses: dict[int, float] = {}
    pending: list[tuple[int, dict]] = []

    def flush() -> None:
        """Fetch the pending steps' metrics, stop on a non-finite loss, write and log the last one."""
        nonlocal pending
        if not pending:
            return
        fetched = jax.device_get([m for _, m in pending])
        if setup.pmap:
            fetched = [parallel.unreplicate(m) for m in fetched]
        steps = [s for s, _ in pending]
        bad = _first_nonfinite(steps, np.array([m["loss"] for m in fetched]))
        if bad is not None:
            checkpointer.wait()
            raise NonFiniteLossError(
                f"loss is not finite at step {bad}; stopping. Last good checkpoint: "
                f"{'none' if last_saved is None else f'step {last_saved}'} in {checkpointer.directory}"
            )
        for s, m in zip(steps, fetched):
            losses[s] = float(m["loss"])
            writer.write(s, {"train/loss": losses[s]})
        steps_per_s = clock.steps_per_s(step)
        eta_s = None if steps_per_s is None else (t.num_steps - step) / steps_per_s
        scalars = report.log_step_scalars(fetched, param_norm=float(_param_norm(host_state(setup, state).params)),
                                          steps_per_s=steps_per_s, eta_s=eta_s, batch_size=t.batch_size)  # fmt: skip
        writer.write(step, scalars)
        logger.info("%s", report.progress_line(step, t.num_steps, losses[step], scalars["train/learning_rate"],
                                               steps_per_s, clock.elapsed_s(), eta_s))
        pending = []

    def plot() -> None:
        if writer.enabled:
            report.plot_losses(writer.records(), workdir / report.PLOT_FILE, title=f"{config.model.preset}, {workdir}")

    stopped_by = None
    try:
        with preemption.Watch() as watch:
            if step < t.num_steps:
                logger.info("step %d: compiling the train step (the first step includes it)", step + 1)
            while step < t.num_steps:
                state, metrics = setup.step_fn(state, setup.to_device(next(train_data)))
                step += 1
                if step == start_step + 1:
                    jax.block_until_ready(metrics)
                    clock.first_step_done(step)
                    logger.info("first step done in %s; training", report.duration(clock.compile_s))
                pending.append((step, metrics))
                stopping = watch.reached(step)
                checkpoint_now = step % t.checkpoint_every == 0 or step == t.num_steps or stopping
                logged = step % t.log_every == 0 or checkpoint_now
                evaluated = bool(t.eval_every) and (step % t.eval_every == 0 or step == t.num_steps)
                if logged:
                    flush()
                if evaluated:
                    with clock.paused():
                        for evaluator in run_evaluators:
                            outcome = evaluator(step, state.params)
                            writer.write(step, outcome.scalars)
                            if outcome.report is not None:
                                evaluate.write_report_files(outcome.report, workdir)
                if logged or evaluated:
                    writer.sync()  # this step's line is written before its checkpoint
                if evaluated:
                    plot()
                if checkpoint_now:
                    checkpointer.save(host_state(setup, state), train_data.state(), saved_config)
                    last_saved = step
                checkpointer.check_save()
                if on_step is not None:
                    on_step(step)
                if stopping:
                    stopped_by = watch.signal_name
                    break
        flush()
        checkpointer.wait()
        writer.sync()
        plot()
        if stopped_by is not None:
            logger.warning("stopped by %s at step %d of %d; checkpoint step %d saved in %s. Run the same command "
                           "again to resume.", stopped_by, step, t.num_steps, step, checkpointer.directory)
    finally:
        train_data.close()
        writer.close()
        checkpointer.close()
    checkpoint = None if last_saved is None else str(checkpointer.directory / str(last_saved))
    return TrainResult(host_state(setup, state), losses, stopped_by, start_step, clock.elapsed_s(),
                       clock.compile_s, checkpoint)
