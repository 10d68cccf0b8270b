"""Export a study database to CSV files and an HDF5 file in robomimic's layout (docs/DATA.md).

``export_study(db_path, out_dir)`` writes, into a new (or empty) folder:

* ``participants.csv``, ``steps.csv``, ``conditions.csv``, ``events.csv``, ``tlx.csv``, with an
  ISO 8601 column beside every Unix time, ``interventions.csv`` (``study.analysis_export``) and
  ``operators.csv`` (one row per participant x condition x operator)
* ``codebook.csv``: every column's meaning (``study.codebook``)
* ``transitions.hdf5``: every robot/human transition of the conditions, one demo per robot
  episode, in robomimic's layout (``thrifty_core.datasets``; ``load_dataset`` reads it) plus
  study extras (event ids, fleet steps, executed actions; filter keys per condition and
  participant)
* ``study_config.json`` (the config stored in the database) and ``manifest.json`` (counts)

Everything is written into a temporary folder next to ``out_dir`` and renamed into place at the
end, so an interrupted export never leaves a half-written folder.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Container, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from study.analysis_export import (
    INTERVENTIONS_COLUMNS,
    check_participants,
    intervention_rows,
    iso,
    wall_of,
    with_iso,
)
from study.errors import ExportError
from study.metrics import ConditionMetrics, OperatorMetrics, condition_metrics, operator_metrics
from study.outdir import atomic_folder  # re-exported for older imports
from study.protocol import Study
from study.store import SOFTWARE, StoredEvent
from thrifty_core.errors import DatasetError
from thrifty_core.events import ConditionStart, EpisodeEnd, HumanAction, Reset, RobotAction, Success

PARTICIPANTS_COLUMNS = [
    "participant_id",
    "participant_index",
    "id_source",
    "condition_order",
    "state",
    "steps_done",
    "steps_total",
    "aborted_steps",
    "created_wall",
    "note",
]
STEPS_COLUMNS = [
    "participant_id",
    "step_index",
    "attempt",
    "kind",
    "condition",
    "position",
    "algorithm",
    "gating",
    "status",
    "flags",
    "reason",
    "started_wall",
    "ended_wall",
    "duration_s",
    "events",
    "run_id",
]
CONDITIONS_COLUMNS = [
    "participant_id",
    "participant_index",
    "position",
    "condition",
    "algorithm",
    "gating",
    "status",
    "flags",
    "attempts",
    "run_id",
    "fleet_steps",
    "robots",
    "robot_successes",
    "pairs_found",
    "episodes",
    "help_requests",
    "interventions",
    "human_actions",
    "robot_actions",
    "human_teleop_s",
    "total_s",
    "queue_wait_mean_s",
    "queue_wait_max_s",
    "context_switches",
    "started_wall",
    "ended_wall",
    "steps_planned",
    "steps_run",
    "ended_by",
    "end_reason",
    "speed",
    "nominal_step_s",
    "realtime_factor",
    "pace",
    "pace_s",
    "clock",
]
EVENTS_COLUMNS = [
    "event_id",
    "participant_id",
    "run_id",
    "step_kind",
    "condition",
    "attempt",
    "robot",
    "type",
    "fleet_step",
    "t_mono",
    "t_wall",
    "data",
]
TLX_COLUMNS = [
    "participant_id",
    "condition",
    "algorithm",
    "position",
    "part_status",
    "flagged",
    "mode",
    "row_type",
    "scale",
    "value",
    "weight",
    "run_id",
    "t_wall",
]
# analysis columns (docs/DATA.md): withdrawal marks, and an ISO 8601 time beside every Unix one
PARTICIPANTS_COLUMNS += ["withdrawn", "withdrawn_reason"]
CONDITIONS_COLUMNS += ["withdrawn"]
# the fleet's shape (issue 14): M operators and the allocation policy (1 and fifo before them)
CONDITIONS_COLUMNS += ["operators", "allocation"]
# one row per participant x condition (latest attempt) x operator
OPERATORS_COLUMNS = [
    "participant_id",
    "participant_index",
    "position",
    "condition",
    "algorithm",
    "gating",
    "status",
    "run_id",
    "robots",
    "operators",
    "allocation",
    "operator",
    "interventions",
    "human_actions",
    "human_seconds",
    "robots_served",
    "pairs_found",
    "withdrawn",
]
PARTICIPANTS_COLUMNS, STEPS_COLUMNS, CONDITIONS_COLUMNS, EVENTS_COLUMNS, TLX_COLUMNS = (
    with_iso(c)
    for c in (PARTICIPANTS_COLUMNS, STEPS_COLUMNS, CONDITIONS_COLUMNS, EVENTS_COLUMNS, TLX_COLUMNS)
)
CSV_COLUMNS = {
    "participants.csv": PARTICIPANTS_COLUMNS,
    "steps.csv": STEPS_COLUMNS,
    "conditions.csv": CONDITIONS_COLUMNS,
    "events.csv": EVENTS_COLUMNS,
    "tlx.csv": TLX_COLUMNS,
    "interventions.csv": INTERVENTIONS_COLUMNS,
    "operators.csv": OPERATORS_COLUMNS,
}
TRANSITIONS_FILE = "transitions.hdf5"
ACTION_MODES = {"robot_action": 0, "human_action": 1}  # -1: offline (mode given in data)
TASK_ENV_NAMES = {"peg": "NutAssemblyRound", "stack": "Stack"}


# ------------------------------------------------------------------------------ helpers
def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float):
        return repr(v)
    return v


def condition_order_cell(order: Sequence[str]) -> str:
    """participants.csv's ``condition_order``: the names ;-separated; a JSON list if a name has
    a ';' itself (a study created before such names were refused), so that it is never ambiguous."""
    if any(";" in n for n in order):
        return json.dumps(list(order))
    return ";".join(order)


def _seconds(v: float | None) -> float | None:
    return None if v is None else round(float(v), 6)


def _write_csv(path: Path, columns: list[str], rows: Iterator[dict[str, Any]] | list) -> int:
    n = 0
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            walls = [wall_of(c) for c in columns]  # an ISO column is written from its Unix one
            w.writerow([_cell(iso(r.get(u)) if u else r.get(c)) for c, u in zip(columns, walls)])
            n += 1
    return n


# ------------------------------------------------------------------------------ collection
@dataclass
class ConditionRow:
    """One participant x condition (its latest attempt), with metrics."""

    participant_id: str
    participant_index: int
    position: int
    condition: str
    algorithm: str
    gating: str
    status: str
    flags: str
    attempts: int
    run_id: int
    robots: int
    started_wall: float | None
    ended_wall: float | None
    metrics: ConditionMetrics | None  # None for a condition that never started
    steps_planned: int | None = None  # as stored when the attempt ended (else from its events)
    steps_run: int | None = None
    ended_by: str | None = None
    end_reason: str = ""
    operators: int = 1  # the step's params (1 and fifo for studies written before them)
    allocation: str = "fifo"
    operator_metrics: list[OperatorMetrics] | None = None  # None for a condition that never started

    @property
    def ended_early(self) -> bool:
        return self.status == "ended_early"

    def as_csv(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            k: getattr(self, k)
            for k in (
                "participant_id",
                "participant_index",
                "position",
                "condition",
                "algorithm",
                "gating",
                "status",
                "flags",
                "attempts",
                "run_id",
                "robots",
                "started_wall",
                "ended_wall",
                "ended_by",
                "end_reason",
                "operators",
                "allocation",
            )
        }
        if self.metrics is not None:
            m = self.metrics.as_dict()
            for k in ("human_teleop_s", "total_s", "queue_wait_mean_s", "queue_wait_max_s"):
                m[k] = _seconds(m[k])
            if m["realtime_factor"] is not None:
                m["realtime_factor"] = round(m["realtime_factor"], 4)
            d.update(m)
            d["pace"] = self.metrics.pace
            d["steps_run"] = self.metrics.fleet_steps
        if self.steps_planned is not None:
            d["steps_planned"] = self.steps_planned
        if self.steps_run is not None:
            d["steps_run"] = self.steps_run
        return d


def _all_runs(study: Study) -> list[dict[str, Any]]:
    return study.store.query(
        "SELECT r.*, p.participant_id AS pid, p.idx AS pidx FROM condition_run r "
        "JOIN participant p ON p.id = r.participant ORDER BY p.idx, r.step_index, r.attempt"
    )


def collect_condition_rows(study: Study) -> list[ConditionRow]:
    runs = _all_runs(study)
    latest: dict[tuple[int, int], dict[str, Any]] = {}
    attempts: dict[tuple[int, int], int] = {}
    for r in runs:
        if r["kind"] != "condition":
            continue
        key = (r["participant"], r["step_index"])
        latest[key] = r  # ordered by attempt: the last one wins
        attempts[key] = attempts.get(key, 0) + 1
    out = []
    for key, r in latest.items():
        params = json.loads(r["params"])
        operators = int(params.get("operators", 1))
        metrics = None
        per_operator = None
        if r["started_wall"] is not None:
            events = list(study.store.iter_events(r["id"]))
            metrics = condition_metrics(events)
            per_operator = operator_metrics(events, operators)
        out.append(
            ConditionRow(
                participant_id=r["pid"],
                participant_index=r["pidx"],
                position=r["position"],
                condition=r["condition"],
                algorithm=r["algorithm"],
                gating=r["gating"],
                status=r["status"],
                flags=r["flags"],
                attempts=attempts[key],
                run_id=r["id"],
                robots=params.get("robots"),
                started_wall=r["started_wall"],
                ended_wall=r["ended_wall"],
                metrics=metrics,
                steps_planned=r.get("steps_planned"),
                steps_run=r.get("steps_run"),
                ended_by=r.get("ended_by"),
                end_reason=r["reason"] if r["status"] in ("ended_early", "aborted") else "",
                operators=operators,
                allocation=str(params.get("allocation", "fifo")),
                operator_metrics=per_operator,
            )
        )
    out.sort(key=lambda c: (c.participant_index, c.position))
    return out


def operator_rows(rows: Sequence[ConditionRow], withdrawn: Container[str]) -> list[dict[str, Any]]:
    """operators.csv: per condition row, one row per operator 0..M-1 (figures empty for a
    condition that never started)."""
    out: list[dict[str, Any]] = []
    for c in rows:
        per = c.operator_metrics
        ops: list[OperatorMetrics | None] = list(per) if per is not None else [None] * max(1, c.operators)
        for k, m in enumerate(ops):
            row: dict[str, Any] = {
                "participant_id": c.participant_id,
                "participant_index": c.participant_index,
                "position": c.position,
                "condition": c.condition,
                "algorithm": c.algorithm,
                "gating": c.gating,
                "status": c.status,
                "run_id": c.run_id,
                "robots": c.robots,
                "operators": c.operators,
                "allocation": c.allocation,
                "operator": k if m is None else m.operator,
                "withdrawn": c.participant_id in withdrawn,
            }
            if m is not None:
                row.update(m.as_dict(), human_seconds=_seconds(m.human_seconds))
            out.append(row)
    return out


# ------------------------------------------------------------------------------ HDF5
@dataclass
class _Transition:
    event_id: int
    fleet_step: int | None
    obs: np.ndarray
    action: np.ndarray
    state: np.ndarray | None
    executed: np.ndarray | None
    mode: int


def _episodes(events: list[StoredEvent]) -> tuple[list[dict[str, Any]], int]:
    """Split a run's events into robot episodes; return (episodes, skipped transitions)."""
    cur: dict[int, list[_Transition]] = {}
    meta: dict[int, dict[str, Any]] = {}
    count: dict[int, int] = {}
    episodes: list[dict[str, Any]] = []
    skipped = 0

    def close(robot: int, how: str, success: bool | None = None, final_obs: np.ndarray | None = None) -> None:
        trs = cur.pop(robot, [])
        m = meta.pop(robot, {})
        if not trs:
            return
        succ = bool(success) if success is not None else bool(m.get("success"))
        episodes.append(
            {
                "robot": robot,
                "episode": count.get(robot, 0),
                "transitions": trs,
                "success": succ or bool(m.get("success")),
                "ended": how,
                "seed": m.get("seed"),
                "final_obs": final_obs,
            }
        )
        count[robot] = count.get(robot, 0) + 1

    for e in events:
        r = -1 if e.robot is None else e.robot
        arr = e.arrays or {}
        ev = e.event
        if isinstance(ev, (RobotAction, HumanAction)):
            if "obs" not in arr or "action" not in arr:
                skipped += 1
                continue
            mode = ev.mode
            if mode not in (-1, 0, 1):
                mode = ACTION_MODES[e.type]
            cur.setdefault(r, []).append(
                _Transition(
                    e.id,
                    e.fleet_step,
                    np.asarray(arr["obs"]),
                    np.asarray(arr["action"]),
                    arr.get("state"),
                    arr.get("executed"),
                    int(mode),
                )
            )
        elif isinstance(ev, Success):
            meta.setdefault(r, {})["success"] = True
        elif isinstance(ev, EpisodeEnd):
            close(r, "episode_end", ev.success, arr.get("obs"))
        elif isinstance(ev, Reset):
            close(r, "reset")
            meta[r] = {"seed": ev.seed}
    for r in sorted(cur):
        close(r, "condition_end")
    return episodes, skipped


