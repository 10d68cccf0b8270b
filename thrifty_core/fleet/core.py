"""The fleet's decision logic: N robots, one gating controller, M operators, one help queue.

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

Robot-gated: a robot that asks for help waits in the queue; each of the M operators serves one
request at a time (who holds which robot is the :class:`~thrifty_core.fleet.allocation.Allocator`'s
state; ``serving`` is operator 0's robot); the controller's cede rule (checked after every human
step) or the end of the episode hands the robot back, and the next queued robot is served. The
allocation policy decides who is served: FIFO (the default; with M = 1 the paper's study,
event for event) serves the queue in order the moment an operator is free; a preemptive policy
(``fleet-thrifty``, ``cur``, ``random``) re-allocates the operators once per fleet step, after
the gating decisions, and may give an operator a robot that did not ask or take one away after
the minimum intervention time (``how = "preempted"``). Human-gated: robots never ask; each
operator takes any robot and hands it back (FIFO only).

Constraints (optional ``constraints(obs) -> name | None``): a robot whose state violates one
(``constraint_violation``) holds still and joins the queue until an operator comes; the operator
then spends a hard reset of ``hard_reset_steps`` fleet steps on it (mode ``HARD_RESET``), after
which its episode ends unsuccessfully and it is reset.

Human input names its operator (default 0, the one person of the paper's study); the events
where a person acts carry it (``operator``).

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
from thrifty_core.fleet.allocation import AllocationPolicy, Allocator, Candidate, make_policy
from thrifty_core.fleet.queue import HelpQueue, QueueEntry
from thrifty_core.keys import KeyboardTeleop, UnknownKeyError

MAX_PENDING_HUMAN = 3  # key presses buffered while the held robot is still executing a step


class Mode(StrEnum):
    """A robot's state in the fleet (who controls it follows: HUMAN is under human control)."""

    AUTONOMOUS = "autonomous"
    WAITING = "waiting"  # asked for help, in the queue, holding still
    HUMAN = "human"  # under human control
    HARD_RESET = "hard_reset"  # violated a constraint; its operator is resetting it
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
    operator: int | None = None  # whose action (human steps)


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
    take_over_operator: int = 0  # who takes it
    violation: str | None = None  # the constraint violated (until its hard reset is done)
    violations: int = 0  # this condition
    hard_reset_left: int = 0
    request_seq: int | None = None  # the order of its open request (allocation)
    last_reason: str = ""
    last_novelty: float = math.nan
    last_risk: float = math.nan


