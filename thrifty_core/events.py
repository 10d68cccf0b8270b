"""The one event interface between the fleet/app and whatever records a session.

The core and the app emit :class:`Event` objects to an :class:`EventSink`. The study layer
(``study.store``) implements a durable sink (SQLite, each event committed before ``emit``
returns); tests use :class:`ListSink`. The core never imports the study layer.

Every event carries both clocks: ``t_mono`` (``time.monotonic()``-like, for durations) and
``t_wall`` (Unix seconds, for humans). Clocks are injected so tests can run on fake time.

Event types (``Event.type``) and their ``data`` fields are listed in :data:`EVENT_TYPES`;
``docs/DATA.md`` documents them for study users.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

# type -> short description of its data fields (documentation and validation of names).
EVENT_TYPES: dict[str, str] = {
    "condition_start": "algorithm, condition index, planned fleet steps, robots",
    "condition_end": "reason (done|aborted|error), fleet steps run",
    "help_request": "robot asks for help: reason, queue position, novelty, risk",
    "help_served": "the request reaches the head of the queue and the human takes control; wait_s",
    "help_ended": "control returns to the robot: how (cede|hand_back|episode_end), duration_s, human_actions",
    "takeover": "human-gated: the person takes a robot (source: button|key)",
    "handback": "human-gated: the person returns a robot",
    "robot_action": "autonomous step: action, mode=0; arrays obs, action, state",
    "human_action": "teleop step: key, action, mode=1; arrays obs, action, state",
    "key_press": "raw teleop key from the browser: key, accepted, why (if not)",
    "key_dropped": "teleop key not applied: the page showed another robot than the one served, "
    "or had not confirmed it yet / its lockout ran: key, shown, served, why, view",
    "episode_end": "success, steps, human_actions, robot_actions",
    "reset": "a robot starts a new episode: seed",
    "success": "a robot completed the task",
    "policy_swap": "a retrained policy was swapped in: version, samples",
    "game_flip": "Concentration: card, face, game",
    "game_match": "Concentration: a pair found: face, pairs so far",
    "game_miss": "Concentration: two cards that do not match",
    "game_new": "Concentration: a new shuffled game: cards",
    "chime": "the chime was played: robot",
    "note": "free text from the experimenter or the app",
    "error": "something went wrong that the user saw: message",
    "worker_restarted": "a robot's simulator worker died or failed and was replaced: cause, exit_code, seconds, "
    "pid, restarts, t, resumed (step|reset|None); the robot goes on from its last committed state",
}


@dataclass
class Event:
    """One thing that happened. ``arrays`` hold numeric payloads (obs, action, sim state)."""

    type: str
    t_mono: float
    t_wall: float
    robot: int | None = None
    fleet_step: int | None = None
    data: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


class EventSink(Protocol):
    """Receives events. ``emit`` returns only once the event is durable (for durable sinks)."""

    def emit(self, event: Event) -> None: ...


class Clock(Protocol):
    def monotonic(self) -> float: ...

    def wall(self) -> float: ...


class SystemClock:
    """The real clocks."""

    def monotonic(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()


class FakeClock:
    """A clock that moves only when told to (tests)."""

    def __init__(self, start: float = 0.0, wall_offset: float = 1_700_000_000.0) -> None:
        self.now = float(start)
        self.wall_offset = wall_offset

    def monotonic(self) -> float:
        return self.now

    def wall(self) -> float:
        return self.now + self.wall_offset

    def advance(self, seconds: float) -> None:
        self.now += float(seconds)

    def sleep(self, seconds: float) -> None:
        self.advance(max(0.0, seconds))


class ListSink:
    """Keeps events in memory (tests, demo mode)."""

    def __init__(self) -> None:
        self.events: list[Event] = []
        self._lock = threading.Lock()

    def emit(self, event: Event) -> None:
        with self._lock:
            self.events.append(event)

    def of_type(self, *types: str) -> list[Event]:
        with self._lock:
            return [e for e in self.events if e.type in types]


class FanoutSink:
    """Sends each event to several sinks in order (e.g. the store, then live counters)."""

    def __init__(self, *sinks: EventSink) -> None:
        self.sinks = list(sinks)

    def emit(self, event: Event) -> None:
        for sink in self.sinks:
            sink.emit(event)


class Emitter:
    """Stamps events with both clocks and sends them to a sink.

    :meth:`deferred` holds events (already stamped) until the block ends, then writes them in
    order: the realtime driver starts a robot's step first and commits its events right after,
    so a slow disk never delays a key press's motion. Nothing is dropped: if writing fails, the
    error propagates as it would without deferral.
    """

    def __init__(self, sink: EventSink, clock: Clock | None = None) -> None:
        self.sink = sink
        self.clock = clock or SystemClock()
        self._listeners: list[Callable[[Event], None]] = []
        self._held: list[Event] | None = None
        self._hold_lock = threading.RLock()

    def __call__(
        self,
        type: str,
        *,
        robot: int | None = None,
        fleet_step: int | None = None,
        arrays: dict[str, np.ndarray] | None = None,
        **data: Any,
    ) -> Event:
        if type not in EVENT_TYPES:
            raise ValueError(f"unknown event type {type!r}")
        ev = Event(
            type=type,
            t_mono=self.clock.monotonic(),
            t_wall=self.clock.wall(),
            robot=robot,
            fleet_step=fleet_step,
            data=data,
            arrays=dict(arrays or {}),
        )
        with self._hold_lock:
            if self._held is not None:
                self._held.append(ev)
                return ev
        self._write(ev)
        return ev

    def _write(self, ev: Event) -> None:
        self.sink.emit(ev)
        for listener in self._listeners:
            listener(ev)

    def deferred(self):
        """Context manager: events emitted inside are written when it exits (in order)."""
        emitter = self

        class _Deferred:
            def __enter__(self_inner):
                emitter._hold_lock.acquire()
                self_inner.outer = emitter._held
                if emitter._held is None:
                    emitter._held = []
                return emitter

            def __exit__(self_inner, *exc):
                try:
                    if self_inner.outer is None:
                        held, emitter._held = emitter._held, None
                        for ev in held or []:
                            emitter._write(ev)
                finally:
                    emitter._hold_lock.release()
                return False

        return _Deferred()

    def add_listener(self, fn: Callable[[Event], None]) -> None:
        """Call ``fn`` after each event is durably emitted (live counters, UI)."""
        self._listeners.append(fn)