def _task_defaults(study: Study) -> tuple[dict[str, Any], list[tuple[str, int]]]:
    """env_args and obs layout from the study config (when the runs did not record them)."""
    t = study.config.task
    env_args: dict[str, Any] = {
        "env_name": TASK_ENV_NAMES.get(t.name, t.name),
        "task": t.name,
        "action_scale": t.action_scale,
        "noise_std": t.noise_std,
    }
    if t.horizon is not None:
        env_args["horizon"] = t.horizon
    layout: list[tuple[str, int]] = []
    try:  # the task classes import robosuite lazily: reading their layout is cheap
        from thrifty_core.tasks.robosuite_task import PROPRIO_LAYOUT

        if t.name == "peg":
            from thrifty_core.tasks.peg import PegInsertionTask as cls
        else:
            from thrifty_core.tasks.stack import BlockStackingTask as cls  # type: ignore[assignment]  # both tasks share the layout attributes
        layout = [(str(k), int(w)) for k, w in cls.OBJECT_LAYOUT + PROPRIO_LAYOUT]
    except Exception:  # noqa: BLE001 - the layout is documentation only; never fail an export for it
        layout = []
    return env_args, layout


def _env_args(
    study: Study, run_events: dict[int, list[StoredEvent]]
) -> tuple[dict[str, Any], list[tuple[str, int]], str]:
    """(env_args, obs_layout, where from): the first condition_start that names them."""
    env_args, layout = _task_defaults(study)
    source = "study config"
    found_env = found_layout = False
    for evs in run_events.values():
        for e in evs:
            ev = e.event
            if not isinstance(ev, ConditionStart):
                continue
            if not found_env:
                v = ev.env_kwargs  # old rows' env_args are read as env_kwargs (events.LEGACY_FIELDS)
                if isinstance(v, dict) and v:
                    env_args = dict(v)
                    env_args.setdefault("task", study.config.task.name)
                    found_env, source = True, f"condition_start event {e.id}"
            lay = ev.obs_layout
            if not found_layout and isinstance(lay, list) and lay:
                layout = [(str(k), int(w)) for k, w in lay]
                found_layout = True
    return env_args, layout, source


