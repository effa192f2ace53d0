"""The training loop: build everything from a run config, then step, log, validate, checkpoint.

The jitted step is pure; what happens when (logging, validation, checkpoints, the NaN check) is
decided here, outside it. Only process 0 writes logs and metrics; every process saves its
shards of the checkpoint (orbax coordinates them).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import time
from typing import Any, Callable, Iterator

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from emma_jax import files, vocabulary
from emma_jax.configs import EmmaConfig
from emma_jax.data.batch import TASK_NAMES, BatchShape, EvalBatches, IndexedBatches, collate, synthetic_examples
from emma_jax.errors import RunError
from emma_jax.evaluation import decoding, evaluate
from emma_jax.model import Emma, init_variables
from emma_jax.model import params as model_params
from emma_jax.training import checkpoints, parallel, preemption, report
from emma_jax.training.downstream_data import DOWNSTREAM_SOURCES, downstream_datasets
from emma_jax.training.losses import LossTerms
from emma_jax.training.metric_writer import MetricWriter
from emma_jax.training.nlvr2_data import NLVR2_SOURCES, nlvr2_datasets
from emma_jax.training.optimizer import Optimizer, make_optimizer
from emma_jax.training.pretraining_data import pretraining_datasets, run_tokenizer
from emma_jax.training.run_config import config_changes, model_config, optimizer_config, unsafe_changes, validate
from emma_jax.training.state import TrainState, create_train_state
from emma_jax.training.step import eval_step, train_step

logger = logging.getLogger(__name__)
Batch = dict[str, np.ndarray]


class NonFiniteLossError(RunError):
    """The loss became NaN or infinite; the run stopped without saving that state."""


# --- data ------------------------------------------------------------------------------------


class SyntheticBatches(IndexedBatches):
    """Global batch k = examples [kB, (k+1)B) of a fixed generated pool (cycled); this process's rows."""

    def __init__(self, examples, shape: BatchShape, rows: slice):
        self._examples, self._shape, self._rows = examples, shape, rows

    def batch(self, k: int) -> Batch:
        size = self._shape.batch_size
        picked = [self._examples[(k * size + i) % len(self._examples)] for i in range(size)[self._rows]]
        return collate(picked, dataclasses.replace(self._shape, batch_size=len(picked)))


def make_datasets(
    config: ml_collections.ConfigDict, model_cfg: EmmaConfig, workdir: str | None = None
) -> tuple[Iterator[Batch], EvalBatches]:
    """The training stream (with `state()` / `restore()`) and the validation batches of a run."""
    d = config.data
    if d.source != "synthetic" and workdir is None:
        raise ValueError(f"data.source {d.source!r} needs the run's workdir")
    if d.source in DOWNSTREAM_SOURCES:
        rows = parallel.process_rows(config.train.batch_size)
        return downstream_datasets(config, model_cfg, workdir, rows, jax.process_index(), jax.process_count())
    if d.source in NLVR2_SOURCES:
        return nlvr2_datasets(config, workdir, parallel.process_rows(config.train.batch_size))
    if d.source != "synthetic":
        return pretraining_datasets(config, workdir, jax.process_index(), jax.process_count())
    shape = BatchShape(config.train.batch_size, d.num_frames, d.num_objects, d.text_length, d.target_length)
    kw = dict(
        vocab_size=model_cfg.vocab_size,
        scene_features_dim=model_cfg.scene_features_dim,
        object_features_dim=model_cfg.object_features_dim,
    )
    rows = parallel.process_rows(shape.batch_size)
    train = SyntheticBatches(synthetic_examples(d.num_examples, shape, seed=d.seed, **kw), shape, rows)
    val = evaluate.batches_from_examples(synthetic_examples(d.num_validation_examples, shape, seed=d.seed + 1, **kw), shape)
    return train, EvalBatches.unreferenced([{name: array[rows] for name, array in batch.items()} for batch in val])


# --- model, state and compiled steps ---------------------------------------------------------


def build_model(config: ml_collections.ConfigDict) -> tuple[Emma, EmmaConfig]:
    cfg = model_config(config)
    m = config.model
    model = Emma(
        cfg,
        dtype=jnp.dtype(m.dtype),
        param_dtype=jnp.dtype(m.param_dtype),
        scan_layers=m.scan_layers,
        remat=m.remat,
        attention_impl=m.attention_impl,
        vocab_pad_multiple=m.vocab_pad_multiple,
    )
    return model, cfg


