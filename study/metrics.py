"""Per-condition metrics derived from a run's events (definitions documented in docs/DATA.md).

All durations use ``t_mono`` (monotonic seconds) of events of one run attempt, which come from
one process, so differences are meaningful.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol


class _Ev(Protocol):
    type: str
    robot: int | None
    fleet_step: int | None
    t_mono: float
    data: dict[str, Any]


CONTROL_START = ("help_served", "takeover")  # robot -> human
CONTROL_END = ("help_ended", "handback")  # human -> robot


@dataclass(frozen=True)
class ConditionMetrics:
    fleet_steps: int
    robot_successes: int
    pairs_found: int
    episodes: int
    help_requests: int
    interventions: int
    human_actions: int
    robot_actions: int
    human_teleop_s: float
    total_s: float | None
    queue_wait_mean_s: float | None
    queue_wait_max_s: float | None
    context_switches: int

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def union_length(intervals: Iterable[tuple[float, float]]) -> float:
    """Total length covered by the intervals (overlaps counted once)."""
    total = 0.0
    cur_s = cur_e = None
    for s, e in sorted((s, e) for s, e in intervals if e > s):
        if cur_e is None or s > cur_e:
            if cur_e is not None:
                total += cur_e - cur_s  # type: ignore[operator]
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    if cur_e is not None:
        total += cur_e - cur_s  # type: ignore[operator]
    return total


def _end_time(events: Sequence[_Ev]) -> float | None:
    for e in reversed(events):
        if e.type == "condition_end":
            return e.t_mono
    return events[-1].t_mono if events else None


def _control_periods(events: Sequence[_Ev]) -> tuple[list[tuple[float, float]], int, int]:
    """Pair control events per robot: (intervals, periods begun, periods ended by an event).

    A period begins at ``help_served`` or ``takeover`` of a robot not already under human
    control, and ends at that robot's next ``help_ended`` or ``handback``. A ``help_ended``
    with no period open (e.g. a request withdrawn unserved at the end of the condition) ends
    nothing. A period still open at the end closes at ``condition_end`` (or the run's last
    event) without counting as an ending event."""
    end = _end_time(events)
    open_at: dict[Any, float] = {}
    out: list[tuple[float, float]] = []
    begun = ended = 0
    for e in events:
        if e.type in CONTROL_START:
            if e.robot not in open_at:
                open_at[e.robot] = e.t_mono
                begun += 1
        elif e.type in CONTROL_END and e.robot in open_at:
            out.append((open_at.pop(e.robot), e.t_mono))
            ended += 1
    for start in open_at.values():
        if end is not None:
            out.append((start, max(start, end)))
    return out, begun, ended


def human_control_intervals(events: Sequence[_Ev]) -> list[tuple[float, float]]:
    """(start, end) of each period a robot is under human control (see _control_periods)."""
    return _control_periods(events)[0]


def queue_waits(events: Sequence[_Ev]) -> list[float]:
    """For each served request: ``help_served.t_mono - help_request.t_mono`` (same robot; the
    oldest unserved request of that robot). Requests never served are not included."""
    pending: dict[Any, float] = {}
    waits: list[float] = []
    for e in events:
        if e.type == "help_request":
            pending.setdefault(e.robot, e.t_mono)
        elif e.type == "help_served" and e.robot in pending:
            waits.append(max(0.0, e.t_mono - pending.pop(e.robot)))
    return waits


def condition_metrics(events: Sequence[_Ev]) -> ConditionMetrics:
    """The metrics of one run attempt from its events (in id order)."""
    events = list(events)
    count = {t: 0 for t in ("success", "game_match", "episode_end", "help_request",
                            "human_action", "robot_action")}
    fleet_steps = None
    max_step = -1
    start = None
    for e in events:
        if e.type in count:
            count[e.type] += 1
        if e.type == "condition_start" and start is None:
            start = e.t_mono
        if e.type == "condition_end":
            for key in ("fleet_steps", "steps"):
                fs = e.data.get(key)
                if isinstance(fs, int) and not isinstance(fs, bool):
                    fleet_steps = fs
                    break
        if e.fleet_step is not None:
            max_step = max(max_step, e.fleet_step)
    if fleet_steps is None:
        fleet_steps = max_step + 1
    if start is None and events:
        start = events[0].t_mono
    end = _end_time(events)
    total = None if start is None or end is None else max(0.0, end - start)
    waits = queue_waits(events)
    intervals, begun, ended = _control_periods(events)
    return ConditionMetrics(
        fleet_steps=fleet_steps,
        robot_successes=count["success"],
        pairs_found=count["game_match"],
        episodes=count["episode_end"],
        help_requests=count["help_request"],
        interventions=begun,
        human_actions=count["human_action"],
        robot_actions=count["robot_action"],
        human_teleop_s=union_length(intervals),
        total_s=total,
        queue_wait_mean_s=sum(waits) / len(waits) if waits else None,
        queue_wait_max_s=max(waits) if waits else None,
        context_switches=begun + ended,
    )


def mean_sd(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (n - 1); sd is None for fewer than 2 values."""
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not vals:
        return None, None
    m = sum(vals) / len(vals)
    if len(vals) < 2:
        return m, None
    var = sum((v - m) ** 2 for v in vals) / (len(vals) - 1)
    return m, math.sqrt(var)
