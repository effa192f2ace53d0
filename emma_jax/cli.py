"""What the launchers share: one line for an error the user can fix, and quiet libraries.

An error caused by an input (a bad file, key, config or missing extra: RunError, ValueError,
OSError, ModuleNotFoundError) prints as `error: <message>` and exits 1; any other exception keeps
its traceback. `--verbosity=1` (absl's flag) shows tracebacks and the libraries' INFO logs.
"""

from __future__ import annotations

import logging
import sys
from typing import Callable

from absl import app, flags
from absl import logging as absl_logging

from emma_jax.errors import RunError

USER_ERRORS = (RunError, ValueError, OSError, ModuleNotFoundError)


def _verbose() -> bool:
    return flags.FLAGS["verbosity"].present and flags.FLAGS.verbosity >= 1


class _DropLibraryNoise(logging.Filter):
    """Drops orbax's ERROR records (tracebacks of a failed background save or restore: the
    failure reaches the run as an exception, which it reports in one line) and TFDS's warning
    that a dataset folder about to be written has no dataset_info.json yet."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR and "/orbax/" in record.pathname:
            return False
        return not ("/tensorflow_datasets/" in record.pathname and "has no dataset_info.json" in record.getMessage())


def _without_closed_loop_callbacks(hook: Callable) -> Callable:
    """`sys.unraisablehook` minus "Event loop is closed": TensorStore's late callbacks to the loop
    of an orbax read that already failed (the run reports that failure itself)."""

    def unraisable(info) -> None:
        if not (isinstance(info.exc_value, RuntimeError) and str(info.exc_value) == "Event loop is closed"):
            hook(info)

    return unraisable


class _OurLines(logging.Formatter):
    """`HH:MM:SS message`; warnings and errors say so: `HH:MM:SS warning: message`."""

    def __init__(self):
        super().__init__("%(asctime)s %(message)s", datefmt="%H:%M:%S")

    def formatMessage(self, record: logging.LogRecord) -> str:
        mark = f"{record.levelname.lower()}: " if record.levelno >= logging.WARNING else ""
        return f"{record.asctime} {mark}{record.message}"


def quiet_libraries(level: int = logging.INFO) -> None:
    """Our loggers print plain `HH:MM:SS message` lines at `level`; absl/orbax/jax/TFDS only
    their warnings, without orbax's error tracebacks, unless --verbosity is set."""
    ours = logging.getLogger("emma_jax")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_OurLines())
    ours.handlers, ours.propagate = [handler], False
    ours.setLevel(level)
    if flags.FLAGS["verbosity"].present:
        return
    absl_logging.set_verbosity(absl_logging.WARNING)
    logging.getLogger("absl").addFilter(_DropLibraryNoise())
    sys.unraisablehook = _without_closed_loop_callbacks(sys.unraisablehook)


def run(main: Callable[[list[str]], None]) -> None:
    """`absl.app.run(main)`, printing a USER_ERRORS exception as one line and exiting 1."""

    def checked(argv: list[str]) -> None:
        try:
            main(argv)
        except USER_ERRORS as error:
            if _verbose():
                raise
            print(f"error: {error}", file=sys.stderr, flush=True)
            sys.exit(1)

    app.run(checked)
