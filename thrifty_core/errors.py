"""User-facing errors.

Anything a user can cause (a bad flag, a malformed file, an invalid action) raises a
:class:`ThriftyError` subclass with a message that names the problem. The CLI prints the
message on one line and exits with status 2, without a traceback.
"""


class ThriftyError(Exception):
    """An error caused by input, with a message meant for the user."""


class InvalidActionError(ThriftyError, ValueError):
    """An action of the wrong shape, non-finite, or outside [-1, 1]."""


class UnknownNameError(ThriftyError, KeyError):
    """An unknown task, algorithm or other registry name."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class DatasetError(ThriftyError):
    """A dataset file that is missing, unreadable or in the wrong layout."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill PID``), raised by the CLI's handler in the main thread: it unwinds like
    Ctrl-C, so every ``finally`` runs; the CLI then ends the worker processes still running
    (a SIGTERM reaches only this process) and exits 143. Code that treats Ctrl-C as "stop
    quietly" must re-raise this one after cleaning up."""
