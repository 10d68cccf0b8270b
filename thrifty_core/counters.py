"""The one definition of every counter of a condition, as a fold over its events.

:class:`Counters` is updated event by event (:meth:`Counters.apply`). The live fleet keeps two
folds with this class: ``Fleet.counters``, fed each event as the fleet emits it
(:class:`CountingEmitter`; the fleet's own rules and the condition's end totals read it), and
``Fleet.stored_counters``, fed each event once the emitter has written it (an emitter
listener), which the live page and the experimenter page show during the condition, so a page
never shows an event the file does not have. ``study.metrics`` folds the stored events of a run
with the same class for the export and the report. There is no second implementation: the
numbers a page shows at a condition's end are the numbers in ``conditions.csv``.

Definitions (docs/DATA.md "Metric definitions"):

* ``help_requests``: ``help_request`` events (robot-gated requests; a human-gated take-over is
  not a request);
* ``interventions``: control periods begun: ``help_served`` or ``takeover`` of a robot not
  already under human control;
* ``context_switches``: robot->human changes (interventions) plus human->robot changes: a
  ``help_ended`` / ``handback`` that closes an open period, unless ``how`` is
  ``condition_end`` (a period cut off by the end of the condition is not a switch);
* ``human_actions`` / ``robot_actions`` / ``robot_successes`` / ``episodes`` /
  ``pairs_found``: ``human_action`` / ``robot_action`` / ``success`` / ``episode_end`` /
  ``game_match`` events (``pairs_found``: the participant's game only; the games of operator
  seats 2..M carry ``operator`` and are counted per operator in ``operators.csv``; while no
  event of the participant's game has come — a human-gated condition has no game —
  ``as_dict`` gives None for it, as the export leaves it empty).

The fold also keeps what the durations need (control periods, queue waits, start and end
times, the fleet steps and the pace): see :meth:`Counters.control_intervals`.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from typing import Any, Protocol

from thrifty_core.events import (
    ConditionEnd,
    ConditionStart,
    EpisodeEnd,
    Event,
    GameFlip,
    GameMatch,
    GameMiss,
    GameNew,
    Handback,
    HelpEnded,
    HelpRequest,
    HelpServed,
    HumanAction,
    RobotAction,
    Success,
    Takeover,
)

COUNTER_NAMES: tuple[str, ...] = (
    "help_requests",
    "interventions",
    "context_switches",
    "human_actions",
    "robot_actions",
    "robot_successes",
    "episodes",
    "pairs_found",
)
# label of each counter on the pages (the same words as the export's column names)
COUNTER_LABELS: dict[str, str] = {
    "help_requests": "help requests",
    "interventions": "interventions",
    "context_switches": "context switches",
    "human_actions": "human actions",
    "robot_actions": "robot actions",
    "robot_successes": "robot successes",
    "episodes": "episodes",
    "pairs_found": "pairs found",
}
CONTROL_START: tuple[type[HelpServed], type[Takeover]] = (HelpServed, Takeover)  # robot -> human
CONTROL_END: tuple[type[HelpEnded], type[Handback]] = (HelpEnded, Handback)  # human -> robot
_SIMPLE: dict[type[Event], str] = {
    HumanAction: "human_actions",
    RobotAction: "robot_actions",
    Success: "robot_successes",
    EpisodeEnd: "episodes",
    GameMatch: "pairs_found",
    HelpRequest: "help_requests",
}
SLOW_REALTIME_FACTOR = 0.9  # below this a paced condition is flagged (timing depends on the machine)


class HasEvent(Protocol):
    """A stored event (``study.store.StoredEvent``): its typed event is ``.event``."""

    @property
    def event(self) -> Event: ...


def _typed(e: Event | HasEvent) -> Event:
    return e if isinstance(e, Event) else e.event


def realtime_factor(fleet_steps: int, nominal_step_s: float | None, elapsed_s: float | None) -> float | None:
    """Achieved speed against nominal: ``fleet_steps * nominal_step_s / elapsed_s``.

    1.0 = the fleet clock kept its nominal pace (one fleet time step per speed-scaled env step);
    below 1 the machine was too slow. None when unpaced (``nominal_step_s`` None or 0: speed 0)
    or nothing ran yet."""
    if not nominal_step_s or not elapsed_s or elapsed_s <= 0 or fleet_steps <= 0:
        return None
    return fleet_steps * float(nominal_step_s) / float(elapsed_s)


def _int(v: Any) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


GAME_EVENTS = (GameNew, GameFlip, GameMatch, GameMiss)
"""A Concentration game's events: a run without any of them for a game had no game there (a
human-gated condition has none), so its pairs found are empty, not 0."""


class Counters:
    """The fold. Thread-safe (the fleet thread and the UI thread may both feed it)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.help_requests = 0
        self.interventions = 0
        self.context_switches = 0
        self.human_actions = 0
        self.robot_actions = 0
        self.robot_successes = 0
        self.episodes = 0
        self.pairs_found = 0
        self.game_played = False  # the participant's Concentration game ran (any game event of it)
        self.handed_back = 0  # control periods ended by hand-back / cede / episode end
        # for the durations
        self.start_t: float | None = None  # first condition_start
        self.end_t: float | None = None  # last condition_end
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.planned_steps: int | None = None
        self.end_steps: int | None = None
        self.max_fleet_step = -1
        self.speed: float | None = None
        self.nominal_step_s: float | None = None
        self.pace_s: float | None = None  # the study's seconds per fleet step (None: real time)
        self.clock: str | None = None  # real | virtual (None: not recorded)
        self._open: dict[Any, float] = {}  # robot -> start of its open control period
        self._closed: list[tuple[float, float]] = []
        self._pending: dict[Any, float] = {}  # robot -> its oldest unserved request
        self.queue_waits: list[float] = []

    # ------------------------------------------------------------------ the fold
    def apply(self, e: Event | HasEvent) -> None:
        e = _typed(e)
        with self._lock:
            t = float(e.t_mono)
            if self.first_t is None:
                self.first_t = t
            self.last_t = t
            if e.fleet_step is not None:
                self.max_fleet_step = max(self.max_fleet_step, int(e.fleet_step))
            name = _SIMPLE.get(type(e))
            if isinstance(e, GameMatch) and e.operator:  # pairs_found: the participant's game only
                name = None
            if isinstance(e, GAME_EVENTS) and not e.operator:
                self.game_played = True
            if name is not None:
                setattr(self, name, getattr(self, name) + 1)
            if isinstance(e, HelpRequest):
                self._pending.setdefault(e.robot, t)
            if isinstance(e, HelpServed) and e.robot in self._pending:
                self.queue_waits.append(max(0.0, t - self._pending.pop(e.robot)))
            if isinstance(e, CONTROL_START):
                if e.robot not in self._open:
                    self._open[e.robot] = t
                    self.interventions += 1
                    self.context_switches += 1
            elif isinstance(e, CONTROL_END) and e.robot in self._open:
                self._closed.append((self._open.pop(e.robot), t))
                if e.how != "condition_end":
                    self.context_switches += 1
                    self.handed_back += 1
            elif isinstance(e, ConditionStart):
                if self.start_t is None:
                    self.start_t = t
                    self.planned_steps = _int(e.planned_steps)
                    sp = e.speed
                    self.speed = (
                        float(sp) if isinstance(sp, (int, float)) and not isinstance(sp, bool) else None
                    )
                    ns = e.nominal_step_s
                    self.nominal_step_s = float(ns) if isinstance(ns, (int, float)) and ns else None
                    ps = e.pace_s
                    self.pace_s = float(ps) if isinstance(ps, (int, float)) and ps else None
                    self.clock = e.clock if isinstance(e.clock, str) else None
            elif isinstance(e, ConditionEnd):
                self.end_t = t
                fs = _int(e.steps)
                if fs is not None:
                    self.end_steps = fs

    @classmethod
    def fold(cls, events: Iterable[Event | HasEvent]) -> Counters:
        c = cls()
        for e in events:
            c.apply(e)
        return c

    # ------------------------------------------------------------------ reading
    def as_dict(self) -> dict[str, int | None]:
        """The counters by their export names (COUNTER_NAMES); ``pairs_found`` is None while
        no game of the participant's has run (a human-gated condition: none, as exported)."""
        with self._lock:
            out: dict[str, int | None] = {k: getattr(self, k) for k in COUNTER_NAMES}
            if not self.game_played:
                out["pairs_found"] = None
            return out

    @property
    def fleet_steps(self) -> int:
        """``condition_end``'s fleet steps; without it the largest fleet_step (steps are numbered
        from 1: an event of step k has fleet_step k, the events before the first step 0)."""
        return self.end_steps if self.end_steps is not None else max(self.max_fleet_step, 0)

    @property
    def end_time(self) -> float | None:
        return self.end_t if self.end_t is not None else self.last_t

    @property
    def total_s(self) -> float | None:
        start = self.start_t if self.start_t is not None else self.first_t
        end = self.end_time
        return None if start is None or end is None else max(0.0, end - start)

    def control_intervals(self) -> list[tuple[float, float]]:
        """(start, end) of each control period; one still open closes at the end."""
        with self._lock:
            out = list(self._closed)
            end = self.end_time
            if end is not None:
                out += [(s, max(s, end)) for s in self._open.values()]
            return out

    def realtime_factor(self) -> float | None:
        return realtime_factor(self.fleet_steps, self.nominal_step_s, self.total_s)


class CountingEmitter:
    """An :class:`~thrifty_core.events.Emitter` that folds every event it emits into
    ``counters`` (everything else is the wrapped emitter's: ``deferred``, ``clock``...)."""

    def __init__(self, emitter: Any, counters: Counters) -> None:
        self._emitter = emitter
        self.counters = counters

    def __call__(self, event: Event | str, /, **fields: Any) -> Event:
        ev = self._emitter(event, **fields)
        self.counters.apply(ev)
        return ev

    def __getattr__(self, name: str) -> Any:
        return getattr(self._emitter, name)
