"""Orbax checkpoints of a run, and `load_params`, the one way to read parameters back.

A step directory holds four items: `params`, `state` (optimizer state, step, RNG key), `data`
(the data/sampler position, JSON) and `config` (the model and run configuration, JSON). Saves
are asynchronous; the last `keep` steps are kept. Restores go against an abstract tree that
carries the target shardings, so a run resumes on another mesh or device count.

Nothing is deleted but the manager's own keep-N rotation. A training run sets aside (renames,
`80.unreadable-<utc>`) a step it cannot read and a save that never finished
(`80.orbax-checkpoint-tmp` -> `80.unfinished-<utc>`), then resumes from the last good step;
readers (`load_params`, eval) fall back to it without touching the folder. A step whose arrays
have other shapes than the run's model is another run's, not a corrupt one: that is an error.
"""

from __future__ import annotations

import logging
import re
from typing import Any, Callable, Mapping, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
from jax.experimental import multihost_utils

from emma_jax import files
from emma_jax.configs import EmmaConfig
from emma_jax.errors import RunError
from emma_jax.model.params import strip_vocabulary_padding, unstack_layers
from emma_jax.training.state import TrainState

_UNFINISHED_SAVE = re.compile(r"^(\d+)\.orbax-checkpoint-tmp")
logger = logging.getLogger(__name__)


class CheckpointShapeError(RunError):
    """A saved step holds arrays of other shapes or names than the run's model: another run's step."""


class CheckpointSaveError(RunError):
    """An asynchronous save failed (disk full, permissions, ...); the run stops at once."""


class UnreadableCheckpointError(RunError):
    """The requested step cannot be read."""


class Restored(NamedTuple):
    state: TrainState
    data_position: dict[str, Any]
    step: int


def _restore_args(abstract_tree: Any) -> Any:
    return ocp.checkpoint_utils.construct_restore_args(abstract_tree)


def _short(error: BaseException) -> str:
    text = f"{type(error).__name__}: {error}".split("\n")[0]
    return text if len(text) < 300 else text[:300] + "…"


def _shapes(tree: Any) -> dict[str, tuple[int, ...]]:
    """{'/'-joined key path: shape} of the array leaves of a params tree or its saved metadata."""
    leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: hasattr(x, "shape"))[0]
    return {"/".join(str(getattr(k, "key", k)) for k in path): tuple(leaf.shape) for path, leaf in leaves}


def shape_differences(saved: Mapping[str, tuple], wanted: Mapping[str, tuple], limit: int = 4) -> list[str]:
    """Readable differences between two {path: shape} maps (at most `limit`, then a count)."""
    lines = [f"{k}: saved {saved.get(k, 'absent')} vs this run {wanted.get(k, 'absent')}"
             for k in sorted(set(saved) | set(wanted)) if saved.get(k) != wanted.get(k)]
    return lines[:limit] + ([f"and {len(lines) - limit} more"] if len(lines) > limit else [])


