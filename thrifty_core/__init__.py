"""thrifty_core: tasks, supervisors, policies, gating, fleet and training.

This package is the bottom layer of thrifty-study. It must not import viser or the study
store (``study``); the app and the study layers build on it, never the other way round.
"""

from thrifty_core.errors import ThriftyError

__all__ = ["ThriftyError"]
