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
