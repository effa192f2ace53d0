"""The error a run stops with when the cause is outside the code: the message says what and why.

Launchers print a `RunError` (and the named file errors, all ValueErrors) as one line and exit 1;
`--verbosity=1` shows the traceback too.
"""


class RunError(RuntimeError):
    """A run cannot start or go on; the message names the file, step or key and the way out."""
