"""Per-condition metrics derived from a run's events (definitions documented in docs/DATA.md).

The counters are ``thrifty_core.counters.Counters`` folded over the stored events: the same
definition the live fleet updates as it emits, so the pages and the export agree.

All durations use ``t_mono`` (monotonic seconds) of events of one run attempt, which come from
one process, so differences are meaningful.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from thrifty_core.counters import (
    CONTROL_END,
    CONTROL_START,
    GAME_EVENTS,
    SLOW_REALTIME_FACTOR,
    Counters,
    HasEvent,
)
from thrifty_core.events import ConditionEnd, Event, GameMatch, HumanAction

# the events of a run: typed events, or stored rows (study.store.StoredEvent: read as .event)
_Ev = Event | HasEvent


@dataclass(frozen=True)
class ConditionMetrics:
    fleet_steps: int
    robot_successes: int
    pairs_found: int | None  # None: the run had no Concentration game (human-gated conditions)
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
    steps_planned: int | None = None  # condition_start's planned fleet steps
    speed: float | None = None  # the live run's speed (0 = unpaced); None if not recorded
    nominal_step_s: float | None = None  # nominal fleet time step (env step / speed)
    realtime_factor: float | None = None  # achieved against nominal; None when unpaced
    pace_s: float | None = None  # the study's seconds per fleet step at speed 1; None: real time
    clock: str | None = None  # real | virtual (simulate --clock virtual); None: not recorded

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def pace(self) -> str:
        """``unpaced`` (speed 0, or no pace recorded), ``slow`` (below 0.9x) or ``realtime``."""
        if self.realtime_factor is None:
            return "unpaced" if self.speed == 0 else ""  # "": no pace recorded (old data, fakes)
        return "slow" if self.realtime_factor < SLOW_REALTIME_FACTOR else "realtime"


def union_length(intervals: Iterable[tuple[float, float]]) -> float:
    """Total length covered by the intervals (overlaps counted once)."""
    total = 0.0
    span: tuple[float, float] | None = None  # the union's current piece
    for s, e in sorted((s, e) for s, e in intervals if e > s):
        if span is None or s > span[1]:
            if span is not None:
                total += span[1] - span[0]
            span = (s, e)
        else:
            span = (span[0], max(span[1], e))
    if span is not None:
        total += span[1] - span[0]
    return total


def human_control_intervals(events: Sequence[_Ev]) -> list[tuple[float, float]]:
    """(start, end) of each period a robot is under human control (``thrifty_core.counters``)."""
    return Counters.fold(events).control_intervals()


def queue_waits(events: Sequence[_Ev]) -> list[float]:
    """For each served request: ``help_served.t_mono - help_request.t_mono`` (same robot; the
    oldest unserved request of that robot). Requests never served are not included."""
    return list(Counters.fold(events).queue_waits)


def condition_metrics(events: Sequence[_Ev]) -> ConditionMetrics:
    """The metrics of one run attempt from its events (in id order): the counters are the fold
    of ``thrifty_core.counters`` (the one the live pages show), the durations come from it."""
    c = Counters.fold(events)
    waits = c.queue_waits
    return ConditionMetrics(
        fleet_steps=c.fleet_steps,
        robot_successes=c.robot_successes,
        pairs_found=c.pairs_found if c.game_played else None,
        episodes=c.episodes,
        help_requests=c.help_requests,
        interventions=c.interventions,
        human_actions=c.human_actions,
        robot_actions=c.robot_actions,
        human_teleop_s=union_length(c.control_intervals()),
        total_s=c.total_s,
        queue_wait_mean_s=sum(waits) / len(waits) if waits else None,
        queue_wait_max_s=max(waits) if waits else None,
        context_switches=c.context_switches,
        steps_planned=c.planned_steps,
        speed=c.speed,
        nominal_step_s=c.nominal_step_s,
        realtime_factor=c.realtime_factor(),
        pace_s=c.pace_s,
        clock=c.clock,
    )


@dataclass(frozen=True)
class OperatorMetrics:
    """One operator's share of a run (``operators.csv``; docs/DATA.md "Metric definitions")."""

    operator: int
    interventions: int  # control periods this operator began
    human_actions: int  # ``human_action`` events with this operator
    human_seconds: float  # the length of this operator's control periods
    robots_served: int  # distinct robots this operator held
    pairs_found: int | None = (
        0  # pairs in this operator's own game (seat 0: the participant's); None: no game
    )

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def operator_metrics(events: Sequence[_Ev], operators: int = 1) -> list[OperatorMetrics]:
    """Per operator 0..``operators``-1 (and any other operator the events name): the control
    periods (as :class:`~thrifty_core.counters.Counters` defines them) that operator began,
    their length, the robots they were on, and the operator's human actions. A period belongs
    to the operator of the event that began it (``help_served`` / ``takeover``; rows written
    before the field read as operator 0); one still open closes at the end of the run."""
    begun: dict[int, int] = {}
    actions: dict[int, int] = {}
    pairs: dict[int, int] = {}
    played: set[int] = set()  # operators whose own game ran
    spans: dict[int, list[tuple[float, float]]] = {}
    robots: dict[int, set[Any]] = {}
    open_: dict[Any, tuple[int, float]] = {}  # robot -> (operator, start)
    end: float | None = None
    last: float | None = None
    for x in events:
        e = x if isinstance(x, Event) else x.event
        t = float(e.t_mono)
        last = t
        if isinstance(e, CONTROL_START):
            if e.robot not in open_:
                op = int(e.operator)
                open_[e.robot] = (op, t)
                begun[op] = begun.get(op, 0) + 1
                robots.setdefault(op, set()).add(e.robot)
        elif isinstance(e, CONTROL_END):
            if e.robot in open_:
                op, t0 = open_.pop(e.robot)
                spans.setdefault(op, []).append((t0, t))
        elif isinstance(e, HumanAction):
            actions[int(e.operator)] = actions.get(int(e.operator), 0) + 1
        if isinstance(e, GAME_EVENTS):
            played.add(int(e.operator or 0))
        if isinstance(e, GameMatch):
            pairs[int(e.operator or 0)] = pairs.get(int(e.operator or 0), 0) + 1
        elif isinstance(e, ConditionEnd):
            end = t
    stop = end if end is not None else last
    for op, t0 in open_.values():
        spans.setdefault(op, []).append((t0, max(t0, stop if stop is not None else t0)))
    ids = sorted(set(range(max(1, int(operators)))) | set(begun) | set(actions) | set(pairs))
    return [
        OperatorMetrics(
            operator=op,
            interventions=begun.get(op, 0),
            human_actions=actions.get(op, 0),
            human_seconds=union_length(spans.get(op, [])),
            robots_served=len(robots.get(op, ())),
            pairs_found=pairs.get(op, 0) if op in played else None,
        )
        for op in ids
    ]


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
