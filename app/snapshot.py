"""The app's state at one moment, typed: what the participant page, the experimenter page, the
dry-run bot (``thrifty-study bot``) and ``GET /debug/state`` read.

:class:`AppSnapshot` is built on the UI loop's thread (``app.server.ThriftyApp.snapshot``);
:class:`ConditionSnapshot` by :meth:`app.live.LiveCondition.snapshot` under the driver lock. The
debug endpoint sends ``AppSnapshot.to_json()`` (the dataclasses' ``asdict``, NaN and inf as
``null``); the bot reads it back with :meth:`AppSnapshot.from_json`. ``detail`` snapshots (the
debug endpoint's) also carry each robot's observation, the policy's action for it in
human-gated parts, the human-step latencies and the process's RSS; the UI loop's leave them out.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from thrifty_core.counters import SLOW_REALTIME_FACTOR

SNAPSHOT_VERSION = 1


@dataclass(frozen=True)
class RobotView:
    """One robot of the running condition."""

    robot: int
    mode: str  # thrifty_core.fleet.Mode's value: autonomous | waiting | human | resetting | stopped
    queue_position: int | None  # 1-based place in the help queue, None when not waiting
    successes: int
    episode: int
    t: int  # env steps in the episode
    busy: bool = False  # a command runs on its simulator
    pending: int = 0  # commands queued for it
    human_actions: int = 0
    served_at: float | None = None  # when its current help request was served (fleet clock)
    obs: list[float] | None = None  # detail only
    policy_action: list[float] | None = None  # detail only, human-gated: what the policy would do


@dataclass(frozen=True)
class DriverStats:
    ticks: int = 0
    control_steps: int = 0


@dataclass(frozen=True)
class ConditionSnapshot:
    """The running condition (app.live.LiveCondition.snapshot)."""

    name: str
    algorithm: str
    human_gated: bool
    fleet_step: int
    steps: int
    finished: bool
    serving: int | None
    queue: list[int]
    robots: list[RobotView]
    counters: dict[str, int | None]  # Counters.as_dict(): the export's names (pairs_found None: no game)
    policy_version: int = 0
    retraining: bool = False
    error: str | None = None
    # pace: achieved fleet steps per second against nominal (thrifty_core.counters.realtime_factor);
    # None when unpaced (speed 0) or before the first steps
    speed: float = 1.0
    nominal_step_s: float | None = None
    realtime_factor: float | None = None  # since condition_start (the export's, once finished)
    elapsed_s: float = 0.0
    # the same over the latest fleet steps (tick start to tick start, up to RECENT_PACE_S): what
    # the warning uses while the condition runs, so the start-up resets do not raise it
    recent_realtime_factor: float | None = None
    driver: DriverStats = field(default_factory=DriverStats)
    human_step_latency_ms: list[float] = field(default_factory=list)  # detail only: the latest 20
    # operator seats (issue 14): the robot each operator holds (None: none), the operators whose
    # seat has no page, the allocation policy
    operators: int = 1
    allocation: str = "fifo"
    holding: list[int | None] = field(default_factory=lambda: [None])
    away: list[int] = field(default_factory=list)

    @property
    def slow(self) -> bool:
        """Running below 0.9x real time: recently (while running), overall (once finished)."""
        f = self.realtime_factor if self.finished else self.recent_realtime_factor
        return f is not None and f < SLOW_REALTIME_FACTOR

    def robot_of(self, operator: int) -> int | None:
        """The robot ``operator`` holds (None: none, or no such operator)."""
        return self.holding[operator] if 0 <= operator < len(self.holding) else None


@dataclass(frozen=True)
class ActivityView:
    """What the participant page shows now (app.session.Activity, without its live objects)."""

    kind: str  # waiting | concentration | condition | tlx | done
    title: str
    instructions: str = ""
    version: int = 0  # bumps whenever the activity changes (the pages rebuild)
    step_index: int | None = None
    has_game: bool = False
    step_kind: str | None = None  # the protocol step's kind (study.protocol), in a session


@dataclass(frozen=True)
class PracticeProgress:
    """The robot-gated practice's progress against its rule (app.session.practice_progress)."""

    interventions: int
    min_interventions: int
    human_actions: int
    min_human_actions: int
    met: bool


@dataclass(frozen=True)
class TaskInfo:
    name: str
    action_scale: float


@dataclass(frozen=True)
class AppSnapshot:
    """The whole app, for the pages, the bot and the debug endpoint."""

    pid: int
    t_mono: float
    t_wall: float
    ready: bool
    task: TaskInfo
    message: str = ""  # the app's (start-up failure)
    controller_message: str = ""  # the session's (a part stopped, a refused action)
    participant_id: str | None = None  # the session's participant
    participant_client: int | None = None  # the viser client that holds the participant role
    clients: dict[str, str] = field(default_factory=dict)  # client id -> its role (app.roles.Role)
    seats: dict[str, int] = field(default_factory=dict)  # client id -> its operator seat (0-based)
    stats: dict[str, float] = field(default_factory=dict)  # the UI loop's counters
    bridge: dict[str, int] | None = None  # app.bridge.BridgeStats
    activity: ActivityView | None = None
    condition: ConditionSnapshot | None = None
    practice: PracticeProgress | None = None
    rss_kb: int | None = None  # detail only
    version: int = SNAPSHOT_VERSION

    @property
    def serving(self) -> int | None:
        """The robot under human control (None outside a condition or once it finished)."""
        c = self.condition
        return c.serving if c is not None and not c.finished else None

    def to_json(self) -> dict[str, Any]:
        """What ``GET /debug/state`` sends: ``asdict``, NaN and inf as None."""
        return _finite(asdict(self))

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> AppSnapshot:
        """The snapshot back from :meth:`to_json`'s JSON (keys it does not know are ignored)."""
        d = _known(cls, d)
        d["task"] = TaskInfo(**_known(TaskInfo, d["task"]))
        if d.get("activity") is not None:
            d["activity"] = ActivityView(**_known(ActivityView, d["activity"]))
        if d.get("practice") is not None:
            d["practice"] = PracticeProgress(**_known(PracticeProgress, d["practice"]))
        c = d.get("condition")
        if c is not None:
            c = _known(ConditionSnapshot, c)
            c["robots"] = [RobotView(**_known(RobotView, r)) for r in c["robots"]]
            c["driver"] = DriverStats(**_known(DriverStats, c.get("driver") or {}))
            d["condition"] = ConditionSnapshot(**c)
        return cls(**d)


def _known(cls: type, d: dict[str, Any]) -> dict[str, Any]:
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in d.items() if k in names}


def _finite(obj: Any) -> Any:
    """JSON-safe copy: NaN and inf become None."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


__all__ = [
    "ActivityView",
    "AppSnapshot",
    "ConditionSnapshot",
    "DriverStats",
    "PracticeProgress",
    "RobotView",
    "SNAPSHOT_VERSION",
    "TaskInfo",
]
