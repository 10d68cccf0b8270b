"""The one event interface between the fleet/app and whatever records a session.

Every event type is one frozen dataclass below (a subclass of :class:`Event`, named by its
``type``); the catalogue (:data:`EVENT_CLASSES`, :data:`EVENT_TYPES`, the table in
``docs/DATA.md``: :func:`catalogue_markdown`) is derived from the classes. The core and the app
build these objects and send them through an :class:`Emitter`, which stamps both clocks and
hands them to an :class:`EventSink`. The study layer (``study.store``) implements a durable sink
(SQLite, each event committed before ``emit`` returns) and decodes stored rows back into the
classes (:func:`decode_event`, with the one mapping of old rows' field names:
:data:`LEGACY_FIELDS`); tests use :class:`ListSink`. The core never imports the study layer.

Every event carries both clocks: ``t_mono`` (``time.monotonic()``-like, for durations) and
``t_wall`` (Unix seconds, for humans). Clocks are injected so tests can run on fake time.

The stored ``data`` of an event (:attr:`Event.data`) is its fields other than the envelope
(``robot``, ``fleet_step``, the clocks, ``arrays``); a field declared with :func:`optional` is
left out while it is None (it was absent from that event before the classes existed).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Protocol

import numpy as np

_ENVELOPE = ("robot", "fleet_step", "t_mono", "t_wall", "arrays")
_OMIT_NONE = "omit_none"


def optional() -> Any:
    """A data field that may be absent: default None, and left out of ``data`` while None."""
    return field(default=None, metadata={_OMIT_NONE: True})


@dataclass(frozen=True, kw_only=True, eq=False)
class Event:
    """One thing that happened (the base of every event class). ``arrays`` hold numeric
    payloads (obs, action, sim state); ``t_mono``/``t_wall`` are stamped by the Emitter."""

    type: ClassVar[str] = ""
    robot: int | None = None
    fleet_step: int | None = None
    t_mono: float = 0.0
    t_wall: float = 0.0
    arrays: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        name = cls.__dict__.get("type")
        if not name:
            return  # an abstract base (shared fields), not an event type
        if name in EVENT_CLASSES:
            raise TypeError(f"event type {name!r} is defined twice")
        EVENT_CLASSES[name] = cls

    @classmethod
    def data_fields(cls) -> tuple[dataclasses.Field, ...]:
        return tuple(f for f in dataclasses.fields(cls) if f.name not in _ENVELOPE)

    @property
    def data(self) -> dict[str, Any]:
        """The event's data fields as stored (optional fields left out while None)."""
        out: dict[str, Any] = {}
        for f in self.data_fields():
            v = getattr(self, f.name)
            if v is None and f.metadata.get(_OMIT_NONE):
                continue
            out[f.name] = v
        return out


# type -> class; filled by Event.__init_subclass__ as the classes below are defined
EVENT_CLASSES: dict[str, type[Event]] = {}


# ---------------------------------------------------------------------------- conditions
@dataclass(frozen=True, kw_only=True, eq=False)
class ConditionStart(Event):
    """A condition begins: `algorithm`, `name` (the condition), **`planned_steps`** (planned
    fleet steps), `robots`, `human_gated`; **`speed`** (the app's `--speed`; 0 = unpaced) and
    **`nominal_step_s`** (the nominal fleet time step, pace / speed; null when unpaced);
    **`pace_s`** (the study's seconds per fleet step at speed 1; absent: real time, the env
    step) and **`clock`** (`real`, or `virtual` for a simulated run on a virtual clock);
    **`env_kwargs`** (the task's `TaskSpec.env_kwargs`) and **`obs_layout`**
    (`TaskSpec.obs_layout`) for the HDF5 attributes. Old rows' `condition`, `fleet_steps` and
    `env_args` are read as `name`, `planned_steps` and `env_kwargs`"""

    type: ClassVar[str] = "condition_start"
    algorithm: str | None = optional()
    name: str | None = optional()
    planned_steps: int | None = optional()
    robots: int | None = optional()
    human_gated: bool | None = optional()
    speed: float | None = optional()
    nominal_step_s: float | None = None
    pace_s: float | None = optional()
    clock: str | None = optional()
    env_kwargs: Mapping[str, Any] | None = optional()
    obs_layout: Mapping[str, Any] | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class ConditionEnd(Event):
    """A condition ends: `reason` (done, aborted, error, or e.g. "ended by the experimenter"),
    **`steps`** (fleet steps run; old rows' `fleet_steps` is read as `steps`),
    `total_<counter>` (the live counters at the end, see below)"""

    type: ClassVar[str] = "condition_end"
    reason: str
    steps: int | None = optional()
    total_help_requests: int | None = optional()
    total_interventions: int | None = optional()
    total_context_switches: int | None = optional()
    total_human_actions: int | None = optional()
    total_robot_actions: int | None = optional()
    total_robot_successes: int | None = optional()
    total_episodes: int | None = optional()
    total_pairs_found: int | None = optional()