@dataclasses.dataclass
class Setup:
    """Everything a run needs, built once from the config."""

    model: Emma
    model_config: EmmaConfig
    optimizer: Optimizer
    mesh: jax.sharding.Mesh
    state_shardings: Any  # TrainState of NamedShardings (jit mode)
    abstract_state: TrainState  # ShapeDtypeStructs with shardings: the restore target
    step_fn: Callable[[TrainState, Batch], tuple[TrainState, dict]]
    eval_fn: Callable[[Any, Batch], LossTerms]
    to_device: Callable[[Batch], Any]  # this process's rows -> the step's batch argument
    pmap: bool


def _boxed_state(model: Emma, tx, rng) -> TrainState:
    """A train state whose params and optimizer moments keep their logical-axis boxes (for eval_shape)."""
    boxed = init_variables(model, rng)["params"]
    return TrainState(step=jnp.zeros((), jnp.int32), params=boxed, opt_state=tx.init(boxed), rng=rng)


def init_state_fn(model: Emma, tx) -> Callable[[jax.Array], TrainState]:
    """seed key -> fresh TrainState: params from fold_in(key, 0), the run's RNG fold_in(key, 1)."""

    def init(key):
        params = init_variables(model, jax.random.fold_in(key, 0))["params"]
        return create_train_state(params, tx, jax.random.fold_in(key, 1))

    return init


def build(config: ml_collections.ConfigDict, devices: list[jax.Device] | None = None) -> Setup:
    """Validate the config and build the model, optimizer, mesh, shardings and compiled steps.

    `devices` (default: all) is the mesh's devices in jit mode; pmap always uses every device.
    """
    validate(config)
    model, cfg = build_model(config)
    optimizer = make_optimizer(optimizer_config(config, cfg.vocab_size))
    p, t = config.parallel, config.train
    use_pmap = p.mode == "pmap"
    mesh = parallel.create_mesh(p.data, p.model, devices)
    data_size = jax.device_count() if use_pmap else mesh.shape[parallel.DATA_AXIS]
    parallel.check_batch_size(t.batch_size, data_size, t.grad_accum_steps)
    if t.batch_size % jax.process_count():
        raise ValueError(f"batch_size {t.batch_size} is not divisible by the {jax.process_count()} processes")
    rules = parallel.logical_axis_rules(p.rules)
    key = jax.random.PRNGKey(t.seed)
    boxed = jax.eval_shape(lambda k: _boxed_state(model, optimizer.tx, k), key)
    shardings = parallel.tree_shardings(boxed, mesh, rules)
    abstract = jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), nn.meta.unbox(boxed), shardings
    )
    static = dict(model=model, optimizer=optimizer, label_smoothing=t.label_smoothing, grad_accum_steps=t.grad_accum_steps)
    eval_static = dict(model=model, label_smoothing=t.label_smoothing)
    if use_pmap:
        step_fn = parallel.pmap_step(train_step, **static)
        eval_fn = jax.pmap(functools.partial(eval_step, axis_name=parallel.PMAP_AXIS, **eval_static), axis_name=parallel.PMAP_AXIS)
        to_device = parallel.shard_for_pmap
    else:
        batch_sharding = parallel.batch_sharding(mesh)
        step_fn = jax.jit(
            functools.partial(train_step, **static),
            in_shardings=(shardings, batch_sharding),
            out_shardings=(shardings, parallel.replicated(mesh)),
            donate_argnums=(0,),
        )
        eval_fn = jax.jit(
            functools.partial(eval_step, **eval_static),
            in_shardings=(shardings.params, batch_sharding),
            out_shardings=parallel.replicated(mesh),
        )
        to_device = functools.partial(parallel.global_batch, mesh=mesh)
    return Setup(model, cfg, optimizer, mesh, shardings, abstract, step_fn, eval_fn, to_device, use_pmap)


def initial_state(setup: Setup, seed: int) -> TrainState:
    """A fresh state laid out as the step expects it (sharded on the mesh, or replicated for pmap)."""
    init = init_state_fn(setup.model, setup.optimizer.tx)
    key = jax.random.PRNGKey(seed)
    if setup.pmap:
        return parallel.replicate_state(jax.device_get(jax.jit(init)(key)))
    return jax.jit(init, out_shardings=setup.state_shardings)(key)


def host_state(setup: Setup, state: TrainState) -> TrainState:
    """The state as checkpoints hold it: one copy (the first device's under pmap)."""
    return parallel.unreplicate(state) if setup.pmap else state


def device_state(setup: Setup, state: TrainState) -> TrainState:
    return parallel.replicate_state(jax.device_get(state)) if setup.pmap else state


def restore_target(setup: Setup) -> TrainState:
    """Where a restore lands: the mesh shardings, or one host-side copy to replicate under pmap."""
    if not setup.pmap:
        return setup.abstract_state
    device = jax.local_devices()[0]
    single = jax.sharding.SingleDeviceSharding(device)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=single), setup.abstract_state)