class Checkpointer:
    """A CheckpointManager over `directory` for TrainStates with their data position and config."""

    def __init__(self, directory: files.PathLike, *, keep: int = 3, asynchronous: bool = True):
        self.directory = files.as_path(directory)  # orbax refuses relative paths; URLs stay URLs
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=asynchronous)
        handlers = {
            "params": ocp.PyTreeCheckpointHandler(),
            "state": ocp.PyTreeCheckpointHandler(),
            "data": ocp.JsonCheckpointHandler(),
            "config": ocp.JsonCheckpointHandler(),
        }
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)
        self._saving: int | None = None  # the step of a save that may still be in flight
        self._failed = False

    # --- saving ---

    def save(self, state: TrainState, data_position: Mapping[str, Any], config: Mapping[str, Any]) -> None:
        """Start saving `state` at its step (asynchronously); every process must call this.

        Waits for the previous save (orbax would); its failure, or one in this save's synchronous
        part, raises CheckpointSaveError.
        """
        self.wait()
        step = int(jax.device_get(state.step))
        args = ocp.args.Composite(
            params=ocp.args.PyTreeSave(state.params),
            state=ocp.args.PyTreeSave({"opt_state": state.opt_state, "step": state.step, "rng": state.rng}),
            data=ocp.args.JsonSave(dict(data_position)),
            config=ocp.args.JsonSave(dict(config)),
        )
        self._saving = step
        try:
            self._manager.save(step, args=args, force=True)
        except Exception as error:
            self._save_failed(error)

    def check_save(self) -> None:
        """Raise CheckpointSaveError if the last save has finished and failed (cheap: call every step)."""
        if self._saving is not None and not self._manager.is_saving_in_progress():
            self._finish_save()

    def wait(self) -> None:
        """Block until pending asynchronous saves are on disk; raise CheckpointSaveError if one failed."""
        if self._saving is not None:
            self._finish_save()

    def _finish_save(self) -> None:
        try:
            self._manager.wait_until_finished()
        except Exception as error:
            self._save_failed(error)
        self._saving = None

    def _save_failed(self, error: Exception) -> None:
        step, self._saving, self._failed = self._saving, None, True
        done = [s for s in self.complete_steps(reload=True) if s != step]
        last = f"step {done[-1]}" if done else "none"
        raise CheckpointSaveError(
            f"saving checkpoint step {step} in {self.directory} failed: {_cause(error)}. "
            f"Last complete checkpoint: {last}. The run stopped; free space or fix the cause, then rerun "
            "the same command to resume."
        ) from error

    # --- reading ---

    def complete_steps(self, *, reload: bool = False) -> list[int]:
        """Finished steps, ascending."""
        if reload:
            self._manager.reload()
        return sorted(self._manager.all_steps())

    def unfinished_saves(self) -> list[epath.Path]:
        """Step folders of saves that never finished (a kill or a failure while writing)."""
        if not self.directory.is_dir():
            return []
        return sorted(p for p in self.directory.iterdir() if _UNFINISHED_SAVE.match(p.name))

    def set_aside_unfinished(self) -> None:
        """Rename every unfinished save `<step>.unfinished-<utc>` (process 0), with a warning."""
        if jax.process_index() == 0:
            for path in self.unfinished_saves():
                step = _UNFINISHED_SAVE.match(path.name).group(1)
                logger.warning("checkpoint step %s in %s never finished saving; set aside as %s",
                               step, self.directory, files.set_aside(path, "unfinished").name)
        _barrier("set aside unfinished checkpoint saves")

    def restore(
        self,
        abstract_state: TrainState,
        step: int | None = None,
        *,
        check_config: Callable[[int, dict[str, Any]], None] | None = None,
        set_aside_unreadable: bool = False,
    ) -> Restored | None:
        """The state at `step` (default: the latest readable step) laid out as `abstract_state`.

        `abstract_state` leaves are jax.ShapeDtypeStruct with `.sharding` set. `check_config(step,
        saved config)` runs first and may raise to refuse the step. A step of other shapes raises
        CheckpointShapeError. An unreadable step is skipped with a warning, and renamed aside when
        `set_aside_unreadable` (training). Returns None when no step is readable.
        """
        if step is not None:
            return self._restore_step(abstract_state, step, check_config)
        for candidate in reversed(self.complete_steps()):
            try:
                restored, error = self._restore_step(abstract_state, candidate, check_config), None
            except RunError:  # the same on every process: they all read the same config and shapes
                raise
            except Exception as e:  # an unreadable step: fall back to the one before it
                restored, error = None, e
            # Each process reads only its own shards: a step counts as readable only if every process read it.
            if _on_every_process(error is None):
                return restored
            self._unreadable(candidate, error or RuntimeError("unreadable on another process"), set_aside_unreadable)
        return None

    def _unreadable(self, step: int, error: Exception, set_aside: bool) -> None:
        if not set_aside:
            logger.warning("checkpoint step %d in %s is unreadable (%s); trying an earlier step",
                           step, self.directory, _short(error))
            return
        if jax.process_index() == 0:
            moved = files.set_aside(self.directory / str(step), "unreadable")
            logger.warning("checkpoint step %d in %s is unreadable (%s); set aside as %s, resuming from an "
                           "earlier step", step, self.directory, _short(error), moved.name)
        _barrier(f"set aside unreadable checkpoint step {step}")
        self._manager.reload()

    def _restore_step(self, abstract_state: TrainState, step: int, check_config) -> Restored:
        if check_config is not None:
            check_config(step, self.read_config(step))
        self.check_shapes(abstract_state.params, step)
        rest = {"opt_state": abstract_state.opt_state, "step": abstract_state.step, "rng": abstract_state.rng}
        restored = self._manager.restore(
            step,
            args=ocp.args.Composite(
                params=ocp.args.PyTreeRestore(item=abstract_state.params, restore_args=_restore_args(abstract_state.params)),
                state=ocp.args.PyTreeRestore(item=rest, restore_args=_restore_args(rest)),
                data=ocp.args.JsonRestore(),
            ),
        )
        state = TrainState(
            step=restored.state["step"], params=restored.params,
            opt_state=restored.state["opt_state"], rng=restored.state["rng"],
        )
        return Restored(state, dict(restored.data), step)

    def _saved_params_tree(self, step: int) -> Any:
        metadata = self._manager.item_metadata(step)["params"]
        return getattr(metadata, "tree", metadata)

    def check_shapes(self, abstract_params: Any, step: int) -> None:
        """Raise CheckpointShapeError if `step`'s params differ from `abstract_params` in names or shapes."""
        differences = shape_differences(_shapes(self._saved_params_tree(step)), _shapes(abstract_params))
        if differences:
            raise CheckpointShapeError(
                f"checkpoint step {step} in {self.directory} holds another model's parameters ("
                + "; ".join(differences) + "). It is not corrupt and was left as it is: train this model "
                "in another --workdir."
            )

    def read_config(self, step: int) -> dict[str, Any]:
        return dict(self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore())).config)

    def read_params(self, step: int) -> Any:
        """The params item of `step` as host numpy arrays, in the saved layout (any topology)."""
        host = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])
        args = jax.tree.map(lambda _: ocp.ArrayRestoreArgs(sharding=host), self._saved_params_tree(step))
        params = self._manager.restore(step, args=ocp.args.Composite(params=ocp.args.PyTreeRestore(restore_args=args))).params
        return jax.tree.map(np.asarray, params)

    def close(self) -> None:
        """Wait for pending saves and release the manager; a failed save raises CheckpointSaveError."""
        try:
            if not self._failed:
                self.wait()
        finally:
            try:
                self._manager.close()
            except Exception as error:  # the failure was reported already; closing must not hide it
                if not self._failed:
                    raise
                logger.debug("closing the checkpoint manager after a failed save: %s", _short(error))


