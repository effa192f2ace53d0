"""Preemption: SIGTERM (how TPU VMs and spot instances announce it) or SIGINT stops a run cleanly.

`Watch.reached(step)` turns true at a step boundary; the loop then saves that step, waits for it
and returns. With one process a signal handler sets a flag. With several, JAX's preemption sync
manager (started by `jax.distributed.initialize`) catches SIGTERM on any process and makes every
process agree on the same step; SIGINT is forwarded to it as SIGTERM.
"""

from __future__ import annotations

import logging
import os
import signal
import threading

import jax
from jax.experimental import multihost_utils

logger = logging.getLogger(__name__)


class Watch:
    """A context manager that installs the handlers and says when the run must stop."""

    def __init__(self):
        self.signal_name: str | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "Watch":
        if threading.current_thread() is not threading.main_thread():
            return self  # signal handlers can only be installed from the main thread
        signals = (signal.SIGINT,) if jax.process_count() > 1 else (signal.SIGTERM, signal.SIGINT)
        for number in signals:
            self._previous[number] = signal.signal(number, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)

    def _handle(self, number: int, frame) -> None:
        del frame
        name = signal.Signals(number).name
        if jax.process_count() > 1:  # JAX's notifier turns SIGTERM into an agreed step
            self.signal_name = name
            os.kill(os.getpid(), signal.SIGTERM)
            return
        if self.signal_name is not None:  # a second signal: the user insists
            raise KeyboardInterrupt
        self.signal_name = name
        logger.warning("%s received: stopping after this step and saving a checkpoint (send it again to "
                       "stop at once)", name)

    def reached(self, step: int) -> bool:
        """Whether the run must stop after `step` (every process calls this at every step)."""
        if jax.process_count() > 1:
            if multihost_utils.reached_preemption_sync_point(step):
                self.signal_name = self.signal_name or "SIGTERM"
                return True
            return False
        return self.signal_name is not None