@dataclasses.dataclass(frozen=True)
class InitParams:
    """Parameters a fresh run starts from (fine-tuning): unscanned, exactly `config.vocab_size`
    rows, with the model config they were trained with and where they came from."""

    params: Any
    config: EmmaConfig
    source: str


def architecture_differences(ours: EmmaConfig, theirs: EmmaConfig) -> list[str]:
    """`field ours vs theirs` for every config field but the vocabulary that two models differ in."""
    a, b = ours.to_dict(), theirs.to_dict()
    return [f"{k} {b.get(k)} (init) vs {a.get(k)} (this run)" for k in sorted(set(a) | set(b))
            if k != "vocab_size" and a.get(k) != b.get(k)]


def with_init_params(setup: Setup, state: TrainState, init: InitParams, seed: int) -> TrainState:
    """`state` with the parameters of another run: rows moved to this run's vocabulary by token
    (old rows bitwise, new tokens N(0, init_std), `final_logits_bias` zero), as the original's
    `resize_token_embeddings`."""
    differences = architecture_differences(setup.model_config, init.config)
    if differences:
        raise ValueError(f"init checkpoint {init.source} is another architecture: " + "; ".join(differences))
    vocab_size, multiple = setup.model_config.vocab_size, setup.model.vocab_pad_multiple
    if init.config.vocab_size == vocab_size:
        params = model_params.pad_vocabulary(init.params, vocab_size, multiple)
    else:
        target = vocabulary.variant_for_size(vocab_size)
        params, _ = model_params.resize_vocabulary(init.params, init.config, target, seed=seed, vocab_pad_multiple=multiple)
    if setup.model.scan_layers:
        params = model_params.stack_layers(params)
    model_params.check_params(params, setup.model)
    host = jax.device_get(host_state(setup, state))
    fresh = create_train_state(jax.tree.map(lambda x, t: np.asarray(x, t.dtype), params, host.params), setup.optimizer.tx, host.rng)
    if setup.pmap:
        return parallel.replicate_state(fresh)
    return jax.device_put(fresh, setup.state_shardings)


# --- metrics ---------------------------------------------------------------------------------


def task_losses(prefix: str, loss_sum: np.ndarray, count: np.ndarray) -> dict[str, float]:
    """{prefix/task: mean loss} for the tasks present."""
    return {f"{prefix}/{TASK_NAMES[i]}": float(loss_sum[i] / count[i]) for i in range(len(TASK_NAMES)) if count[i] > 0}


# The parameter norm is only logged, so the loop computes it at log time: one read of the
# parameters per log instead of one per step.
_param_norm = jax.jit(optax.global_norm)


def _first_nonfinite(steps: list[int], losses: np.ndarray) -> int | None:
    bad = np.flatnonzero(~np.isfinite(losses))
    return steps[bad[0]] if len(bad) else None


# --- the loop --------------------------------------------------------------------------------


class ConfigMismatchError(RunError):
    """A workdir's checkpoints were saved with another config than the one requested."""


def check_resumed_config(
    config: ml_collections.ConfigDict, directory: Any, allowed: tuple[str, ...], step: int, saved: dict
) -> None:
    """Refuse to resume `step` when `config` changes keys outside SAFE_TO_CHANGE and `allowed`."""
    changes = config_changes(saved.get("run", {}), config)
    refused = unsafe_changes(changes, allowed)
    if refused:
        listed = ", ".join(f"{k} {old!r} -> {new!r}" for k, (old, new) in refused.items())
        raise ConfigMismatchError(
            f"{directory} holds checkpoints (latest step {step}) of a run with another config: {listed}. "
            f"Nothing was changed. Use another --workdir, or resume with the new values: "
            f"--allow_config_change={','.join(refused)}"
        )
    for key, (old, new) in changes.items():
        logger.info("resuming with %s %r (was %r)", key, new, old)


class StepClock:
    """Wall time of one start, and the training rate measured after its first (compiling) step
    with evaluation time left out: what the progress line's steps/s and ETA use."""

    def __init__(self):
        self.started = time.perf_counter()
        self.compile_s = 0.0
        self._first: tuple[float, int] | None = None  # (time, step) when the first step finished
        self._paused_s = 0.0

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.started

    def first_step_done(self, step: int) -> None:
        now = time.perf_counter()
        self.compile_s, self._first = now - self.started, (now, step)

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        begin = time.perf_counter()
        try:
            yield
        finally:
            self._paused_s += time.perf_counter() - begin

    def steps_per_s(self, step: int) -> float | None:
        if self._first is None or step <= self._first[1]:
            return None
        return (step - self._first[1]) / max(time.perf_counter() - self._first[0] - self._paused_s, 1e-9)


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


