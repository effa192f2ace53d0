"""Orbax checkpoints of a run, and `load_params`, the one way to read parameters back.

A step directory holds four items: `params`, `state` (optimizer state, step, RNG key), `data`
(the data/sampler position, JSON) and `config` (the model and run configuration, JSON). Saves
are asynchronous; the last `keep` steps are kept. Restores go against an abstract tree that
carries the target shardings, so a run resumes on another mesh or device count. A step that
cannot be read (an interrupted save, missing files) is skipped, with a warning, in favour of the
last complete one.
"""

from __future__ import annotations

import logging
import os
import re
from typing import Any, Mapping, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from emma_jax.configs import EmmaConfig
from emma_jax.model.params import strip_vocabulary_padding, unstack_layers
from emma_jax.training.state import TrainState

_TMP_STEP = re.compile(r"^(\d+)\.orbax-checkpoint-tmp")
logger = logging.getLogger(__name__)


class Restored(NamedTuple):
    state: TrainState
    data_position: dict[str, Any]
    step: int


def _restore_args(abstract_tree: Any) -> Any:
    return ocp.checkpoint_utils.construct_restore_args(abstract_tree)


class Checkpointer:
    """A CheckpointManager over `directory` for TrainStates with their data position and config."""

    def __init__(self, directory: str | os.PathLike, *, keep: int = 3, asynchronous: bool = True):
        self.directory = os.path.abspath(directory)  # orbax refuses relative paths
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=asynchronous)
        handlers = {
            "params": ocp.PyTreeCheckpointHandler(),
            "state": ocp.PyTreeCheckpointHandler(),
            "data": ocp.JsonCheckpointHandler(),
            "config": ocp.JsonCheckpointHandler(),
        }
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)

    def save(self, state: TrainState, data_position: Mapping[str, Any], config: Mapping[str, Any]) -> None:
        """Start saving `state` at its step (asynchronously); every process must call this."""
        step = int(jax.device_get(state.step))
        self._manager.save(
            step,
            args=ocp.args.Composite(
                params=ocp.args.PyTreeSave(state.params),
                state=ocp.args.PyTreeSave({"opt_state": state.opt_state, "step": state.step, "rng": state.rng}),
                data=ocp.args.JsonSave(dict(data_position)),
                config=ocp.args.JsonSave(dict(config)),
            ),
            force=True,
        )

    def complete_steps(self) -> list[int]:
        """Finished steps, ascending; warns about interrupted saves left in the directory."""
        if os.path.isdir(self.directory):
            for name in sorted(os.listdir(self.directory)):
                if _TMP_STEP.match(name):
                    logger.warning("checkpoint %s/%s is a half-written save; ignoring it", self.directory, name)
        return sorted(self._manager.all_steps())

    def restore(self, abstract_state: TrainState, step: int | None = None) -> Restored | None:
        """The state at `step` (default: the latest readable step) laid out as `abstract_state`.

        `abstract_state` leaves are jax.ShapeDtypeStruct with `.sharding` set. Returns None when
        the directory holds no complete step.
        """
        candidates = [step] if step is not None else self.complete_steps()[::-1]
        for candidate in candidates:
            try:
                return self._restore_step(abstract_state, candidate)
            except Exception as error:  # an unreadable step: fall back to the one before it
                if step is not None:
                    raise
                logger.warning("checkpoint step %d in %s is unreadable (%s); trying an earlier step",
                               candidate, self.directory, _short(error))
        return None

    def _restore_step(self, abstract_state: TrainState, step: int) -> Restored:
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

    def read_config(self, step: int) -> dict[str, Any]:
        return dict(self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore())).config)

    def read_params(self, step: int) -> Any:
        """The params item of `step` as host numpy arrays, in the saved layout (any topology)."""
        metadata = self._manager.item_metadata(step)["params"]
        tree = getattr(metadata, "tree", metadata)
        host = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])
        args = jax.tree.map(lambda _: ocp.ArrayRestoreArgs(sharding=host), tree)
        params = self._manager.restore(step, args=ocp.args.Composite(params=ocp.args.PyTreeRestore(restore_args=args))).params
        return jax.tree.map(np.asarray, params)

    def wait(self) -> None:
        """Block until pending asynchronous saves are on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def _short(error: Exception) -> str:
    text = f"{type(error).__name__}: {error}"
    return text if len(text) < 300 else text[:300] + "…"


def load_params(checkpoint_dir: str | os.PathLike, step: int | None = None) -> tuple[dict[str, Any], EmmaConfig]:
    """Parameters (numpy, unscanned layout, exactly `vocab_size` rows) and model config of a run.

    `checkpoint_dir` is the checkpoints folder or the run's workdir holding it. The latest
    complete step unless `step` is given. This is what evaluation, conversion and fine-tuning
    read; vocabulary padding never leaves through it.
    """
    if os.path.isdir(os.path.join(checkpoint_dir, "checkpoints")):
        checkpoint_dir = os.path.join(checkpoint_dir, "checkpoints")
    if not os.path.isdir(checkpoint_dir):
        raise FileNotFoundError(f"no complete checkpoint in {checkpoint_dir}: not a directory")
    checkpointer = Checkpointer(checkpoint_dir, asynchronous=False)
    steps = checkpointer.complete_steps()
    if not steps:
        raise FileNotFoundError(f"no complete checkpoint in {checkpoint_dir}")
    if step is None:
        step = steps[-1]
    elif step not in steps:
        raise FileNotFoundError(f"no checkpoint step {step} in {checkpoint_dir}; steps there: {steps}")
    config = checkpointer.read_config(step)
    model_config = EmmaConfig.from_dict(config["model"])
    params = unstack_layers(checkpointer.read_params(step))
    checkpointer.close()
    return strip_vocabulary_padding(params, model_config.vocab_size), model_config
