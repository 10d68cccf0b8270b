"""Checks a run's ``state.json`` before an experiment resumes from it.

The file is written atomically by the run itself, so a bad one was edited by hand, copied from
elsewhere or damaged. Resuming from it would be worse than refusing: a missing ``episodes`` list
would silently become an empty one and the summary would report no training episodes, an
unknown ``phase`` would skip work. One :class:`ThriftyError` names the file and the field;
nothing is changed.
"""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path
from typing import Any

from thrifty_core.errors import ThriftyError

PHASES = ("online", "eval", "exec", "complete")
COUNTS = (
    "iteration",
    "env_steps",
    "episodes_started",
    "offline_human_actions",
    "auto_episodes",
    "eval_done",
    "eval_success",
    "robot_mode_steps",
)
# added after runs had started (their defaults are right for an older file): may be missing
LATER_FIELDS = ("eval_done", "eval_success", "eval_outcomes")
EPISODE_BOOLS = ("success",)
OUTCOME_FIELDS = {"seed": int, "success": bool, "steps": int}


def _count(v: Any) -> bool:
    return type(v) is int and v >= 0


def finite_number(v: Any) -> bool:
    """An int or float (not a bool) that is finite, also as a float."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int beyond float
        return False


def check_state(
    path: Path,
    raw: Any,
    *,
    state_fields: tuple[str, ...],
    episode_fields: tuple[str, ...],
    eval_episodes: int,
    iterations: int,
) -> None:
    """Refuse a ``state.json`` (parsed as ``raw``) that is not one this program wrote."""

    def bad(what: str) -> ThriftyError:
        return ThriftyError(
            f"{path}: {what}; it is damaged (restore it, or start the run again in a new --out)"
        )

    if not isinstance(raw, dict):
        raise bad("not a JSON object")
    unknown = sorted(set(raw) - set(state_fields))
    if unknown:
        raise bad(f"unknown field {unknown[0]!r}")
    missing = [k for k in state_fields if k not in raw and k not in LATER_FIELDS]
    if missing:
        raise bad(f"field {missing[0]!r} is missing")
    for k in COUNTS:
        if k in raw and not _count(raw[k]):
            raise bad(f"{k} is not a count ({raw[k]!r})")
    if raw["auto_success"] is not None and not _count(raw["auto_success"]):
        raise bad(f"auto_success is not a count ({raw['auto_success']!r})")
    if raw["phase"] not in PHASES:
        raise bad(f"phase {raw['phase']!r} is not one of {', '.join(PHASES)}")
    if not isinstance(raw["timings"], dict) or not all(finite_number(v) for v in raw["timings"].values()):
        raise bad("timings is not a table of seconds")
    for k in ("episodes", "exec_episodes"):
        eps = raw[k]
        if not isinstance(eps, list):
            raise bad(f"{k} is not a list")
        for i, e in enumerate(eps):
            if not isinstance(e, dict) or set(e) != set(episode_fields):
                raise bad(f"{k}[{i}] is not an episode record")
            for f in episode_fields:
                ok = (
                    type(e[f]) is bool
                    if f in EPISODE_BOOLS
                    else (type(e[f]) is int and (f == "seed" or e[f] >= 0))
                )
                if not ok:
                    raise bad(f"{k}[{i}].{f} is {e[f]!r}")
    fits = raw["classifier_fits"]
    if not isinstance(fits, list) or not all(
        isinstance(f, dict) and finite_number(f.get("unsafe_fraction")) for f in fits
    ):
        raise bad("classifier_fits is not a list of fits with their unsafe_fraction")
    outs = raw.get("eval_outcomes", [])
    if not isinstance(outs, list):
        raise bad("eval_outcomes is not a list")
    for i, o in enumerate(outs):
        if not isinstance(o, dict) or any(type(o.get(f)) is not t for f, t in OUTCOME_FIELDS.items()):
            raise bad(f"eval_outcomes[{i}] is not {{seed, success, steps}}")
    done, succ = raw.get("eval_done", 0), raw.get("eval_success", 0)
    if not succ <= done <= eval_episodes:
        raise bad(f"eval_success {succ} / eval_done {done} do not fit {eval_episodes} evaluation episodes")
    if len(outs) > done:
        raise bad(f"{len(outs)} eval_outcomes for {done} finished evaluation episodes")
    if raw["auto_success"] is not None and raw["auto_success"] > raw["auto_episodes"]:
        raise bad(f"auto_success {raw['auto_success']} exceeds auto_episodes {raw['auto_episodes']}")
    if raw["iteration"] > iterations:
        raise bad(f"iteration {raw['iteration']} is past this run's {iterations} iterations")


def dataclass_fields(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls))
