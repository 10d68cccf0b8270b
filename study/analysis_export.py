"""The analysis-friendly parts of the export (docs/DATA.md): ISO 8601 times beside the Unix
ones, ``interventions.csv`` (one row per intervention) and the participant subset.

Read straight from the study file's tables (the stored event rows and their JSON ``data``), so
they do not depend on how the live code represents events.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Iterable, Sequence
from typing import Any

from study.errors import ExportError
from study.protocol import Study

ISO_SUFFIX = "_iso"


def iso(t: Any) -> str | None:
    """Unix seconds as ISO 8601 in UTC with milliseconds (``2026-12-16T13:07:09.123+00:00``)."""
    if t is None or t == "" or isinstance(t, bool):
        return None
    try:
        return _dt.datetime.fromtimestamp(float(t), _dt.UTC).isoformat(timespec="milliseconds")
    except (TypeError, ValueError, OverflowError, OSError):
        return None


def wall_of(column: str) -> str | None:
    """The Unix-time column an ISO column is written from (``created_iso`` <- ``created_wall``)."""
    if not column.endswith(ISO_SUFFIX):
        return None
    return column[: -len(ISO_SUFFIX)] + "_wall"


def with_iso(columns: Sequence[str]) -> list[str]:
    """``columns`` with ``X_iso`` right after every ``X_wall``."""
    out: list[str] = []
    for c in columns:
        out.append(c)
        if c.endswith("_wall"):
            out.append(c[: -len("_wall")] + ISO_SUFFIX)
    return out


def check_participants(study: Study, wanted: Iterable[str] | None) -> set[str] | None:
    """The participant IDs to export (as stored), or None for all; an unknown ID is refused."""
    if not wanted:
        return None
    known = {p.participant_id.lower(): p.participant_id for p in study.participants()}
    out = set()
    for w in wanted:
        if w.lower() not in known:
            raise ExportError(
                f"--participant {w}: no such participant in study {study.name!r} "
                f"(known: {', '.join(sorted(known.values())) or 'none'})"
            )
        out.add(known[w.lower()])
    return out


# ------------------------------------------------------------------------------ interventions
INTERVENTIONS_COLUMNS = [
    "participant_id",
    "condition",
    "algorithm",
    "gating",
    "run_id",
    "attempt",
    "run_status",
    "intervention",
    "robot",
    "reason",
    "novelty",
    "risk",
    "requested_wall",
    "requested_iso",
    "queue_wait_s",
    "start_event_id",
    "start_fleet_step",
    "start_wall",
    "start_iso",
    "end_event_id",
    "end_fleet_step",
    "end_wall",
    "end_iso",
    "steps",
    "duration_s",
    "how_ended",
    "human_actions",
    "operator",
]
START = ("help_served", "takeover")
END = ("help_ended", "handback")


def intervention_rows(study: Study, keep: set[str] | None = None) -> list[dict[str, Any]]:
    """One row per intervention (a control period begun: ``help_served`` or ``takeover`` of a
    robot not already under human control: the definition of the ``interventions`` counter),
    every condition attempt, in id order."""
    runs = study.store.query(
        "SELECT r.id, r.condition, r.algorithm, r.gating, r.attempt, r.status, p.participant_id AS pid "
        "FROM condition_run r JOIN participant p ON p.id = r.participant WHERE r.kind = 'condition' "
        "ORDER BY p.idx, r.step_index, r.attempt"
    )
    out: list[dict[str, Any]] = []
    for run in runs:
        if keep is not None and run["pid"] not in keep:
            continue
        evs = study.store.query(
            "SELECT id, type, robot, fleet_step, t_mono, t_wall, data FROM events WHERE condition_run = ? "
            "AND type IN ('help_request', 'help_served', 'takeover', 'help_ended', 'handback', "
            "'human_action') ORDER BY id",
            [run["id"]],
        )
        pending: dict[Any, dict[str, Any]] = {}
        open_: dict[Any, dict[str, Any]] = {}
        rows: list[dict[str, Any]] = []
        for e in evs:
            data = json.loads(e["data"]) if e["data"] else {}
            robot = e["robot"]
            if e["type"] == "help_request":
                pending.setdefault(robot, {**e, "data": data})
            elif e["type"] in START and robot not in open_:
                req = pending.pop(robot, None) if e["type"] == "help_served" else None
                rdata = req["data"] if req else {}
                reason = rdata.get("reason") or data.get("reason")
                if e["type"] == "takeover":
                    reason = f"takeover ({data.get('source', '?')})"
                row = {
                    "participant_id": run["pid"],
                    "condition": run["condition"],
                    "algorithm": run["algorithm"],
                    "gating": run["gating"],
                    "run_id": run["id"],
                    "attempt": run["attempt"],
                    "run_status": run["status"],
                    "intervention": len(rows) + 1,
                    "robot": robot,
                    "reason": reason,
                    "novelty": rdata.get("novelty"),
                    "risk": rdata.get("risk"),
                    "requested_wall": req["t_wall"] if req else None,
                    "queue_wait_s": round(e["t_mono"] - req["t_mono"], 6) if req else None,
                    "start_event_id": e["id"],
                    "start_fleet_step": e["fleet_step"],
                    "start_wall": e["t_wall"],
                    "human_actions": 0,
                    "operator": data.get("operator", 0),  # who began it (rows before the field: 0)
                    "_t0": e["t_mono"],
                }
                open_[robot] = row
                rows.append(row)
            elif e["type"] == "human_action" and robot in open_:
                open_[robot]["human_actions"] += 1
            elif e["type"] in END and robot in open_:
                row = open_.pop(robot)
                row.update(
                    end_event_id=e["id"],
                    end_fleet_step=e["fleet_step"],
                    end_wall=e["t_wall"],
                    duration_s=round(e["t_mono"] - row["_t0"], 6),
                    how_ended=data.get("how"),
                )
                if e["fleet_step"] is not None and row["start_fleet_step"] is not None:
                    row["steps"] = e["fleet_step"] - row["start_fleet_step"]
        for row in open_.values():
            row["how_ended"] = "not ended (the attempt stopped first)"
        for row in rows:
            row.pop("_t0", None)
        out += rows
    return out