def write_transitions(study: Study, path: Path, keep: set[str] | None = None) -> dict[str, int]:
    """Write the HDF5 dataset (``thrifty_core.datasets`` layout, loadable with
    ``load_dataset``) plus the study's extras; return counts."""
    import h5py

    from thrifty_core.datasets import Episode, write_dataset

    runs = [
        r
        for r in _all_runs(study)
        if r["kind"] == "condition" and r["started_wall"] and (keep is None or r["pid"] in keep)
    ]
    run_events = {
        r["id"]: list(
            study.store.iter_events(
                r["id"],
                types=("condition_start", "robot_action", "human_action", "success", "episode_end", "reset"),
                arrays=True,
            )
        )
        for r in runs
    }
    episodes: list[Episode] = []
    extras: list[dict[str, np.ndarray]] = []
    masks: dict[str, list[int]] = {}  # robomimic filter keys: condition_<C>, participant_<P>
    skipped = 0
    for r in runs:
        eps, sk = _episodes(run_events[r["id"]])
        skipped += sk
        for ep in eps:
            trs: list[_Transition] = ep["transitions"]
            try:
                obs = np.stack([t.obs for t in trs])
                nxt = np.empty_like(obs)
                nxt[:-1] = obs[1:]
                nxt[-1] = ep["final_obs"] if ep["final_obs"] is not None else obs[-1]
                state_rows = [t.state for t in trs if t.state is not None]
                states = np.stack(state_rows) if len(state_rows) == len(trs) else None
                executed_rows = [t.executed for t in trs if t.executed is not None]
                executed = np.stack(executed_rows) if len(executed_rows) == len(trs) else None
                episode = Episode(
                    obs=obs,
                    actions=np.stack([t.action for t in trs]),
                    next_obs=nxt,
                    action_mode=np.array([t.mode for t in trs], np.int8),
                    success=bool(ep["success"]),
                    states=states,
                    seed=int(ep["seed"]) if isinstance(ep["seed"], int) else -1,
                    robot=int(ep["robot"]),
                    attrs={
                        "participant_id": r["pid"],
                        "condition": r["condition"],
                        "algorithm": r["algorithm"],
                        "gating": r["gating"],
                        "run_id": r["id"],
                        "attempt": r["attempt"],
                        "run_status": r["status"],
                        "episode": ep["episode"],
                        "ended": ep["ended"],
                    },
                )
            except (ValueError, DatasetError) as e:
                raise ExportError(
                    f"run {r['id']} robot {ep['robot']}: the transitions' arrays do not stack "
                    f"(shapes differ within one episode, from event {trs[0].event_id}): {e}"
                ) from None
            masks.setdefault(f"condition_{r['condition']}", []).append(len(episodes))
            masks.setdefault(f"participant_{r['pid']}", []).append(len(episodes))
            episodes.append(episode)
            extra = {
                "event_ids": np.array([t.event_id for t in trs], np.int64),
                "fleet_steps": np.array(
                    [-1 if t.fleet_step is None else t.fleet_step for t in trs], np.int64
                ),
            }
            if executed is not None:
                extra["executed_actions"] = executed
            extras.append(extra)
    env_args, layout, source = _env_args(study, run_events)
    write_dataset(
        path,
        episodes,
        env_args=env_args,
        obs_layout=layout,
        source=f"thrifty-study export of {study.name!r}",
        masks=masks,
        extras=extras,
    )
    with h5py.File(path, "a") as f:
        data = f["data"]
        data.attrs["study"] = study.name
        data.attrs["env_args_source"] = source
        data.attrs["action_mode_meaning"] = "-1 offline, 0 robot, 1 human"
    return {"demos": len(episodes), "samples": sum(len(e) for e in episodes), "skipped_transitions": skipped}


