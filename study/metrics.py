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

from thrifty_core.counters import SLOW_REALTIME_FACTOR, Counters, HasEvent
from thrifty_core.events import Event

# the events of a run: typed events, or stored rows (study.store.StoredEvent: read as .event)
_Ev = Event | HasEvent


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
        pairs_found=c.pairs_found,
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