# ---------------------------------------------------------------------------- help and control
@dataclass(frozen=True, kw_only=True, eq=False)
class HelpRequest(Event):
    """A robot asks for help: `reason`, `queue_position`, `novelty`, `risk` (null when not
    finite), `chime` (it is first in the queue and nobody is served)"""

    type: ClassVar[str] = "help_request"
    reason: str
    queue_position: int
    novelty: float | None = None
    risk: float | None = None
    chime: bool | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class HelpServed(Event):
    """The request reaches the head of the queue and the human takes control: `wait_s`,
    `reason`, `queue_left`, `operator` (who serves it: 0 with one person, and in old rows)"""

    type: ClassVar[str] = "help_served"
    wait_s: float
    operator: int = 0
    reason: str | None = optional()
    queue_left: int | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class _ControlEnded(Event):
    """Shared fields of the two ends of a control period."""

    how: str
    why: str | None = optional()
    duration_s: float | None = optional()
    human_actions: int | None = None
    served: bool | None = optional()
    first_action_delay_s: float | None = None
    wait_s: float | None = optional()
    operator: int | None = 0  # who held the robot (None: an unserved request); old rows: 0


@dataclass(frozen=True, kw_only=True, eq=False)
class HelpEnded(_ControlEnded):
    """Control returns to the robot: **`how`** (cede, hand_back, episode_end, condition_end;
    with several operators also preempted, hard_reset), `why`, `duration_s`, `human_actions`,
    `served` (false: a queued request withdrawn unserved, then `wait_s`),
    `first_action_delay_s`, `operator` (who held it, 0 with one person; null if unserved)"""

    type: ClassVar[str] = "help_ended"


@dataclass(frozen=True, kw_only=True, eq=False)
class Takeover(Event):
    """Human-gated: the person takes a robot (`source`: button or key; `operator`: who, 0 with
    one person)"""

    type: ClassVar[str] = "takeover"
    source: str
    operator: int = 0


@dataclass(frozen=True, kw_only=True, eq=False)
class Handback(_ControlEnded):
    """Human-gated: the person returns a robot (fields as `help_ended`)"""

    type: ClassVar[str] = "handback"


@dataclass(frozen=True, kw_only=True, eq=False)
class ConstraintViolation(Event):
    """The robot's state violates a constraint (`constraint`: object_off_table,
    out_of_workspace; `episode`, `t`): it holds still until an operator comes, who spends a
    hard reset of `hard_reset_steps` fleet steps on it; then the episode is reset"""

    type: ClassVar[str] = "constraint_violation"
    constraint: str
    episode: int | None = optional()
    t: int | None = optional()
    hard_reset_steps: int | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class OperatorAway(Event):
    """An operator's seat lost its page (`away` true: the tab closed) or has one again (false),
    with several operators (`operator`); their held robot waits meanwhile under FIFO"""

    type: ClassVar[str] = "operator_away"
    operator: int
    away: bool


# ---------------------------------------------------------------------------- actions and keys
@dataclass(frozen=True, kw_only=True, eq=False)
class _Action(Event):
    """Shared fields of the two action events (one finished env step)."""

    mode: int = 0
    key: str | None = None
    episode: int | None = optional()
    t: int | None = optional()
    success: bool | None = optional()
    done: bool | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class RobotAction(_Action):
    """Autonomous step: **`mode`** = 0, `episode`, `t`, `success`, `done`; arrays **`obs`**
    (before the step), **`action`** (the label), **`executed`** (after noise), **`state`**"""

    type: ClassVar[str] = "robot_action"
    mode: int = 0


@dataclass(frozen=True, kw_only=True, eq=False)
class HumanAction(_Action):
    """Teleop step: `key`, **`mode`** = 1, `episode`, `t`, `success`, `done`, `operator` (whose
    action: 0 with one person, and in old rows); arrays **`obs`**, **`action`**, **`executed`**,
    **`state`**"""

    type: ClassVar[str] = "human_action"
    mode: int = 1
    operator: int = 0


