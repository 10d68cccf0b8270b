"""A logged condition attempt as a timeline for the replay page (``app/replay.py``), read from
the study file alone (no viser, no simulation).

Per fleet step ``k`` (0 .. N-1) and robot ``r``:

* ``states[r][k]``: the simulator state recorded with the robot's action event at step ``k``
  (the state *before* that step). A robot that did not act at ``k`` (it waited in the queue)
  had not moved since, so it shows the state of its next action (after its last one: its last);
* ``human[k]``: the robot under human control after the step's events (-1: none);
* ``queue[k]``: robots waiting in the help queue; ``pairs[k]``: Concentration pairs found so far
  (game events carry no fleet step: they are placed by their monotonic time);
* ``marks``: help requests, the start and end of each control period (who, when, why).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from study.protocol import Study
from study.store import decode_arrays


@dataclass(frozen=True)
class Attempt:
    """One attempt of a condition step."""

    run_id: int
    participant_id: str
    condition: str
    algorithm: str
    gating: str
    attempt: int
    status: str
    robots: int

    @property
    def label(self) -> str:
        return f"attempt {self.attempt} ({self.status})"


@dataclass(frozen=True)
class Mark:
    step: int
    robot: int | None
    kind: str  # help_request | help_served | takeover | help_ended | handback
    text: str  # who, when, why in words


@dataclass
class Timeline:
    attempt: Attempt
    steps: int
    states: list[np.ndarray]  # per robot: (steps, S); rows are NaN where nothing is known
    human: np.ndarray  # (steps,) int: the robot under human control, -1 none
    queue: np.ndarray  # (steps,) int
    pairs: np.ndarray  # (steps,) int
    t: np.ndarray  # (steps,) seconds since the attempt's first event (NaN where unknown)
    marks: list[Mark] = field(default_factory=list)
    step_s: float = 0.1  # seconds per fleet step when played at 1x
    task: str = "peg"

    def state(self, robot: int, step: int) -> np.ndarray | None:
        row = self.states[robot][step]
        return None if np.isnan(row).any() else row


def attempts(study: Study) -> list[Attempt]:
    """Every condition attempt that started, in participant, step and attempt order."""
    out = []
    for r in study.store.query(
        "SELECT r.id, r.condition, r.algorithm, r.gating, r.attempt, r.status, r.params, "
        "p.participant_id AS pid FROM condition_run r JOIN participant p ON p.id = r.participant "
        "WHERE r.kind = 'condition' AND r.started_wall IS NOT NULL ORDER BY p.idx, r.step_index, r.attempt"
    ):
        params = json.loads(r["params"] or "{}")
        out.append(
            Attempt(
                run_id=int(r["id"]),
                participant_id=r["pid"],
                condition=r["condition"],
                algorithm=r["algorithm"],
                gating=r["gating"] or "robot",
                attempt=int(r["attempt"]),
                status=r["status"],
                robots=int(params.get("robots") or 1),
            )
        )
    return out


def _fmt_t(t: float) -> str:
    return f"{t:.1f} s" if np.isfinite(t) else "?"


def load_timeline(study: Study, attempt: Attempt) -> Timeline:
    """The attempt's timeline (see the module docstring)."""
    rows = study.store.query(
        "SELECT id, type, robot, fleet_step, t_mono, data, "
        "CASE WHEN type IN ('robot_action', 'human_action') THEN arrays END AS arrays "
        "FROM events WHERE condition_run = ? ORDER BY id",
        [attempt.run_id],
    )
    robots = 0  # condition_start's (the run may override the config's), else the config's
    step_s = 0.1
    for r in rows:
        if r["type"] == "condition_start":
            d = json.loads(r["data"] or "{}")
            robots = robots or int(d.get("robots") or 0)
            if d.get("nominal_step_s"):
                step_s = float(d["nominal_step_s"])
    robots = robots or attempt.robots
    for r in rows:
        if r["robot"] is not None:
            robots = max(robots, int(r["robot"]) + 1)
    steps = max([int(r["fleet_step"]) for r in rows if r["fleet_step"] is not None] + [-1]) + 1
    steps = max(steps, 1)
    t0 = rows[0]["t_mono"] if rows else 0.0
    step_t = np.full(steps, np.nan)
    for r in rows:
        if r["fleet_step"] is not None and not step_t[r["fleet_step"]] <= r["t_mono"] - t0:
            step_t[r["fleet_step"]] = r["t_mono"] - t0
    known = np.where(np.isfinite(step_t))[0]
    t = np.interp(np.arange(steps), known, step_t[known]) if len(known) else step_t

    def step_of(r: dict[str, Any]) -> int:
        if r["fleet_step"] is not None:
            return int(r["fleet_step"])
        if not len(known):
            return 0
        return int(np.clip(np.searchsorted(t, r["t_mono"] - t0, side="right") - 1, 0, steps - 1))

    # states: the action events' arrays
    raw: list[dict[int, np.ndarray]] = [{} for _ in range(robots)]
    dim = 0
    for r in rows:
        if r["arrays"] is None or r["robot"] is None or r["fleet_step"] is None:
            continue
        st = decode_arrays(r["arrays"]).get("state")
        if st is None:
            continue
        st = np.asarray(st, dtype=np.float64).reshape(-1)
        dim = dim or len(st)
        if len(st) == dim:
            raw[int(r["robot"])].setdefault(int(r["fleet_step"]), st)
    states = []
    for rs in raw:
        arr = np.full((steps, dim), np.nan)
        if rs:  # each step: the robot's next action's state (after its last action: the last)
            ks = np.array(sorted(rs))
            table = np.stack([rs[int(k)] for k in ks])
            arr[:] = table[np.minimum(np.searchsorted(ks, np.arange(steps), side="left"), len(ks) - 1)]
        states.append(arr)

    human = np.full(steps, -1, dtype=int)
    queue = np.zeros(steps, dtype=int)
    pairs = np.zeros(steps, dtype=int)
    marks: list[Mark] = []
    waiting: list[int] = []
    on: int | None = None
    found = 0
    cur = 0
    for r in rows:
        k = step_of(r)
        while cur < k:  # carry the state so far up to this event's step
            human[cur], queue[cur], pairs[cur] = -1 if on is None else on, len(waiting), found
            cur += 1
        d = json.loads(r["data"] or "{}")
        rob = r["robot"]
        name = f"Robot {rob + 1}" if rob is not None else "?"
        when = _fmt_t(r["t_mono"] - t0)
        if r["type"] == "help_request":
            if rob not in waiting:
                waiting.append(rob)
            why = d.get("reason") or "?"
            scores = ", ".join(
                f"{x} {d[x]:.3g}" for x in ("novelty", "risk") if isinstance(d.get(x), (int, float))
            )
            marks.append(
                Mark(
                    k,
                    rob,
                    "help_request",
                    f"{name} asks for help at {when}: {why}" + (f" ({scores})" if scores else ""),
                )
            )
        elif r["type"] in ("help_served", "takeover"):
            if rob in waiting:
                waiting.remove(rob)
            if on != rob:
                on = rob
                who = (
                    f"the participant takes over {name} ({d.get('source', '?')})"
                    if r["type"] == "takeover"
                    else f"the participant serves {name} (waited {d.get('wait_s', 0):.1f} s)"
                )
                marks.append(Mark(k, rob, r["type"], f"{when}: {who}"))
        elif r["type"] in ("help_ended", "handback"):
            if d.get("served") is False and rob in waiting:
                waiting.remove(rob)
            if on == rob:
                on = None
                marks.append(
                    Mark(k, rob, r["type"], f"{when}: {name} back to the robot ({d.get('how', '?')})")
                )
        elif r["type"] == "game_match":  # the pairs_found counter: game_match events
            found += 1
    while cur < steps:
        human[cur], queue[cur], pairs[cur] = -1 if on is None else on, len(waiting), found
        cur += 1
    return Timeline(
        attempt=attempt,
        steps=steps,
        states=states,
        human=human,
        queue=queue,
        pairs=pairs,
        t=t,
        marks=marks,
        step_s=step_s,
        task=study.config.task.name,
    )
