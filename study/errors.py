"""Errors of the study layer. All are :class:`thrifty_core.errors.ThriftyError` subclasses, so
the CLI prints their message on one line (no traceback)."""

from __future__ import annotations

from thrifty_core.errors import ThriftyError


class StudyError(ThriftyError):
    """Base class of the study layer's user-facing errors."""


class ConfigError(StudyError):
    """A study config file that is missing or malformed; the message names the file and field."""


class StoreError(StudyError):
    """The study database cannot be used: newer schema, corrupt, locked, disk full, missing."""


class ProtocolError(StudyError):
    """An operation the protocol does not allow now (skipping a step, a duplicate ID, ...)."""


class TLXError(StudyError):
    """A NASA-TLX answer outside its scale, a missing scale, or inconsistent pairwise weights."""


class ExportError(StudyError):
    """An export or report that cannot be written (e.g. the folder is not empty)."""