@dataclass(frozen=True, kw_only=True, eq=False)
class KeyPress(Event):
    """A teleop key: `key`, `accepted`, `why` (if not), `queued` (it waits for the robot's
    step); `shown` (keys from the participant's page: the robot its teleop view showed when the
    key was pressed, always equal to `robot` for an accepted key)"""

    type: ClassVar[str] = "key_press"
    key: str | None
    accepted: bool
    why: str | None = optional()
    queued: bool | None = optional()
    shown: int | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class KeyDropped(Event):
    """A teleop key that was **not applied** because it was not aimed at the robot under
    control: **`robot`** = `shown`, the robot the page showed when the key was pressed (null:
    none); data `key`, `shown`, `served` (the robot under human control when the key arrived;
    null: none), `why` (`robot not shown`: the page showed another robot; `view not confirmed`:
    the served robot changed and the page had not yet confirmed it shows the new one;
    `lockout`: confirmed less than `key_lockout_s` ago, default 0.3 s; `no teleop view`;
    `not armed`: the server had already disarmed the page's teleop keys, e.g. between a
    hand-back and a take-over that waits for the robot's step, and the page sent the key before
    it heard of it),
    `view` (the page's view number). The page then says "Now: Robot N". Take-over digits and
    Hand back are never held or dropped"""

    type: ClassVar[str] = "key_dropped"
    key: str
    shown: int | None
    served: int | None
    why: str
    view: int | None = None


# ---------------------------------------------------------------------------- episodes
@dataclass(frozen=True, kw_only=True, eq=False)
class EpisodeEnd(Event):
    """An episode ends: `episode`, **`success`**, `steps`, `human_actions`, `robot_actions`"""

    type: ClassVar[str] = "episode_end"
    episode: int | None = optional()
    success: bool
    steps: int
    human_actions: int
    robot_actions: int


@dataclass(frozen=True, kw_only=True, eq=False)
class Reset(Event):
    """A robot starts a new episode: **`seed`**, `episode`"""

    type: ClassVar[str] = "reset"
    seed: int
    episode: int | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class Success(Event):
    """A robot completed the task: `episode`, `t`"""

    type: ClassVar[str] = "success"
    episode: int | None = optional()
    t: int | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class PolicySwap(Event):
    """A retrained policy was swapped in: `version`, `swaps` (swaps so far)"""

    type: ClassVar[str] = "policy_swap"
    version: int
    swaps: int


# ---------------------------------------------------------------------------- Concentration
@dataclass(frozen=True, kw_only=True, eq=False)
class GameFlip(Event):
    """Concentration: `card`, `face`, `game`, `operator` (the game events of operator seats 2..M,
    each with its own game; absent: the participant's, operator 0)"""

    type: ClassVar[str] = "game_flip"
    card: int
    face: str | int | None  # the card's picture (the fake session numbers them)
    game: int
    operator: int | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class GameMatch(Event):
    """Concentration: a pair found: `face`, `pairs` (pairs so far in this game),
    `total_pairs` (in all games), `game`, `operator` (as in `game_flip`)"""

    type: ClassVar[str] = "game_match"
    face: str | int | None
    pairs: int
    total_pairs: int | None = optional()
    game: int
    operator: int | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class GameMiss(Event):
    """Concentration: two `cards` that do not match, `game`, `operator` (as in `game_flip`)"""

    type: ClassVar[str] = "game_miss"
    cards: Sequence[int | None]
    game: int
    operator: int | None = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class GameNew(Event):
    """Concentration: a new shuffled game: `cards`, `game`, `operator` (as in `game_flip`)"""

    type: ClassVar[str] = "game_new"
    cards: int
    game: int
    operator: int | None = optional()


# ---------------------------------------------------------------------------- the rest
@dataclass(frozen=True, kw_only=True, eq=False)
class Chime(Event):
    """The chime was played (for `robot`)"""

    type: ClassVar[str] = "chime"


@dataclass(frozen=True, kw_only=True, eq=False)
class Note(Event):
    """Free `text` from the experimenter or the app"""

    type: ClassVar[str] = "note"
    text: Any = optional()


@dataclass(frozen=True, kw_only=True, eq=False)
class Error(Event):
    """Something went wrong that the user saw: `message`"""

    type: ClassVar[str] = "error"
    message: str


@dataclass(frozen=True, kw_only=True, eq=False)
class WorkerRestarted(Event):
    """A robot's simulator worker process died (e.g. SIGKILL, a crash) or failed a command and
    was replaced; **`robot`** and **`fleet_step`** as for every event; data: `cause` (e.g.
    "simulator worker died (killed by SIGKILL)"), `exit_code` (the old process's: negative = the
    signal number, null if it was still running), `seconds` (how long the replacement took),
    `pid` (the new process), `restarts` (replacements of this worker since the app started), `t`
    (the episode step it was put back at), `resumed` (`step` or `reset`: the command that was
    running and is run again; null if none). The robot goes on from its last committed state
    (the state after its last finished env step); the command that was running when the worker
    died left no event, so every action event is one finished step"""

    type: ClassVar[str] = "worker_restarted"
    cause: str
    exit_code: int | None
    seconds: float
    pid: int | None
    restarts: int
    t: int | None
    resumed: str | None


