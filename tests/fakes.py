"""Fast stand-ins for the simulator and the learned controller (fleet and app tests)."""

from __future__ import annotations

import numpy as np

from thrifty_core.fleet.core import RobotDecision
from thrifty_core.tasks.base import TaskSpec, validate_action


class FakeTask:
    """A point on a line: x += 0.1 * action[0]; success when x >= 1. Obs = (x, t, gripper)."""

    def __init__(self, horizon: int = 20, start: float = 0.0) -> None:
        self.spec = TaskSpec(
            name="fake",
            obs_dim=3,
            action_dim=5,
            horizon=horizon,
            settle_steps=0,
            control_freq=20.0,
            obs_layout=(("x", 1), ("t", 1), ("g", 1)),
        )
        self.start = start
        self.x = start
        self._t = 0
        self.g = -1.0
        self.steps = 0
        self.resets: list[int | None] = []

    def _obs(self):
        return np.array([self.x, float(self._t), self.g])

    def reset(self, seed=None):
        self.resets.append(seed)
        self.x, self._t, self.g = self.start, 0, -1.0
        return self._obs()

    def step(self, action):
        a = validate_action(action)
        self.x += 0.1 * a[0]
        self.g = a[4]
        self._t += 1
        self.steps += 1
        success = self.x >= 1.0 - 1e-9
        return (
            self._obs(),
            success,
            success or self._t >= self.spec.horizon,
            {"t": self._t, "executed_action": a},
        )

    def get_state(self):
        return np.array([self.x, float(self._t), self.g])

    def set_state(self, state, t=0):
        self.x, self.g = float(state[0]), float(state[2])
        self._t = t
        return self._obs()

    def is_success(self):
        return self.x >= 1.0

    @property
    def t(self):
        return self._t

    model = None
    data = None

    def close(self):
        pass


class ScriptedController:
    """Moves +x; asks for help when x is in [ask_from, ask_to); cedes once the human has pushed
    the robot ``cede_after - 1`` presses (of +0.1 x) past ``ask_from`` (a state-based rule)."""

    robot_gated = True

    def __init__(self, ask_from=0.3, ask_to=0.5, cede_after=2, action=0.5):
        self.ask_from, self.ask_to = ask_from, ask_to
        self.cede_x = ask_from + 0.1 * (cede_after - 1)
        self.action = action
        self.episodes_ended = 0

    def decide_robot(self, obs):
        a = np.array([self.action, 0, 0, 0, -1.0])
        ask = self.ask_from - 1e-9 <= obs[0] < self.ask_to
        return RobotDecision(ask, "novelty" if ask else "", a, novelty=float(obs[0]), risk=0.1)

    def decide_human(self, obs, human_action):
        if obs[0] >= self.cede_x - 1e-9:
            return True, "cede"
        return False, ""

    def end_episode(self):
        self.episodes_ended += 1


class NeverAsk(ScriptedController):
    robot_gated = False

    def __init__(self, action=0.5):
        super().__init__(ask_from=2.0, ask_to=2.0, action=action)


class ExpertResponder:
    """The 'person' in headless runs: always pushes +x at full speed."""

    def __init__(self, take_over_at=None, hand_back_after=3):
        self.take_over_at = take_over_at
        self.hand_back_after = hand_back_after
        self.held = 0

    def act(self, fleet, robot):
        self.held += 1
        return np.array([1.0, 0, 0, 0, 1.0])

    def wants_take_over(self, fleet, robot):
        obs = fleet.robots[robot].obs
        if self.take_over_at is not None and obs[0] >= self.take_over_at and obs[0] < 0.9:
            self.held = 0
            return True
        return False

    def wants_hand_back(self, fleet, robot):
        return self.held >= self.hand_back_after
