"""Small helpers for the learning configs: plain dataclasses that round-trip through JSON."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from thrifty_core.learning.errors import LearningError

T = TypeVar("T")

# progress(stage, done, total): called every few training steps and once at the end.
ProgressFn = Callable[[str, int, int], None]


def config_to_dict(cfg: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            v = config_to_dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


def config_from_dict(cls: type[T], data: Mapping[str, Any], nested: Mapping[str, type] | None = None) -> T:
    """Build ``cls`` from a dict; unknown keys are an error (a typo must not pass silently)."""
    if not isinstance(data, Mapping):
        raise LearningError(f"{cls.__name__} must be a mapping, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]  # cls is a dataclass type
    unknown = sorted(set(data) - names)
    if unknown:
        raise LearningError(
            f"unknown {cls.__name__} field(s): {', '.join(unknown)}; valid: {', '.join(sorted(names))}"
        )
    kw: dict[str, Any] = {}
    for k, v in data.items():
        if nested and k in nested and isinstance(v, Mapping):
            v = config_from_dict(nested[k], v)
        elif isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    try:
        return cls(**kw)
    except TypeError as exc:
        raise LearningError(f"bad {cls.__name__}: {exc}") from exc


def check_positive_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise LearningError(f"{name} must be a positive integer, got {value!r}")


def check_range(
    name: str, value: Any, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False
) -> None:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise LearningError(f"{name} must be a number, got {value!r}") from exc
    bad = v != v or v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi)
    if bad:
        lb = "(" if lo_open else "["
        hb = ")" if hi_open else "]"
        raise LearningError(f"{name} must lie in {lb}{lo}, {hi}{hb}, got {value!r}")


def call_progress(progress: ProgressFn | None, stage: str, done: int, total: int, every: int) -> None:
    if progress is not None and (done == total or done % every == 0):
        progress(stage, done, total)
