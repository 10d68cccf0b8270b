"""The one adapter from a learning :class:`~thrifty_core.learning.Agent` to the fleet's
:class:`~thrifty_core.fleet.core.Controller` (used by the live app and the headless experiment).

The human-gated rule lives here: for a human-gated algorithm (HG-DAgger) the person, or the
simulated human, takes robots over through the fleet (``Fleet.take_over``), never through the
gate, so the gate is asked with ``human_wants_control=False`` and the robot keeps going.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class AgentController:
    """An agent as the fleet's controller. ``agent`` may be replaced between fleet steps (a
    retrained policy of the same algorithm). ``learn=False`` (execution time): the threshold
    tuner sees no samples and is not re-tuned at episode ends."""

    def __init__(self, agent: Any, *, learn: bool = True) -> None:
        self.agent = agent
        self.learn = learn

    @property
    def robot_gated(self) -> bool:
        return bool(self.agent.spec.robot_gated)

    def decide_robot(self, obs: np.ndarray) -> Any:
        wants = None if self.robot_gated else False  # human-gated: take-overs go through the fleet
        return self.agent.decide_robot(obs, human_wants_control=wants, observe=self.learn)

    def decide_human(self, obs: np.ndarray, human_action: np.ndarray) -> Any:
        return self.agent.decide_human(obs, human_action)

    def end_episode(self) -> None:
        if self.learn:
            self.agent.end_episode()