# ------------------------------------------------------------------------------ export
def tlx_rows(study: Study, run_by_id: dict[int, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """tlx.csv: one ``rating`` row per participant x part x scale as stored (weight: the
    scale's pairwise weight 0-5, empty without weights), then for a part rated on all six
    scales (``mode = "full"``) two ``score`` rows: ``raw_tlx`` (mean of the six) and, with
    weights, ``weighted_tlx`` (sum of weight x rating / 15). ``part_status`` is the rated
    condition run's status; ``flagged`` is 1 when it is not ``completed`` (an answer about a
    part that did not complete: asked only with ``[tlx] ask_incomplete``)."""
    from study import tlx as tlxmod

    if run_by_id is None:
        run_by_id = {r["id"]: r for r in _all_runs(study)}
    names = {c.name: c for c in study.config.conditions}
    out: list[dict[str, Any]] = []
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in study.store.query(
        "SELECT t.*, p.participant_id AS pid, p.idx AS pidx FROM tlx t JOIN participant p "
        "ON p.id = t.participant ORDER BY p.idx, t.id"
    ):
        crun = run_by_id.get(r["condition_run"]) if r["condition_run"] else None
        cond = names.get(r["condition"])
        status = crun["status"] if crun else None
        row = {
            "participant_id": r["pid"],
            "condition": r["condition"],
            "algorithm": cond.algorithm if cond else None,
            "position": crun["position"] if crun else None,
            "part_status": status,
            "flagged": int(status != "completed"),
            "mode": r["mode"],
            "row_type": "rating",
            "scale": r["scale"],
            "value": r["value"],
            "weight": r["weight"],
            "run_id": r["condition_run"],
            "t_wall": r["t_wall"],
        }
        groups.setdefault((r["pid"], r["condition"]), []).append(row)
    for rows in groups.values():  # each part's ratings, then its scores
        out += rows
        ratings = {x["scale"]: x["value"] for x in rows}
        if rows[0]["mode"] != "full" or set(ratings) != set(tlxmod.FULL_SCALE_KEYS):
            continue
        weights = {x["scale"]: x["weight"] for x in rows}
        has_w = all(w is not None for w in weights.values())
        sc = tlxmod.scores(ratings, weights if has_w else None)
        for key in ("raw_tlx", "weighted_tlx"):
            if sc[key] is not None:
                out.append({**rows[-1], "row_type": "score", "scale": key, "value": sc[key], "weight": None})
    return out


def export_study(
    db_path: str | Path,
    out_dir: str | Path,
    *,
    overwrite: bool = False,
    only_participants: Sequence[str] | None = None,
) -> Path:
    """Export the study at ``db_path`` into ``out_dir`` (absent or empty); return ``out_dir``.
    ``only_participants``: only these participants' rows, events and demos (default: everyone)."""
    from study.codebook import CODEBOOK_FILE, write_codebook
    from study.withdrawal import withdrawn_participants

    out = Path(out_dir)
    with Study.open(db_path) as study, atomic_folder(out, overwrite, kind="export", protect=[db_path]) as tmp:
        counts: dict[str, Any] = {}
        keep = check_participants(study, only_participants)
        gone = withdrawn_participants(study)

        def kept(pid: str | None) -> bool:
            return keep is None or pid in keep

        participants = [p for p in study.participants() if kept(p.participant_id)]
        by_pk = {p.row_id: p for p in participants}
        progress = {p.participant_id: study.progress(p.participant_id) for p in participants}
        prow = []
        for p in participants:
            pr = progress[p.participant_id]
            prow.append(
                {
                    "participant_id": p.participant_id,
                    "participant_index": p.index,
                    "id_source": p.id_source,
                    "condition_order": condition_order_cell(p.order),
                    "state": pr.state,
                    "steps_done": pr.done,
                    "steps_total": pr.total,
                    "aborted_steps": sum(s.status == "aborted" for s in pr.steps),
                    "created_wall": p.created_wall,
                    "note": p.note,
                    "withdrawn": p.participant_id in gone,
                    "withdrawn_reason": gone[p.participant_id].reason if p.participant_id in gone else None,
                }
            )
        counts["participants.csv"] = _write_csv(tmp / "participants.csv", PARTICIPANTS_COLUMNS, prow)

        runs = _all_runs(study)
        run_by_id = {r["id"]: r for r in runs}
        nev = {
            r["run"]: r["n"]
            for r in study.store.query(
                "SELECT condition_run AS run, COUNT(*) AS n FROM events GROUP BY condition_run"
            )
        }
        srows = []
        for r in runs:
            if not kept(r["pid"]):
                continue
            dur = None
            continued = "continued" in str(r.get("flags") or "").split(",")
            if continued and r["started_wall"] is not None and r["ended_wall"] is not None:
                # resumed by another process: its monotonic clock does not compare with the first
                dur = _seconds(r["ended_wall"] - r["started_wall"])
            elif (
                r["started_mono"] is not None and r["ended_mono"] is not None and r["status"] != "interrupted"
            ):
                dur = _seconds(r["ended_mono"] - r["started_mono"])
            srows.append(
                {
                    **r,
                    "participant_id": r["pid"],
                    "duration_s": dur,
                    "events": nev.get(r["id"], 0),
                    "run_id": r["id"],
                }
            )
        counts["steps.csv"] = _write_csv(tmp / "steps.csv", STEPS_COLUMNS, srows)

        crows = [c for c in collect_condition_rows(study) if kept(c.participant_id)]
        crow = [{**c.as_csv(), "withdrawn": c.participant_id in gone} for c in crows]
        counts["conditions.csv"] = _write_csv(tmp / "conditions.csv", CONDITIONS_COLUMNS, crow)
        counts["operators.csv"] = _write_csv(
            tmp / "operators.csv", OPERATORS_COLUMNS, operator_rows(crows, gone)
        )

        def event_rows() -> Iterator[dict[str, Any]]:
            for e in study.store.iter_events():
                run = run_by_id.get(e.run) if e.run is not None else None
                p = by_pk.get(e.participant) if e.participant is not None else None
                if keep is not None and p is None:
                    continue  # a subset: only its participants' events
                yield {
                    "event_id": e.id,
                    "participant_id": p.participant_id if p else None,
                    "run_id": e.run,
                    "step_kind": run["kind"] if run else None,
                    "condition": run["condition"] if run else None,
                    "attempt": run["attempt"] if run else None,
                    "robot": e.robot,
                    "type": e.type,
                    "fleet_step": e.fleet_step,
                    "t_mono": e.t_mono,
                    "t_wall": e.t_wall,
                    "data": json.dumps(e.data, separators=(",", ":"), sort_keys=True),
                }

        counts["events.csv"] = _write_csv(tmp / "events.csv", EVENTS_COLUMNS, event_rows())

        counts["tlx.csv"] = _write_csv(
            tmp / "tlx.csv", TLX_COLUMNS, [t for t in tlx_rows(study, run_by_id) if kept(t["participant_id"])]
        )
        counts["interventions.csv"] = _write_csv(
            tmp / "interventions.csv", INTERVENTIONS_COLUMNS, intervention_rows(study, keep)
        )

        counts[TRANSITIONS_FILE] = write_transitions(study, tmp / TRANSITIONS_FILE, keep=keep)
        write_codebook(tmp / CODEBOOK_FILE)
        (tmp / "study_config.json").write_text(
            json.dumps(study.config.to_dict(), indent=2) + "\n", encoding="utf-8"
        )
        manifest = {
            "study": study.name,
            "database": str(Path(db_path).resolve()),
            "schema_version": study.store.schema_version(),
            "software": SOFTWARE,
            "exported_wall": time.time(),
            "participants": "all" if keep is None else sorted(keep),
            "withdrawn": sorted(gone),
            "rows": counts,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return out