def evaluate_loss(setup: Setup, params: Any, batches: list[Batch]) -> dict[str, float]:
    """Validation loss (and per task) over `batches`, without dropout."""
    total = None
    for batch in batches:
        terms = jax.device_get(setup.eval_fn(params, setup.to_device(batch)))
        if setup.pmap:
            terms = parallel.unreplicate(terms)
        total = terms if total is None else jax.tree.map(np.add, total, terms)
    out = {"val/loss": float(total.loss_sum / max(total.normaliser, 1.0))}
    out.update(task_losses("val/loss", total.task_loss_sum, total.task_count))
    return out


def generation_evaluator(
    config: ml_collections.ConfigDict, setup: Setup, validation: EvalBatches, workdir: Any
) -> Callable[[int, TrainState], dict[str, float]] | None:
    """`(step, state) -> scalars`: decode the validation batches, score every task and write
    `eval/validation_step<N>.*`, when `eval.generation` is on (None otherwise). Single-process
    runs only: a multi-process run warns and leaves it to launch/eval.py."""
    if not config.eval.generation:
        return None
    if jax.process_count() > 1:
        logger.warning("eval.generation runs in single-process runs only; score this run's checkpoints with launch/eval.py")
        return None
    tokenizer = run_tokenizer(config, workdir)
    decode_text = evaluate.ids_to_text if tokenizer is None else evaluate.tokenizer_text_decoder(tokenizer)
    decoding_config = decoding.DecodingConfig(max_length=config.data.target_length + 1, num_beams=config.eval.num_beams)

    def run(step: int, state: TrainState) -> dict[str, float]:
        params = jax.device_get(host_state(setup, state).params)
        result = evaluate.evaluate(setup.model, params, validation.batches, decoding_config, step=step, decode_text=decode_text,
                                   references=validation.references, samples_per_task=config.eval.samples_per_task)
        evaluate.write_report_files(result, workdir)
        return result.scalars()

    return run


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
    setup = build(config)
    t = config.train
    workdir = files.as_path(workdir)
    saved_config = {"model": setup.model_config.to_dict(), "run": json.loads(config.to_json())}
    with files.new_entries_removed_on_failure(workdir, enabled=jax.process_index() == 0):
        checkpointer = checkpoints.Checkpointer(workdir / "checkpoints", keep=t.keep_checkpoints)
        train_data = None
        try:
            check = functools.partial(check_resumed_config, config, checkpointer.directory, tuple(allow_config_change))
            restored = checkpointer.restore(restore_target(setup), check_config=check, set_aside_unreadable=True)
            checkpointer.set_aside_unfinished()
            train_data, validation = make_datasets(config, setup.model_config, workdir)
            if restored is not None:
                state = device_state(setup, restored.state)
                train_data.restore(restored.data_position)
                logger.info("resumed from step %d of %s", restored.step, checkpointer.directory)
            else:
                state = initial_state(setup, t.seed)
                if load_init is not None:
                    init = load_init()
                    state = with_init_params(setup, state, init, t.seed)
                    logger.info("initialised parameters from %s", init.source)
        except BaseException:
            if train_data is not None:
                train_data.close()
            checkpointer.close()
            raise
    step = start_step = int(jax.device_get(host_state(setup, state).step))
    writer = MetricWriter(workdir, resume_step=step)
    last_saved = restored.step if restored is not None else None
    generate = generation_evaluator(config, setup, validation, workdir)
    clock = StepClock()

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
        last = fetched[-1]
        steps_per_s = clock.steps_per_s(step)
        eta_s = None if steps_per_s is None else (t.num_steps - step) / steps_per_s
        scalars = {
            "train/learning_rate": float(last["learning_rate"]),
            "train/grad_norm": float(last["grad_norm"]),
            "train/param_norm": float(_param_norm(host_state(setup, state).params)),
            "train/target_tokens_per_step": float(np.mean([m["tokens"] for m in fetched])),
        }
        if steps_per_s is not None:
            scalars.update({"train/steps_per_s": steps_per_s, "train/examples_per_s": steps_per_s * t.batch_size,
                            "train/eta_s": eta_s})
        task_sum = sum(np.asarray(m["task_loss_sum"]) for m in fetched)
        task_count = sum(np.asarray(m["task_count"]) for m in fetched)
        scalars.update(task_losses("train/loss", task_sum, task_count))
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
                        writer.write(step, evaluate_loss(setup, state.params, validation.batches))
                        if generate is not None:
                            logger.info("step %d: decoding the validation split", step)
                            writer.write(step, generate(step, state))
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
