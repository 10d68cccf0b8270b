"""Simulated people for headless runs: the scripted supervisor answering help requests.

:class:`ScriptedResponder` implements :class:`thrifty_core.fleet.driver.Responder`. In
robot-gated conditions it just acts (the supervisor's action at the robot's state). In
human-gated conditions (HG-DAgger) it also decides when to take over and hand back, with
:class:`thrifty_core.simulated_human.SimulatedHuman`'s documented rule: the expert watches each
robot, compares its own action with the robot's proposal, takes over after a few strongly
disagreeing steps and hands back after a few agreeing ones.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from thrifty_core.fleet.core import Fleet


class ScriptedResponder:
    """A scripted supervisor standing in for the person; one supervisor per robot."""

    def __init__(
        self,
        make_supervisor: Callable[[], Any],
        n_robots: int,
        *,
        robot_action: Callable[[np.ndarray], np.ndarray] | None = None,
        simulated_human: Callable[[], Any] | None = None,
    ) -> None:
        self.supervisors = [make_supervisor() for _ in range(n_robots)]
        self.robot_action = robot_action
        self.gates = [simulated_human() for _ in range(n_robots)] if simulated_human else None
        self._episode = [-1] * n_robots

    def _sup(self, fleet: Fleet, robot: int):
        r = fleet.robots[robot]
        sup = self.supervisors[robot]
        if self._episode[robot] != r.episode:  # a new episode: fresh supervisor and gate
            self._episode[robot] = r.episode
            sup.reset()
            if self.gates is not None:
                self.gates[robot].reset()
        return sup

    def act(self, fleet: Fleet, robot: int) -> np.ndarray:
        return np.asarray(self._sup(fleet, robot).act(fleet.robots[robot].obs), dtype=np.float64)

    def _disagrees(self, fleet: Fleet, robot: int, human_in_control: bool) -> bool:
        if self.gates is None or self.robot_action is None:
            return False
        obs = fleet.robots[robot].obs
        if obs is None:  # resetting: nothing to compare yet
            return False
        # the supervisors are reactive (their action is a function of the state), so asking
        # for the expert's action while only watching changes nothing
        expert = np.asarray(self._sup(fleet, robot).act(obs), dtype=np.float64)
        return bool(self.gates[robot].wants_control(expert, self.robot_action(obs), human_in_control))

    def wants_take_over(self, fleet: Fleet, robot: int) -> bool:
        return self._disagrees(fleet, robot, human_in_control=False)

    def wants_hand_back(self, fleet: Fleet, robot: int) -> bool:
        return not self._disagrees(fleet, robot, human_in_control=True)