# ---------------------------------------------------------------------------- the catalogue
def _doc(cls: type[Event]) -> str:
    return " ".join((cls.__doc__ or "").split())


# type -> its description (derived from the classes' docstrings)
EVENT_TYPES: dict[str, str] = {name: _doc(cls) for name, cls in EVENT_CLASSES.items()}

# The ONE read-side compatibility mapping: field names that earlier versions (and the old fake
# session driver) wrote, by event type, -> today's name. Applied by decode_event only when the
# new name is absent; the stored row is never changed.
LEGACY_FIELDS: dict[str, dict[str, str]] = {
    "condition_start": {"fleet_steps": "planned_steps", "condition": "name", "env_args": "env_kwargs"},
    "condition_end": {"fleet_steps": "steps"},
}


class UnknownEventType(ValueError):
    """A type name that no event class has."""


def event_class(type_name: str) -> type[Event]:
    try:
        return EVENT_CLASSES[type_name]
    except KeyError:
        raise UnknownEventType(f"unknown event type {type_name!r}") from None


def upgrade_data(type_name: str, data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with old field names mapped to today's (:data:`LEGACY_FIELDS`)."""
    out = dict(data)
    for old, new in LEGACY_FIELDS.get(type_name, {}).items():
        if old in out and new not in out:
            out[new] = out.pop(old)
    return out


def decode_event(
    type_name: str,
    data: Mapping[str, Any],
    *,
    robot: int | None = None,
    fleet_step: int | None = None,
    t_mono: float = 0.0,
    t_wall: float = 0.0,
    arrays: Mapping[str, np.ndarray] | None = None,
) -> Event:
    """A stored event (type name, data dict, envelope) as its class. Old field names are mapped
    (:func:`upgrade_data`); fields the class does not know are ignored (the raw data stays
    with the stored row); a field the row lacks is its default, or None."""
    cls = event_class(type_name)
    d = upgrade_data(type_name, data)
    kw: dict[str, Any] = {}
    for f in cls.data_fields():
        if f.name in d:
            kw[f.name] = d[f.name]
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            kw[f.name] = None  # an old or hand-made row without it (read as before: missing = None)
    return cls(
        robot=robot, fleet_step=fleet_step, t_mono=t_mono, t_wall=t_wall, arrays=dict(arrays or {}), **kw
    )


def catalogue_markdown() -> str:
    """The event table of ``docs/DATA.md`` (a test checks the file holds exactly this)."""
    lines = ["| type | class | data fields | meaning |", "|---|---|---|---|"]
    for name, cls in EVENT_CLASSES.items():
        fields_ = ", ".join(f"`{f.name}`" for f in cls.data_fields()) or "—"
        lines.append(f"| `{name}` | `{cls.__name__}` | {fields_} | {_doc(cls)} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- sinks and clocks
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

    def of_type(self, *types: str | type[Event]) -> list[Event]:
        """The events of these types (type names or classes)."""
        names = {t if isinstance(t, str) else t.type for t in types}
        with self._lock:
            return [e for e in self.events if e.type in names]


class Emitter:
    """Stamps events with both clocks and sends them to a sink.

    Call it with an event object (``emit(HelpRequest(robot=0, reason=..., ...))``); by name
    (``emit("note", text=...)``) it builds the same class (unknown names and fields raise).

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

    def __call__(self, event: Event | str, /, **fields: Any) -> Event:
        if isinstance(event, str):
            event = event_class(event)(**fields)
        elif fields:
            raise TypeError("pass an event object or a type name with fields, not both")
        elif not isinstance(event, Event) or not event.type:
            raise UnknownEventType(f"not an event: {event!r}")
        ev = dataclasses.replace(event, t_mono=self.clock.monotonic(), t_wall=self.clock.wall())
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

    def deferred(self) -> _Deferred:
        """Context manager: events emitted inside are written when it exits (in order)."""
        return _Deferred(self)

    def add_listener(self, fn: Callable[[Event], None]) -> None:
        """Call ``fn`` after each event is durably emitted (live counters, UI)."""
        self._listeners.append(fn)


class _Deferred:
    def __init__(self, emitter: Emitter) -> None:
        self.emitter = emitter
        self.outer: list[Event] | None = None

    def __enter__(self) -> Emitter:
        em = self.emitter
        em._hold_lock.acquire()
        self.outer = em._held
        if em._held is None:
            em._held = []
        return em

    def __exit__(self, *exc: object) -> Literal[False]:
        em = self.emitter
        try:
            if self.outer is None:
                held, em._held = em._held, None
                for ev in held or []:
                    em._write(ev)
        finally:
            em._hold_lock.release()
        return False
