"""The fleet's decision logic: N robots, one gating controller, one FIFO help queue.

This is a pure state machine ("functional core"): it never sleeps, starts threads or touches a
simulator. A driver (``thrifty_core.fleet.driver``) feeds it inputs and executes the commands it
returns:

* :meth:`Fleet.tick` — one **fleet time step**: every autonomous robot that is not busy gets a
  gating decision and either takes one env step (``Step`` command) or asks for help (joins the
  queue and holds still). Robots waiting in the queue, under human control or resetting hold
  still for that step. A condition lasts ``steps`` fleet time steps.
* :meth:`Fleet.step_done` / :meth:`Fleet.reset_done` — a command finished.
* :meth:`Fleet.human_key` / :meth:`Fleet.human_action` — the person acted on the robot they
  control (each press is one env step; nothing is recorded while they do nothing).
* :meth:`Fleet.take_over` / :meth:`Fleet.hand_back` — human-gated mode (HG-DAgger).

Robot-gated: a robot that asks for help waits in the queue; one request is served at a time
(``serving``); the controller's cede rule (checked after every human step) or the end of the
episode hands the robot back, and the next queued robot is served. Human-gated: robots never
ask; the person takes any robot and hands it back.

All times come from the injected clock (fake in tests). Events go to the injected emitter.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

import numpy as np

from thrifty_core import events as ev
from thrifty_core.control import Control
from thrifty_core.counters import Counters, CountingEmitter
from thrifty_core.errors import ThriftyError
from thrifty_core.events import Emitter
from thrifty_core.fleet.queue import HelpQueue, QueueEntry
from thrifty_core.keys import KeyboardTeleop, UnknownKeyError

MAX_PENDING_HUMAN = 3  # key presses buffered while the held robot is still executing a step


class Mode(StrEnum):
    """A robot's state in the fleet (who controls it follows: HUMAN is under human control)."""

    AUTONOMOUS = "autonomous"
    WAITING = "waiting"  # asked for help, in the queue, holding still
    HUMAN = "human"  # under human control
    RESETTING = "resetting"
    STOPPED = "stopped"  # the condition is over


@dataclass
class RobotDecision:
    """What the gating controller says about an autonomous robot's state."""

    ask_help: bool
    reason: str
    action: np.ndarray
    novelty: float = math.nan
    risk: float = math.nan


class Controller(Protocol):
    """The robot policy plus its gating rule (see ``thrifty_core.learning``; an agent is adapted
    by ``thrifty_core.agent_controller.AgentController``)."""

    @property
    def robot_gated(self) -> bool: ...

    def decide_robot(self, obs: np.ndarray) -> RobotDecision: ...

    def decide_human(self, obs: np.ndarray, human_action: np.ndarray) -> tuple[bool, str]:
        """After the human acted at ``obs``: should control return to the robot? (cede)"""
        ...

    def end_episode(self) -> None:
        """An episode ended (online threshold re-tuning hooks in here)."""
        ...


@dataclass
class Step:
    robot: int
    action: np.ndarray  # what the simulator executes
    label: np.ndarray  # what is recorded as the actor's action (differs when noise is injected)
    mode: Control  # who acts (the stored events keep its integer: Control.action_mode)
    key: str | None = None


@dataclass
class Reset:
    robot: int
    seed: int


Command = Step | Reset


@dataclass
class HelpRequest:
    reason: str
    requested_at: float
    requested_step: int
    served_at: float | None = None
    first_action_at: float | None = None
    human_actions: int = 0
    source: str = "robot"  # robot (robot-gated request) or button/key (human-gated take-over)


@dataclass
class RobotState:
    id: int
    mode: Mode = Mode.RESETTING
    obs: np.ndarray | None = None
    busy: bool = False  # a command is executing
    episode: int = 0
    seed: int = 0
    t: int = 0
    successes: int = 0
    episodes_done: int = 0
    human_actions: int = 0  # this condition
    robot_actions: int = 0
    episode_human_actions: int = 0
    episode_robot_actions: int = 0
    gripper: float = -1.0
    request: HelpRequest | None = None
    pending: deque = field(default_factory=lambda: deque(maxlen=MAX_PENDING_HUMAN))
    teleop: KeyboardTeleop = field(default_factory=KeyboardTeleop)
    take_over_pending: str | None = None  # the source of a take-over waiting for the robot
    last_reason: str = ""
    last_novelty: float = math.nan
    last_risk: float = math.nan


