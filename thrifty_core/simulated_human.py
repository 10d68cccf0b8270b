"""The simulated HG-DAgger supervisor: when a watching expert takes over and hands back.

Headless HG-DAgger (Algorithm 1 with a scripted supervisor, :mod:`thrifty_core.experiment`) and
the simulated study participant (:mod:`study.person`) both use this rule. It lives outside
:mod:`thrifty_core.learning` so that using it imports no torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from thrifty_core.errors import ThriftyError


class SimulatedHumanError(ThriftyError, ValueError):
    """A bad simulated-human setting or a non-finite action."""


def _check_threshold(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SimulatedHumanError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value) or value < 0:
        raise SimulatedHumanError(f"{name} must be a finite number >= 0, got {value!r}")


def _check_patience(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SimulatedHumanError(f"{name} must be a positive integer, got {value!r}")


@dataclass(frozen=True)
class SimulatedHumanConfig:
    """Constants of the simulated HG-DAgger supervisor (raw squared-action units).

    - ``takeover_threshold`` 0.5: "strong disagreement" = ||a_expert - a_robot||^2 > 0.5, e.g.
      one translation axis off by more than 0.71 (the expert's keys are +-1) or the gripper
      command of the wrong sign (a difference of ~2 in that dim alone gives ~4).
    - ``takeover_patience`` 3: a person watching reacts after a few bad steps, not to one
      noisy action; the robot executes 2 disagreeing actions and the expert takes over at the
      3rd (at that same state).
    - ``handback_threshold`` 0.2 and ``handback_patience`` 5: hand back once the robot's
      proposed action has agreed with the expert's (every dim within ~0.2) for 5 consecutive
      supervised steps, so each intervention lasts at least 5 steps.
    """

    takeover_threshold: float = 0.5
    takeover_patience: int = 3
    handback_threshold: float = 0.2
    handback_patience: int = 5

    def __post_init__(self) -> None:
        _check_threshold("takeover_threshold", self.takeover_threshold)
        _check_threshold("handback_threshold", self.handback_threshold)
        _check_patience("takeover_patience", self.takeover_patience)
        _check_patience("handback_patience", self.handback_patience)


class SimulatedHuman:
    """Headless stand-in for the HG-DAgger supervisor; one instance per robot.

    Every step the expert "watches": it computes its own action a_e(s) and the robot's
    proposal a_r(s). Call :meth:`wants_control` with the current mode; the result is the
    ``human_wants_control`` signal for :class:`thrifty_core.learning.gating.HGDAggerGate`. Rule:
    in robot mode, take over after ``takeover_patience`` consecutive steps with
    ||a_e - a_r||^2 > takeover_threshold; in human mode, hand back after ``handback_patience``
    consecutive steps with ||a_e - a_r||^2 < handback_threshold. Streaks restart when the mode
    changes; call :meth:`reset` at each episode start.

    Runner pattern per step: in robot mode ``w = sim.wants_control(a_e, a_r, False)`` then
    ``agent.decide_robot(obs, human_wants_control=w)``; in human mode (including the state
    where the takeover happened, since the expert acts there) ``w = sim.wants_control(a_e,
    a_r, True)`` then ``agent.decide_human(obs, a_e, human_wants_control=w)``.
    """

    def __init__(self, config: SimulatedHumanConfig | None = None) -> None:
        self.config = config or SimulatedHumanConfig()
        self._disagree = 0
        self._agree = 0

    def reset(self) -> None:
        self._disagree = 0
        self._agree = 0

    def wants_control(
        self, expert_action: np.ndarray, robot_action: np.ndarray, human_in_control: bool
    ) -> bool:
        c = self.config
        d = float(np.sum((np.asarray(expert_action, float) - np.asarray(robot_action, float)) ** 2))
        if not np.isfinite(d):
            raise SimulatedHumanError("simulated human: actions must be finite")
        if not human_in_control:
            self._agree = 0
            self._disagree = self._disagree + 1 if d > c.takeover_threshold else 0
            if self._disagree >= c.takeover_patience:
                self._disagree = 0
                return True
            return False
        self._disagree = 0
        self._agree = self._agree + 1 if d < c.handback_threshold else 0
        if self._agree >= c.handback_patience:
            self._agree = 0
            return False
        return True

    def state_dict(self) -> dict[str, int]:
        return {"disagree": self._disagree, "agree": self._agree}
