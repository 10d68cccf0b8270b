"""Errors raised by the learning core.

They subclass :class:`thrifty_core.errors.ThriftyError`, so the CLI prints them on one line.
"""

from __future__ import annotations

from thrifty_core.errors import ThriftyError


class LearningError(ThriftyError, ValueError):
    """Bad training data, a bad configuration value, or a missing gating signal."""


class NotFittedError(LearningError):
    """A network was used for decisions before it was trained."""


class CheckpointError(ThriftyError):
    """A checkpoint that is missing, unreadable, corrupt or from an incompatible version."""
