"""``fake``: a point on a line, a task without a simulator for tests and benchmarks of the fleet
machinery (worker processes, allocation, metrics) on any machine.

The state is ``x`` (start 0); an action moves it by ``0.1 * action[0]`` plus Gaussian noise
(``noise_std`` per unit action, seeded by the reset's seed); success at ``x >= 1``; the
observation is ``(x, t, gripper)``. It has what a simulator worker needs (``model.nbody``,
``data.xpos``/``xquat``, :meth:`step_substeps`, states), and one constraint: ``x < -0.2``
(``object_off_table``). :class:`LineController` is a gated robot policy for it and
:class:`LineSupervisor` its scripted supervisor. Not a study task (``TASK_NAMES`` leaves it out).
"""

from __future__ import annotations

from collections.abc import Generator
from types import SimpleNamespace
from typing import Any

import numpy as np

from thrifty_core.fleet.core import RobotDecision
from thrifty_core.tasks.base import TaskSpec, validate_action

LINE_FLOOR = -0.2  # below it the point has "fallen off the table"


class LineTask:
    def __init__(
        self,
        horizon: int = 60,
        noise_std: float = 0.0,
        settle_steps: int = 10,
        control_freq: float = 20.0,
        **_ignored: Any,  # the robosuite tasks' options (action_scale, physics, ...)
    ) -> None:
        self.spec = TaskSpec(
            name="fake",
            obs_dim=3,
            action_dim=5,
            horizon=int(horizon),
            settle_steps=int(settle_steps),
            control_freq=float(control_freq),
            obs_layout=(("x", 1), ("t", 1), ("g", 1)),
        )
        self.noise_std = float(noise_std)
        self.x = 0.0
        self.g = -1.0
        self._t = 0
        self._rng = np.random.default_rng(0)
        self.control_steps = 0
        self.model = SimpleNamespace(nbody=1)
        self.data = SimpleNamespace(xpos=np.zeros((1, 3)), xquat=np.array([[1.0, 0.0, 0.0, 0.0]]))

    @property
    def t(self) -> int:
        return self._t

    def _obs(self) -> np.ndarray:
        self.data.xpos[0, 0] = self.x
        return np.array([self.x, float(self._t), self.g])

    def reset(self, seed: int | None = None) -> np.ndarray:
        self._rng = np.random.default_rng(seed)
        self.x, self._t, self.g = 0.0, 0, -1.0
        return self._obs()

    def step_substeps(
        self, action: Any
    ) -> Generator[None, None, tuple[np.ndarray, bool, bool, dict[str, Any]]]:
        a = validate_action(action)
        noise = self._rng.normal(0.0, self.noise_std) if self.noise_std > 0 else 0.0
        self.x += 0.1 * (float(a[0]) + noise)
        self.g = float(a[4])
        for _ in range(1 + self.spec.settle_steps):
            self.control_steps += 1
            yield
        self._t += 1
        success = self.x >= 1.0 - 1e-9
        return (
            self._obs(),
            success,
            success or self._t >= self.spec.horizon,
            {"t": self._t, "executed_action": a},
        )

    def step(self, action: Any) -> tuple[np.ndarray, bool, bool, dict[str, Any]]:
        gen = self.step_substeps(action)
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                return stop.value

    def get_state(self) -> np.ndarray:
        return np.array([self.x, float(self._t), self.g])

    def set_state(self, state: np.ndarray, t: int = 0) -> np.ndarray:
        self.x, self.g = float(state[0]), float(state[2])
        self._t = int(t)
        return self._obs()

    def is_success(self) -> bool:
        return self.x >= 1.0 - 1e-9

    def close(self) -> None:
        pass


def line_violation(obs: np.ndarray) -> str | None:
    """The fake task's constraint."""
    return "object_off_table" if float(obs[0]) < LINE_FLOOR else None


class LineController:
    """A robot-gated policy for the line: moves +x at ``action``; asks for help while x is in
    ``[ask_from, ask_to)`` (novelty = x, risk = 1 - x); cedes once x reaches ``cede_x``."""

    robot_gated = True

    def __init__(self, ask_from: float = 0.4, ask_to: float = 0.6, cede_x: float = 0.6, action: float = 0.5):
        self.ask_from, self.ask_to, self.cede_x, self.action = ask_from, ask_to, cede_x, action

    def decide_robot(self, obs: np.ndarray) -> RobotDecision:
        x = float(obs[0])
        ask = self.ask_from <= x < self.ask_to
        a = np.array([self.action, 0.0, 0.0, 0.0, -1.0])
        return RobotDecision(
            ask, "novelty" if ask else "", a, novelty=max(x, 0.0), risk=float(np.clip(1 - x, 0, 1))
        )

    def decide_human(self, obs: np.ndarray, human_action: np.ndarray) -> tuple[bool, str]:
        return (True, "cede") if float(obs[0]) + 0.1 * float(human_action[0]) >= self.cede_x else (False, "")

    def end_episode(self) -> None:
        pass


class LineSupervisor:
    """The line's scripted supervisor: full speed towards x = 1."""

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.array([1.0, 0.0, 0.0, 0.0, 1.0])