def _cause(error: BaseException) -> str:
    """The innermost cause of a save error, one line (orbax wraps the writer's OSError)."""
    while error.__cause__ is not None:
        error = error.__cause__
    return _short(error)


def _barrier(name: str) -> None:
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def _on_every_process(flag: bool) -> bool:
    """Whether `flag` holds on every process (a collective: all processes must call it)."""
    if jax.process_count() == 1:
        return flag
    return bool(np.all(multihost_utils.process_allgather(np.asarray(flag))))


class LoadedParams(NamedTuple):
    params: dict[str, Any]  # numpy, unscanned layout, exactly `config.vocab_size` rows
    config: EmmaConfig
    step: int


def load_checkpoint(checkpoint_dir: files.PathLike, step: int | None = None) -> LoadedParams:
    """Parameters, model config and step of a run's checkpoint: `step`, else the latest readable one.

    `checkpoint_dir` is the checkpoints folder or the run's workdir holding it. An unreadable
    latest step is skipped with a warning (the folder is left as it is); an unreadable `step`
    raises UnreadableCheckpointError naming the other steps. Vocabulary padding never leaves
    through here: this is what evaluation, conversion and fine-tuning read.
    """
    directory = files.as_path(checkpoint_dir)
    if (directory / "checkpoints").is_dir():
        directory = directory / "checkpoints"
    if not directory.is_dir():
        raise FileNotFoundError(f"no complete checkpoint in {directory}: not a directory")
    checkpointer = Checkpointer(directory, asynchronous=False)
    try:
        steps = checkpointer.complete_steps()
        if not steps:
            raise FileNotFoundError(f"no complete checkpoint in {directory}")
        if step is not None and step not in steps:
            raise FileNotFoundError(f"no checkpoint step {step} in {directory}; steps there: {steps}")
        for candidate in [step] if step is not None else steps[::-1]:
            try:
                config = EmmaConfig.from_dict(checkpointer.read_config(candidate)["model"])
                params = unstack_layers(checkpointer.read_params(candidate))
                return LoadedParams(strip_vocabulary_padding(params, config.vocab_size), config, candidate)
            except Exception as error:
                others = [s for s in steps if s != candidate]
                if step is not None:
                    raise UnreadableCheckpointError(
                        f"checkpoint step {step} in {directory} is unreadable ({_short(error)}); other steps "
                        f"there: {others or 'none'}"
                    ) from error
                logger.warning("checkpoint step %d in %s is unreadable (%s); trying an earlier step",
                               candidate, directory, _short(error))
        raise UnreadableCheckpointError(f"no readable checkpoint in {directory}; steps there: {steps}")
    finally:
        checkpointer.close()


def load_params(checkpoint_dir: files.PathLike, step: int | None = None) -> tuple[dict[str, Any], EmmaConfig]:
    """(params, model config) of `load_checkpoint`."""
    loaded = load_checkpoint(checkpoint_dir, step)
    return loaded.params, loaded.config
