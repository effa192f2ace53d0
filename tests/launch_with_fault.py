"""Runs `launch/pretrain.py FLAGS...` as a user would, with one fault injected (for the tests).

    python tests/launch_with_fault.py FAULT@STEP [pretrain flags...]

FAULT is one of:
  sigterm  the process sends itself SIGTERM after step STEP (a preemption notice)
  sigkill  SIGKILL after step STEP, once the last checkpoint at or before it is on disk
  enospc   the asynchronous save of step STEP fails: its writer raises "No space left on device"
"""

import errno
import functools
import os
import runpy
import signal
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _signal_after(kind: str, at: int, workdir: str, checkpoint_every: int, step: int) -> None:
    if step != at:
        return
    if kind == "sigterm":
        os.kill(os.getpid(), signal.SIGTERM)
        return
    last = Path(workdir) / "checkpoints" / str(at // checkpoint_every * checkpoint_every)
    while at >= checkpoint_every and not last.is_dir():
        time.sleep(0.05)
    os.kill(os.getpid(), signal.SIGKILL)


def _inject_signal(kind: str, at: int) -> None:
    from emma_jax.training import loop

    train = loop.train

    def train_with_signal(config, workdir, **kwargs):
        on_step = functools.partial(_signal_after, kind, at, str(workdir), config.train.checkpoint_every)
        return train(config, workdir, on_step=on_step, **kwargs)

    loop.train = train_with_signal


def _inject_full_disk(at: int) -> None:
    from orbax.checkpoint._src.handlers import json_checkpoint_handler

    handler = json_checkpoint_handler.JsonCheckpointHandler
    write = handler._save_fn

    async def full_disk(self, item, directory):
        if Path(str(directory)).parent.name.startswith(f"{at}."):  # <step>.orbax-checkpoint-tmp/<item>
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(directory))
        return await write(self, item, directory)

    handler._save_fn = full_disk


def main() -> None:
    kind, at = sys.argv[1].split("@")
    if kind == "enospc":
        _inject_full_disk(int(at))
    elif kind in ("sigterm", "sigkill"):
        _inject_signal(kind, int(at))
    else:
        raise SystemExit(f"unknown fault {kind!r}")
    sys.argv = [str(REPO / "launch" / "pretrain.py"), *sys.argv[2:]]
    runpy.run_path(sys.argv[0], run_name="__main__")


if __name__ == "__main__":
    main()
