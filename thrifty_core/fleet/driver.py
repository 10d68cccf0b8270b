"""Drivers execute the fleet's commands on real or fake tasks.

* :class:`LocalBackend` + :func:`run_headless` — synchronous, as fast as the simulator goes:
  headless experiments (Algorithm 1 is a fleet of one robot whose "human" is the scripted
  supervisor), simulated participants, and tests with fake tasks and a fake clock.
* ``thrifty_core.fleet.realtime`` — the live app's threaded driver with worker processes.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from typing import Protocol

import numpy as np

from thrifty_core.fleet.core import Command, Fleet, Mode, Reset, Step
from thrifty_core.tasks.base import Task


class Responder(Protocol):
    """Stands in for the person (scripted supervisor, bot, or a test double)."""

    def act(self, fleet: Fleet, robot: int) -> np.ndarray:
        """The action for the robot the responder controls."""
        ...

    def wants_take_over(self, fleet: Fleet, robot: int) -> bool:
        """Human-gated: take this autonomous robot now?"""
        ...

    def wants_hand_back(self, fleet: Fleet, robot: int) -> bool:
        """Human-gated: return the held robot now?"""
        ...


class LocalBackend:
    """Runs commands synchronously on in-process tasks and feeds results back to the fleet."""

    def __init__(self, tasks: list[Task], record_states: bool = True) -> None:
        self.tasks = tasks
        self.record_states = record_states
        self.control_steps = 0

    def execute(self, fleet: Fleet, cmds: Iterable[Command]) -> None:
        work: deque[Command] = deque(cmds)
        while work:
            cmd = work.popleft()
            task = self.tasks[cmd.robot]
            if isinstance(cmd, Reset):
                obs = task.reset(seed=cmd.seed)
                work.extend(fleet.reset_done(cmd, obs))
            elif isinstance(cmd, Step):
                obs_before = fleet.robots[cmd.robot].obs
                if obs_before is None:  # pragma: no cover - a robot steps only after its reset
                    raise RuntimeError(f"robot {cmd.robot} stepped before its first reset")
                state = task.get_state() if self.record_states else None
                obs, success, done, info = task.step(cmd.action)
                work.extend(fleet.step_done(cmd, obs_before, state, obs, success, done, info))
            else:  # pragma: no cover - Command is a closed union
                raise TypeError(f"unknown command {cmd!r}")


def run_headless(
    fleet: Fleet,
    backend: LocalBackend,
    responder: Responder | None = None,
    *,
    on_tick: Callable[[Fleet], None] | None = None,
) -> Fleet:
    """Run a whole condition synchronously.

    Between fleet time steps the responder serves each operator's robot in turn (operator 0
    first) until the controller cedes or the episode ends (robot-gated), or, for each free
    operator, takes over / hands back robots when its gate says so (human-gated). With one
    robot and one operator this is exactly Algorithm 1 of the paper. A robot in a hard reset
    needs no action: the fleet steps on.
    """
    backend.execute(fleet, fleet.start())
    while not fleet.finished:
        if responder is not None and fleet.human_gated:
            for op in fleet.allocator.free_operators():
                for r in fleet.robots:
                    if (
                        r.mode is Mode.AUTONOMOUS
                        and not r.busy
                        and fleet.operator_of(r.id) is None
                        and responder.wants_take_over(fleet, r.id)
                    ):
                        backend.execute(fleet, fleet.take_over(r.id, source="simulated", operator=op))
                        break
        if responder is None or not _teleoperated(fleet):
            backend.execute(fleet, fleet.tick())
        if responder is not None:
            for op in range(fleet.operators):
                _serve(fleet, backend, responder, op)
        if on_tick is not None:
            on_tick(fleet)
    return fleet


def _teleoperated(fleet: Fleet) -> bool:
    """Some operator holds a robot under human control (it waits for their actions)."""
    return any(fleet.robots[robot].mode is Mode.HUMAN for robot in fleet.held().values())


def _serve(fleet: Fleet, backend: LocalBackend, responder: Responder, operator: int) -> None:
    while not fleet.finished:
        robot = fleet.robot_of(operator)
        if robot is None or fleet.robots[robot].mode is not Mode.HUMAN:
            return
        if fleet.human_gated and responder.wants_hand_back(fleet, robot):
            backend.execute(fleet, fleet.hand_back(robot))
            return
        action = responder.act(fleet, robot)
        cmds, outcome = fleet.human_action(robot, action, operator=operator)
        if outcome not in ("ok", "queued"):
            raise RuntimeError(f"the responder's action was refused: {outcome}")
        backend.execute(fleet, cmds)