# The fleet's counters (Fleet.counters) are the one fold over its events (thrifty_core.counters):
# the fleet feeds it every event it emits, so the live pages show what the export computes.


@dataclass
class Label:
    """One supervisor-labelled state (for D_h) or robot transition (for D_r)."""

    robot: int
    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    mode: Control
    success: bool
    done: bool


class Fleet:
    """N robots under one controller. See the module docstring for the protocol."""

    def __init__(
        self,
        n_robots: int,
        controller: Controller,
        emit: Emitter,
        *,
        steps: int = 350,
        human_gated: bool | None = None,
        seeds: Callable[[int, int], int] | None = None,
        human_noise_std: float = 0.0,
        rng: np.random.Generator | None = None,
        on_label: Callable[[Label], None] | None = None,
    ) -> None:
        if n_robots < 1:
            raise ThriftyError(f"a fleet needs at least one robot, got {n_robots}")
        if steps < 1:
            raise ThriftyError(f"a condition needs at least one fleet time step, got {steps}")
        self.controller = controller
        self.counters = Counters()
        self.emit = CountingEmitter(emit, self.counters)  # every event the fleet emits is counted
        self.clock = emit.clock
        self.steps = int(steps)
        self.human_gated = (not controller.robot_gated) if human_gated is None else human_gated
        self.robots = [RobotState(i) for i in range(n_robots)]
        self.queue = HelpQueue()
        self.serving: int | None = None
        self.fleet_step = 0
        self.finished = False
        self._seeds = seeds or (lambda robot, episode: 1000 * robot + episode)
        self.human_noise_std = float(human_noise_std)
        self._rng = rng or np.random.default_rng(0)
        self.on_label = on_label
        self._listeners: list[Callable[[], None]] = []

    # ------------------------------------------------------------------ setup
    def start(self) -> list[Command]:
        """Begin the condition: reset every robot."""
        cmds: list[Command] = []
        for r in self.robots:
            cmds.append(self._reset_cmd(r))
        return cmds

    def add_listener(self, fn: Callable[[], None]) -> None:
        """``fn()`` after every state change (UI refresh)."""
        self._listeners.append(fn)

    # ------------------------------------------------------------------ queries
    def ready_for_tick(self) -> bool:
        """True when no autonomous step or reset is still executing."""
        if self.finished:
            return False
        return not any(r.busy and r.mode in (Mode.AUTONOMOUS, Mode.RESETTING) for r in self.robots)

    # ------------------------------------------------------------------ the clock
    def tick(self) -> list[Command]:
        """Advance one fleet time step; return the commands to execute."""
        if self.finished:
            return []
        if not self.ready_for_tick():
            raise ThriftyError("tick while autonomous robots are still stepping")
        if self.fleet_step >= self.steps:
            return self.finish("done")
        self.fleet_step += 1
        cmds: list[Command] = []
        for r in self.robots:
            if r.mode is not Mode.AUTONOMOUS or r.busy or r.obs is None:
                continue
            d = self.controller.decide_robot(r.obs)
            r.last_reason, r.last_novelty, r.last_risk = d.reason, d.novelty, d.risk
            if d.ask_help and not self.human_gated:
                self._request_help(r, d)
            else:
                cmds.append(self._step_cmd(r, np.asarray(d.action, dtype=np.float64), Control.ROBOT))
        cmds.extend(self._serve_next())
        self._changed()
        return cmds

    # ------------------------------------------------------------------ completions
    def step_done(
        self,
        cmd: Step,
        obs_before: np.ndarray,
        state_before: np.ndarray | None,
        obs: np.ndarray,
        success: bool,
        done: bool,
        info: dict[str, Any],
    ) -> list[Command]:
        r = self.robots[cmd.robot]
        r.busy = False
        executed = np.asarray(info.get("executed_action", cmd.action), dtype=np.float64)
        r.gripper = float(executed[4])
        r.t = int(info.get("t", r.t + 1))
        human = cmd.mode is Control.HUMAN
        arrays = {"obs": obs_before, "action": cmd.label, "executed": executed}
        if state_before is not None:
            arrays["state"] = state_before
        action_event = ev.HumanAction if human else ev.RobotAction
        self.emit(
            action_event(
                robot=r.id,
                fleet_step=self.fleet_step,
                arrays=arrays,
                mode=cmd.mode.action_mode,
                key=cmd.key,
                episode=r.episode,
                t=r.t,
                success=bool(success),
                done=bool(done),
            )
        )
        if human:
            r.human_actions += 1
            r.episode_human_actions += 1
            if r.request is not None:
                r.request.human_actions += 1
        else:
            r.robot_actions += 1
            r.episode_robot_actions += 1
        if self.on_label is not None:
            self.on_label(Label(r.id, obs_before, cmd.label, obs, cmd.mode, bool(success), bool(done)))
        r.obs = obs
        cmds: list[Command] = []
        if success:
            r.successes += 1
            self.emit(ev.Success(robot=r.id, fleet_step=self.fleet_step, episode=r.episode, t=r.t))
        if self.finished:
            r.mode = Mode.STOPPED  # a step that was in flight when the condition ended
            r.pending.clear()
            if done:
                self._emit_episode_end(r, bool(success))
        elif done:
            cmds.extend(self._end_episode(r, bool(success)))
        elif human and r.mode is Mode.HUMAN:
            if not self.human_gated:
                cede, why = self.controller.decide_human(obs_before, cmd.label)
                if cede:
                    self._end_help(r, "cede", why)
                    cmds.extend(self._serve_next())
            if r.mode is Mode.HUMAN and r.pending:
                key, action = r.pending.popleft()
                cmds.append(self._step_cmd(r, action, Control.HUMAN, key=key))
        elif r.take_over_pending:
            source, r.take_over_pending = r.take_over_pending, None
            self._begin_takeover(r, source)
        self._changed()
        return cmds

    def reset_done(self, cmd: Reset, obs: np.ndarray) -> list[Command]:
        r = self.robots[cmd.robot]
        r.busy = False
        r.obs = obs
        r.t = 0
        r.gripper = -1.0
        r.episode_human_actions = r.episode_robot_actions = 0
        if self.finished:
            r.mode = Mode.STOPPED
        else:
            r.mode = Mode.AUTONOMOUS
            self.emit(ev.Reset(robot=r.id, fleet_step=self.fleet_step, seed=cmd.seed, episode=r.episode))
        cmds: list[Command] = []
        if r.take_over_pending and not self.finished:
            source, r.take_over_pending = r.take_over_pending, None
            self._begin_takeover(r, source)
        self._changed()
        return cmds

    # ------------------------------------------------------------------ the human
    def human_key(self, robot: int, key: str, shown: int | None = None) -> tuple[list[Command], str]:
        """A teleop key for ``robot``. Returns (commands, outcome) where outcome is
        ``"ok"``, ``"queued"``, or why the key was refused (it is still logged). ``shown``
        (the robot the page showed, see :meth:`shown_key`) goes into the ``key_press`` event."""
        r = self._robot(robot)
        if r.mode is not Mode.HUMAN:
            self.emit(
                ev.KeyPress(
                    robot=robot,
                    fleet_step=self.fleet_step,
                    key=key,
                    accepted=False,
                    why="not under human control",
                )
            )
            return [], "not under human control"
        try:
            action = r.teleop.action(key)
        except UnknownKeyError as exc:
            self.emit(
                ev.KeyPress(
                    robot=robot,
                    fleet_step=self.fleet_step,
                    key=str(key)[:16],
                    accepted=False,
                    why="unknown key",
                )
            )
            return [], str(exc)
        return self._human_act(r, action, key, None if shown is None else int(shown))

    def shown_key(
        self, shown: int | None, key: str, hold: str | None = None, view: int | None = None
    ) -> tuple[list[Command], str]:
        """A teleop key from a page whose teleop view showed robot ``shown`` (None: none).

        It is applied only if ``shown`` is the robot under human control now and the app has
        no reason to hold it (``hold``, e.g. the page has not confirmed the new robot yet, or
        the lockout after a switch runs). Otherwise it is recorded as ``key_dropped`` (shown
        vs served robot) and returns ``(, "dropped")``; a key with no robot shown and none
        served is a refused ``key_press`` as before. A key is never applied to a robot the
        page did not show."""
        served = self.serving
        if hold is None and shown is not None and shown == served:
            return self.human_key(shown, key, shown=shown)
        if shown is None and served is None:
            self.emit(
                ev.KeyPress(
                    fleet_step=self.fleet_step,
                    key=str(key)[:16],
                    accepted=False,
                    why="no robot under human control",
                )
            )
            return [], "no robot under human control"
        if hold is None:
            hold = "robot not shown" if shown != served else "held"
        self.emit(
            ev.KeyDropped(
                robot=shown,
                fleet_step=self.fleet_step,
                key=str(key)[:16],
                shown=shown,
                served=served,
                why=str(hold)[:64],
                view=view,
            )
        )
        return [], "dropped"

    def human_action(self, robot: int, action: np.ndarray) -> tuple[list[Command], str]:
        """A continuous supervisor action for ``robot`` (scripted supervisors, tests)."""
        r = self._robot(robot)
        if r.mode is not Mode.HUMAN:
            return [], "not under human control"
        return self._human_act(r, np.asarray(action, dtype=np.float64), None)

    def take_over(self, robot: int, source: str = "button") -> list[Command]:
        """Human-gated: the person takes ``robot`` (handing back any robot they held)."""
        if not self.human_gated:
            raise ThriftyError("take-over is only available in human-gated mode")
        if self.finished:
            return []
        r = self._robot(robot)
        if r.mode is Mode.HUMAN:
            return []
        cmds: list[Command] = []
        if self.serving is not None and self.serving != robot:
            cmds.extend(self.hand_back(self.serving))
        if r.busy or r.mode is Mode.RESETTING:
            r.take_over_pending = source  # applied when its current command finishes
        else:
            self._begin_takeover(r, source)
        self._changed()
        return cmds

    def hand_back(self, robot: int) -> list[Command]:
        """Human-gated: return ``robot`` to autonomous mode."""
        if not self.human_gated:
            raise ThriftyError(
                "hand-back is only available in human-gated mode (robot-gated "
                "robots are handed back by the algorithm's cede rule)"
            )
        r = self._robot(robot)
        r.take_over_pending = None
        if r.mode is Mode.HUMAN:
            self._end_help(r, "hand_back", "human")
        self._changed()
        return []

    # ------------------------------------------------------------------ ending
    def finish(self, reason: str) -> list[Command]:
        """End the condition: close open requests, stop every robot."""
        if self.finished:
            return []
        for r in self.robots:
            if r.mode is Mode.HUMAN:
                self._end_help(r, "condition_end", reason)
            elif r.mode is Mode.WAITING:
                self.queue.remove(r.id)
                self.emit(
                    ev.HelpEnded(
                        robot=r.id,
                        fleet_step=self.fleet_step,
                        how="condition_end",
                        duration_s=0.0,
                        human_actions=0,
                        served=False,
                        wait_s=self.clock.monotonic() - (r.request.requested_at if r.request else 0.0),
                    )
                )
                r.request = None
            r.mode = Mode.STOPPED if not r.busy else r.mode
            r.pending.clear()
        self.finished = True
        totals: dict[str, Any] = {f"total_{k}": v for k, v in self.counters.as_dict().items()}
        self.emit(ev.ConditionEnd(fleet_step=self.fleet_step, reason=reason, steps=self.fleet_step, **totals))
        self._changed()
        return []

    # ------------------------------------------------------------------ internals
    def _robot(self, robot: int) -> RobotState:
        if not isinstance(robot, int) or not 0 <= robot < len(self.robots):
            raise ThriftyError(f"no robot {robot!r}; robots are 0..{len(self.robots) - 1}")
        return self.robots[robot]

    def _step_cmd(self, r: RobotState, action: np.ndarray, mode: Control, key: str | None = None) -> Step:
        r.busy = True
        executed = action
        if mode is Control.HUMAN and self.human_noise_std > 0:
            # every action dim, gripper included, as the authors' LazyDAgger (issue 13)
            executed = np.clip(action + self._rng.normal(0, self.human_noise_std, action.shape), -1, 1)
        return Step(r.id, executed, action, mode, key)

    def _reset_cmd(self, r: RobotState) -> Reset:
        r.mode = Mode.RESETTING
        r.busy = True
        r.seed = int(self._seeds(r.id, r.episode))
        return Reset(r.id, r.seed)

    def _human_act(
        self, r: RobotState, action: np.ndarray, key: str | None, shown: int | None = None
    ) -> tuple[list[Command], str]:
        if r.request is not None and r.request.first_action_at is None:
            r.request.first_action_at = self.clock.monotonic()
        if r.busy:
            if len(r.pending) >= MAX_PENDING_HUMAN:
                self.emit(
                    ev.KeyPress(
                        robot=r.id,
                        fleet_step=self.fleet_step,
                        key=key,
                        accepted=False,
                        why="busy: too many presses while the robot moves",
                        shown=shown,
                    )
                )
                return [], "busy"
            r.pending.append((key, action))
            self.emit(
                ev.KeyPress(
                    robot=r.id, fleet_step=self.fleet_step, key=key, accepted=True, queued=True, shown=shown
                )
            )
            return [], "queued"
        self.emit(
            ev.KeyPress(
                robot=r.id, fleet_step=self.fleet_step, key=key, accepted=True, queued=False, shown=shown
            )
        )
        return [self._step_cmd(r, action, Control.HUMAN, key=key)], "ok"

    def _request_help(self, r: RobotState, d: RobotDecision) -> None:
        now = self.clock.monotonic()
        r.mode = Mode.WAITING
        r.request = HelpRequest(d.reason, now, self.fleet_step)
        pos = self.queue.push(QueueEntry(r.id, now, self.fleet_step, d.reason))
        self.emit(
            ev.HelpRequest(
                robot=r.id,
                fleet_step=self.fleet_step,
                reason=d.reason,
                queue_position=pos,
                novelty=_num(d.novelty),
                risk=_num(d.risk),
                chime=self.serving is None and pos == 1,
            )
        )

    def _serve_next(self) -> list[Command]:
        if self.serving is not None or not len(self.queue) or self.finished:
            return []
        entry = self.queue.pop()
        r = self.robots[entry.robot]
        now = self.clock.monotonic()
        r.mode = Mode.HUMAN
        self.serving = r.id
        if r.request is not None:
            r.request.served_at = now
        r.teleop.reset(r.gripper)
        self.emit(
            ev.HelpServed(
                robot=r.id,
                fleet_step=self.fleet_step,
                wait_s=now - entry.requested_at,
                reason=entry.reason,
                queue_left=len(self.queue),
            )
        )
        self.emit(ev.Chime(robot=r.id, fleet_step=self.fleet_step))
        return []

    def _begin_takeover(self, r: RobotState, source: str) -> None:
        now = self.clock.monotonic()
        r.mode = Mode.HUMAN
        r.request = HelpRequest("human", now, self.fleet_step, served_at=now, source=source)
        r.teleop.reset(r.gripper)
        self.serving = r.id
        self.emit(ev.Takeover(robot=r.id, fleet_step=self.fleet_step, source=source))

    def _end_help(self, r: RobotState, how: str, why: str) -> None:
        now = self.clock.monotonic()
        req = r.request
        served = req.served_at if req and req.served_at is not None else now
        first = req.first_action_at if req else None
        ended = ev.Handback if self.human_gated else ev.HelpEnded
        self.emit(
            ended(
                robot=r.id,
                fleet_step=self.fleet_step,
                how=how,
                why=why,
                duration_s=now - served,
                human_actions=req.human_actions if req else 0,
                served=True,
                first_action_delay_s=(first - served) if first is not None else None,
            )
        )
        r.request = None
        r.pending.clear()
        r.mode = Mode.AUTONOMOUS
        if self.serving == r.id:
            self.serving = None

    def _end_episode(self, r: RobotState, success: bool) -> list[Command]:
        if r.mode is Mode.HUMAN:
            self._end_help(r, "episode_end", "success" if success else "horizon")
        self._emit_episode_end(r, success)
        self.controller.end_episode()
        cmds: list[Command] = [self._reset_cmd(r)]
        cmds.extend(self._serve_next())
        return cmds

    def _emit_episode_end(self, r: RobotState, success: bool) -> None:
        self.emit(
            ev.EpisodeEnd(
                robot=r.id,
                fleet_step=self.fleet_step,
                episode=r.episode,
                success=success,
                steps=r.t,
                human_actions=r.episode_human_actions,
                robot_actions=r.episode_robot_actions,
            )
        )
        r.episodes_done += 1
        r.episode += 1

    def _changed(self) -> None:
        for fn in self._listeners:
            fn()


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)