# The fleet's counters (Fleet.counters) are the one fold over its events (thrifty_core.counters):
# the fleet feeds it every event it emits; Fleet.stored_counters is the same fold fed each event
# once it is written, so the live pages show what the export computes from the file.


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
    """N robots under one controller and M operators. See the module docstring for the protocol."""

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
        operators: int = 1,
        allocation: str | AllocationPolicy = "fifo",
        min_intervention_steps: int = 0,
        hard_reset_steps: int = 0,
        constraints: Callable[[np.ndarray], str | None] | None = None,
        allocation_rng: np.random.Generator | None = None,
        max_robots: int = 64,
    ) -> None:
        if n_robots < 1:
            raise ThriftyError(f"a fleet needs at least one robot, got {n_robots}")
        if steps < 1:
            raise ThriftyError(f"a condition needs at least one fleet time step, got {steps}")
        self.controller = controller
        self.counters = Counters()
        self.emit = CountingEmitter(emit, self.counters)  # every event the fleet emits is counted
        # the same fold as each event is written (the emitter calls its listeners after the sink
        # took it): what pages show, never ahead of the file, where ``counters`` can be ahead by
        # the events of a deferred block not yet committed (docs/RELIABILITY.md)
        self.stored_counters = Counters()
        emit.add_listener(self.stored_counters.apply)
        self.clock = emit.clock
        self.steps = int(steps)
        self.human_gated = (not controller.robot_gated) if human_gated is None else human_gated
        self.robots = [RobotState(i) for i in range(n_robots)]
        self.queue = HelpQueue()
        policy = make_policy(allocation) if isinstance(allocation, str) else allocation
        if self.human_gated and policy.preemptive:
            raise ThriftyError(f"allocation {policy.name!r} needs a robot-gated fleet (human-gated: fifo)")
        # who holds which robot; its own generator, so the fleet's noise draws stay as they were
        self.allocator = Allocator(
            policy,
            robots=n_robots,
            operators=operators,
            min_intervention_steps=min_intervention_steps,
            rng=allocation_rng if allocation_rng is not None else np.random.default_rng(0),
            max_robots=max_robots,
            serve_requests=True,
        )
        if hard_reset_steps < 0:
            raise ThriftyError(f"hard_reset_steps must be >= 0, got {hard_reset_steps}")
        self.hard_reset_steps = int(hard_reset_steps)
        self.constraints = constraints
        self.fleet_step = 0
        self.finished = False
        self._seeds = seeds or (lambda robot, episode: 1000 * robot + episode)
        self.human_noise_std = float(human_noise_std)
        self._rng = rng or np.random.default_rng(0)
        self.on_label = on_label
        self._listeners: list[Callable[[], None]] = []
        self._request_seq = 0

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
    @property
    def operators(self) -> int:
        return self.allocator.operators

    @property
    def serving(self) -> int | None:
        """The robot operator 0 holds (the one person of the paper's study), or None."""
        return self.allocator.robot_of(0)

    def robot_of(self, operator: int) -> int | None:
        """The robot ``operator`` holds, or None."""
        return self.allocator.robot_of(operator)

    def operator_of(self, robot: int) -> int | None:
        """The operator holding ``robot``, or None."""
        return self.allocator.operator_of(robot)

    def held(self) -> dict[int, int]:
        """operator -> robot, for every operator holding one."""
        return {a.operator: a.robot for a in self.allocator.assignments}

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
        cmds: list[Command] = self._hard_resets()
        going: list[tuple[RobotState, RobotDecision]] = []
        for r in self.robots:
            if r.mode is not Mode.AUTONOMOUS or r.busy or r.obs is None:
                continue
            d = self.controller.decide_robot(r.obs)
            r.last_reason, r.last_novelty, r.last_risk = d.reason, d.novelty, d.risk
            if d.ask_help and not self.human_gated:
                self._request_help(r, d)
            else:
                going.append((r, d))
        if self.allocator.policy.preemptive:
            self._reallocate()
        for r, d in going:
            if r.mode is Mode.AUTONOMOUS:  # not given to an operator by the allocation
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
        common: dict[str, Any] = dict(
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
        if human:
            self.emit(ev.HumanAction(operator=cmd.operator or 0, **common))
        else:
            self.emit(ev.RobotAction(**common))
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
        elif self._violated(r, obs):
            cmds.extend(self._serve_next())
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
            self._begin_takeover(r, source, r.take_over_operator)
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
            self._begin_takeover(r, source, r.take_over_operator)
        self._changed()
        return cmds

    # ------------------------------------------------------------------ the human
    def human_key(
        self, robot: int, key: str, shown: int | None = None, operator: int = 0
    ) -> tuple[list[Command], str]:
        """A teleop key from ``operator`` for ``robot``. Returns (commands, outcome) where
        outcome is ``"ok"``, ``"queued"``, or why the key was refused (it is still logged).
        ``shown`` (the robot the page showed, see :meth:`shown_key`) goes into the ``key_press``
        event."""
        r = self._robot(robot)
        self._check_operator(operator)
        if r.mode is not Mode.HUMAN or self.operator_of(robot) != operator:
            why = "not under human control" if r.mode is not Mode.HUMAN else "held by another operator"
            self.emit(ev.KeyPress(robot=robot, fleet_step=self.fleet_step, key=key, accepted=False, why=why))
            return [], why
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
        return self._human_act(r, action, key, None if shown is None else int(shown), operator)

    def shown_key(
        self,
        shown: int | None,
        key: str,
        hold: str | None = None,
        view: int | None = None,
        operator: int = 0,
    ) -> tuple[list[Command], str]:
        """A teleop key from ``operator``'s page whose teleop view showed robot ``shown``
        (None: none).

        It is applied only if ``shown`` is the robot this operator controls now and the app has
        no reason to hold it (``hold``, e.g. the page has not confirmed the new robot yet, or
        the lockout after a switch runs). Otherwise it is recorded as ``key_dropped`` (shown
        vs served robot) and returns ``(, "dropped")``; a key with no robot shown and none
        served is a refused ``key_press`` as before. A key is never applied to a robot the
        page did not show."""
        self._check_operator(operator)
        served = self.robot_of(operator)
        if hold is None and shown is not None and shown == served:
            return self.human_key(shown, key, shown=shown, operator=operator)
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

    def human_action(self, robot: int, action: np.ndarray, operator: int = 0) -> tuple[list[Command], str]:
        """A continuous supervisor action from ``operator`` for ``robot`` (scripted
        supervisors, tests)."""
        r = self._robot(robot)
        self._check_operator(operator)
        if r.mode is not Mode.HUMAN:
            return [], "not under human control"
        if self.operator_of(robot) != operator:
            return [], "held by another operator"
        return self._human_act(r, np.asarray(action, dtype=np.float64), None, None, operator)

    def take_over(self, robot: int, source: str = "button", operator: int = 0) -> list[Command]:
        """Human-gated: ``operator`` takes ``robot`` (handing back any robot they held). A robot
        another operator holds, or has asked for first (a take-over pending until its step ends),
        is left with them, and this operator keeps what they hold."""
        if not self.human_gated:
            raise ThriftyError("take-over is only available in human-gated mode")
        if self.finished:
            return []
        r = self._robot(robot)
        self._check_operator(operator)
        if r.mode is Mode.HUMAN or r.mode is Mode.HARD_RESET:
            return []
        if r.take_over_pending and r.take_over_operator != operator:
            return []  # another operator asked first: as if they held it, this operator keeps theirs
        held = self.robot_of(operator)
        cmds: list[Command] = []
        if held is not None and held != robot:
            cmds.extend(self.hand_back(held))
        for other in self.robots:  # a take-over of this operator's still pending elsewhere
            if other.take_over_pending and other.take_over_operator == operator and other.id != robot:
                other.take_over_pending = None
        if r.busy or r.mode is Mode.RESETTING:
            r.take_over_pending = source  # applied when its current command finishes
            r.take_over_operator = operator
        else:
            self._begin_takeover(r, source, operator)
        self._changed()
        return cmds

    def hand_back(self, robot: int) -> list[Command]:
        """Human-gated: return ``robot`` to autonomous mode (whoever holds it)."""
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

    def set_away(self, operator: int, away: bool) -> list[Command]:
        """``operator``'s seat is empty (their tab closed) or taken again (the app's operator
        seats). An away operator gets no new robot; one who holds a robot keeps it under FIFO
        (the robot waits, its request keeps its place), while a preemptive policy may free it
        for another operator at its next allocation (:meth:`Allocator.set_away`). Back under
        FIFO: the queue is served to them at once."""
        self._check_operator(operator)
        if self.allocator.is_away(operator) != bool(away):  # a change: recorded (operator_away)
            self.emit(ev.OperatorAway(fleet_step=self.fleet_step, operator=operator, away=bool(away)))
        self.allocator.set_away(operator, bool(away))
        cmds = [] if away else self._serve_next()
        self._changed()
        return cmds

    # ------------------------------------------------------------------ ending
    def finish(self, reason: str) -> list[Command]:
        """End the condition: close open requests, stop every robot."""
        if self.finished:
            return []
        for r in self.robots:
            if r.mode in (Mode.HUMAN, Mode.HARD_RESET):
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
                        operator=None,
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

    def _check_operator(self, operator: int) -> None:
        if not isinstance(operator, int) or not 0 <= operator < self.operators:
            raise ThriftyError(f"no operator {operator!r}; operators are 0..{self.operators - 1}")

    def _step_cmd(
        self,
        r: RobotState,
        action: np.ndarray,
        mode: Control,
        key: str | None = None,
        operator: int | None = None,
    ) -> Step:
        r.busy = True
        executed = action
        if mode is Control.HUMAN and self.human_noise_std > 0:
            # every action dim, gripper included, as the authors' LazyDAgger (issue 13)
            executed = np.clip(action + self._rng.normal(0, self.human_noise_std, action.shape), -1, 1)
        if mode is Control.HUMAN and operator is None:
            operator = self.operator_of(r.id)
        return Step(r.id, executed, action, mode, key, operator)

    def _reset_cmd(self, r: RobotState) -> Reset:
        r.mode = Mode.RESETTING
        r.busy = True
        r.seed = int(self._seeds(r.id, r.episode))
        return Reset(r.id, r.seed)

    def _human_act(
        self,
        r: RobotState,
        action: np.ndarray,
        key: str | None,
        shown: int | None = None,
        operator: int = 0,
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
        return [self._step_cmd(r, action, Control.HUMAN, key=key, operator=operator)], "ok"

    def _request_help(self, r: RobotState, d: RobotDecision) -> None:
        now = self.clock.monotonic()
        r.mode = Mode.WAITING
        r.request = HelpRequest(d.reason, now, self.fleet_step)
        r.request_seq = self._request_seq
        self._request_seq += 1
        pos = self.queue.push(QueueEntry(r.id, now, self.fleet_step, d.reason))
        self.emit(
            ev.HelpRequest(
                robot=r.id,
                fleet_step=self.fleet_step,
                reason=d.reason,
                queue_position=pos,
                novelty=_num(d.novelty),
                risk=_num(d.risk),
                chime=bool(self.allocator.free_operators()) and pos == 1,
            )
        )

    def _serve_next(self) -> list[Command]:
        """FIFO: every free operator takes the robot at the head of the queue, now."""
        if self.allocator.policy.preemptive or self.finished:
            return []
        while len(self.queue):
            free = self.allocator.free_operators()
            if not free:
                break
            entry = self.queue.pop()
            self.allocator.assign(free[0], entry.robot, self.fleet_step)
            self._serve(self.robots[entry.robot], free[0], entry.requested_at, entry.reason)
        return []

    def _serve(self, r: RobotState, operator: int, requested_at: float, reason: str) -> None:
        """``operator`` has just been given ``r`` (it left the queue, or it did not ask)."""
        now = self.clock.monotonic()
        if r.request is None:  # given by a preemptive allocation without a request
            r.request = HelpRequest("allocation", now, self.fleet_step)
        r.request.served_at = now
        if r.violation is not None:
            r.mode = Mode.HARD_RESET
            r.hard_reset_left = self.hard_reset_steps
            self.allocator.pin(r.id, True)
        else:
            r.mode = Mode.HUMAN
        r.teleop.reset(r.gripper)
        self.emit(
            ev.HelpServed(
                robot=r.id,
                fleet_step=self.fleet_step,
                wait_s=now - requested_at,
                reason=reason,
                queue_left=len(self.queue),
                operator=operator,
            )
        )
        self.emit(ev.Chime(robot=r.id, fleet_step=self.fleet_step))

    def _reallocate(self) -> None:
        """A preemptive policy's allocation for this fleet step (after the gating decisions)."""
        for r in self.robots:  # a held robot's gate values, at its current state
            if r.mode is Mode.HUMAN and not r.busy and r.obs is not None:
                d = self.controller.decide_robot(r.obs)
                r.last_novelty, r.last_risk = d.novelty, d.risk
        cands = []
        for r in self.robots:
            stopped = r.mode in (Mode.RESETTING, Mode.STOPPED) or r.obs is None
            cands.append(
                Candidate(
                    robot=r.id,
                    requested_seq=r.request_seq if r.mode is Mode.WAITING else None,
                    risk=0.0 if stopped else _finite(r.last_risk),
                    novelty=0.0 if stopped else _finite(r.last_novelty),
                    violated=r.violation is not None,
                )
            )
        a = self.allocator.step(self.fleet_step, cands)
        for x in a.ended:
            r = self.robots[x.robot]
            if r.mode is Mode.HUMAN:
                self._end_help(r, "preempted", self.allocator.policy.name, operator=x.operator)
        for x in a.started:
            r = self.robots[x.robot]
            if r.mode is Mode.WAITING:
                entry = self.queue.remove(r.id)
                t0 = entry.requested_at if entry is not None else self.clock.monotonic()
                self._serve(r, x.operator, t0, entry.reason if entry is not None else "")
            elif r.mode is Mode.AUTONOMOUS and not r.busy:
                self._serve(r, x.operator, self.clock.monotonic(), self.allocator.policy.name)
            else:  # resetting: nothing to do for an operator this step
                self.allocator.release(r.id, self.fleet_step)

    def _violated(self, r: RobotState, obs: np.ndarray) -> bool:
        """Check the constraints after a step; a violating robot stops (see the module doc)."""
        if self.constraints is None or r.violation is not None:
            return False
        why = self.constraints(obs)
        if not why:
            return False
        r.violation = str(why)
        r.violations += 1
        r.pending.clear()
        self.emit(
            ev.ConstraintViolation(
                robot=r.id,
                fleet_step=self.fleet_step,
                constraint=r.violation,
                episode=r.episode,
                t=r.t,
                hard_reset_steps=self.hard_reset_steps,
            )
        )
        if r.mode is Mode.HUMAN:  # its operator is there: the hard reset starts now
            r.mode = Mode.HARD_RESET
            r.hard_reset_left = self.hard_reset_steps
            self.allocator.pin(r.id, True)
        else:
            if r.mode is Mode.WAITING:  # pragma: no cover - a waiting robot does not step
                self.queue.remove(r.id)
            self._request_help(r, RobotDecision(True, "violation", np.zeros(5), r.last_novelty, r.last_risk))
            if r.take_over_pending:  # a take-over asked for during this step: it is the hard reset
                source, r.take_over_pending = r.take_over_pending, None
                self._begin_takeover(r, source, r.take_over_operator)
        return True

    def _hard_resets(self) -> list[Command]:
        """Count the running hard resets down; a finished one ends the episode (no success)."""
        cmds: list[Command] = []
        for r in self.robots:
            if r.mode is not Mode.HARD_RESET:
                continue
            if r.hard_reset_left > 0:
                r.hard_reset_left -= 1
                continue
            self._end_help(r, "hard_reset", r.violation or "violation")
            r.violation = None
            self._emit_episode_end(r, False)
            self.controller.end_episode()
            cmds.append(self._reset_cmd(r))
        return cmds

    def _begin_takeover(self, r: RobotState, source: str, operator: int = 0) -> None:
        if self.robot_of(operator) is not None or self.operator_of(r.id) is not None:
            return  # the operator took another robot meanwhile, or someone else has this one
        now = self.clock.monotonic()
        if r.mode is Mode.WAITING:  # a violating robot: the take-over is its hard reset
            self.queue.remove(r.id)
        r.request = HelpRequest("human", now, self.fleet_step, served_at=now, source=source)
        self.allocator.assign(operator, r.id, self.fleet_step)
        if r.violation is not None:
            r.mode = Mode.HARD_RESET
            r.hard_reset_left = self.hard_reset_steps
            self.allocator.pin(r.id, True)
        else:
            r.mode = Mode.HUMAN
        r.teleop.reset(r.gripper)
        self.emit(ev.Takeover(robot=r.id, fleet_step=self.fleet_step, source=source, operator=operator))

    def _end_help(self, r: RobotState, how: str, why: str, operator: int | None = None) -> None:
        now = self.clock.monotonic()
        req = r.request
        served = req.served_at if req and req.served_at is not None else now
        first = req.first_action_at if req else None
        if operator is None:
            operator = self.operator_of(r.id)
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
                operator=operator,
            )
        )
        r.request = None
        r.request_seq = None
        r.pending.clear()
        r.mode = Mode.AUTONOMOUS
        self.allocator.release(r.id, self.fleet_step)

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


def _finite(x: float) -> float:
    return float(x) if x is not None and math.isfinite(x) else 0.0
