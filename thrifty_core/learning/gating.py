"""Who controls a robot next: small pure gating strategies behind one interface.

A gate maps ``(mode, signals, thresholds)`` to a :class:`GateDecision` ``(mode, reason)``:
the mode for the NEXT decision and a short machine-readable reason. Following Algorithm 1,
a robot-mode "ask" takes effect at the same state (the supervisor acts at s_t), while a
human-mode "cede" takes effect from the next step (the supervisor's action at s_t is
executed first). The runner applies that timing; gates only decide.

Reasons (:data:`REASONS`):

==========  ============  ==============================================================
mode in     reason        meaning
==========  ============  ==============================================================
robot       ``ok``        the robot keeps control
robot       ``novelty``   ThriftyDAgger: novelty(s) > delta_h (checked first)
robot       ``risk``      ThriftyDAgger: risk(s) > beta_h
robot       ``unsafe``    SafeDAgger/LazyDAgger: the classifier predicts a large discrepancy
robot       ``human``     HG-DAgger: the supervisor takes over
human       ``hold``      the supervisor keeps control
human       ``cede``      robot-gated return: Thrifty (discrepancy < delta_r and risk < beta_r),
                          LazyDAgger (TRUE discrepancy < beta_r); BC always returns
human       ``safe``      SafeDAgger: the classifier says safe again
human       ``handback``  HG-DAgger: the supervisor hands the robot back
==========  ============  ==============================================================

Comparisons are strict (``>`` to ask, ``<`` to cede), as in the paper.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, NamedTuple

import numpy as np

from thrifty_core.errors import UnknownNameError
from thrifty_core.learning._config import check_positive_int, check_range
from thrifty_core.learning.errors import LearningError

ROBOT = "robot"
HUMAN = "human"
MODES = (ROBOT, HUMAN)
REASONS = ("ok", "novelty", "risk", "unsafe", "human", "hold", "cede", "safe", "handback")
NAN = float("nan")


class GateDecision(NamedTuple):
    mode: str
    reason: str


@dataclass(frozen=True)
class GateSignals:
    """What the gate may look at. ``None`` = not computed (the gate must not need it)."""

    novelty: float | None = None
    risk: float | None = None
    unsafe: bool | None = None  # classifier prediction (SafeDAgger/LazyDAgger)
    discrepancy: float | None = None  # ||pi_r(s) - a_h||^2, when the supervisor acted
    human_wants_control: bool | None = None  # HG-DAgger


@dataclass(frozen=True, eq=False)
class Thresholds:
    """All switching thresholds; each algorithm reads only its own (NaN = unset).

    ThriftyDAgger: ask if novelty > ``delta_h`` or risk > ``beta_h``; cede if
    discrepancy < ``delta_r`` and risk < ``beta_r``. The risk defaults are the a-priori
    Q thresholds (ask if Q < 0.48, back if Q > 0.495). SafeDAgger/LazyDAgger: the classifier
    predicts discrepancy > ``unsafe_discrepancy`` (effective, already scaled) and says
    "unsafe" when P(unsafe) > ``unsafe_prob``; LazyDAgger cedes on TRUE discrepancy <
    ``lazy_cede_discrepancy``.
    """

    delta_h: float = NAN
    delta_r: float = NAN
    beta_h: float = 1.0 - 0.48
    beta_r: float = 1.0 - 0.495
    unsafe_discrepancy: float = NAN
    lazy_cede_discrepancy: float = NAN
    unsafe_prob: float = 0.5

    def __eq__(self, other: object) -> bool:  # unset (NaN) thresholds compare equal
        if not isinstance(other, Thresholds):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(tuple(self.to_dict().values()))

    def to_dict(self) -> dict[str, float | None]:
        # JSON has no NaN: unset thresholds are written as null
        return {
            f.name: (None if math.isnan(getattr(self, f.name)) else float(getattr(self, f.name)))
            for f in fields(self)
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Thresholds:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise LearningError(
                f"unknown threshold(s): {', '.join(unknown)}; valid: {', '.join(sorted(names))}"
            )
        kw = {}
        for k, v in data.items():
            try:
                kw[k] = NAN if v is None else float(v)
            except (TypeError, ValueError) as exc:
                raise LearningError(f"threshold {k} must be a number, got {v!r}") from exc
        return cls(**kw)

    def with_values(self, **kw: float) -> Thresholds:
        return replace(self, **{k: float(v) for k, v in kw.items()})


def _need_value(name: str, value: float | None, algo: str) -> float:
    if value is None or not np.isfinite(value):
        raise LearningError(f"{algo} gate needs a finite {name}, got {value!r}")
    return float(value)


def _need_threshold(th: Thresholds, name: str, algo: str) -> float:
    v = getattr(th, name)
    if not np.isfinite(v):
        raise LearningError(
            f"{algo} gate needs threshold {name}, which is unset "
            "(fit_initial sets it, or pass it with set_thresholds)"
        )
    return float(v)


def _need_bool(name: str, value: bool | None, algo: str) -> bool:
    if value is None:
        raise LearningError(f"{algo} gate needs the signal {name}")
    return bool(value)


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise LearningError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")


class Gate(ABC):
    """One algorithm's switching rule. Stateless: all state is in (mode, signals, thresholds)."""

    name: str = ""

    def decide(self, mode: str, signals: GateSignals, thresholds: Thresholds) -> GateDecision:
        _check_mode(mode)
        if mode == ROBOT:
            return self.robot_step(signals, thresholds)
        return self.human_step(signals, thresholds)

    @abstractmethod
    def robot_step(self, s: GateSignals, th: Thresholds) -> GateDecision: ...

    @abstractmethod
    def human_step(self, s: GateSignals, th: Thresholds) -> GateDecision: ...


class ThriftyGate(Gate):
    """ThriftyDAgger and its ablations: -Novelty drops novelty and discrepancy terms,
    -Risk drops the risk terms."""

    def __init__(self, name: str, use_novelty: bool = True, use_risk: bool = True) -> None:
        if not (use_novelty or use_risk):
            raise LearningError("a Thrifty gate needs novelty or risk")
        self.name, self.use_novelty, self.use_risk = name, use_novelty, use_risk

    def robot_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        if self.use_novelty:
            nov = _need_value("novelty", s.novelty, self.name)
            if nov > _need_threshold(th, "delta_h", self.name):
                return GateDecision(HUMAN, "novelty")
        if self.use_risk:
            risk = _need_value("risk", s.risk, self.name)
            if risk > _need_threshold(th, "beta_h", self.name):
                return GateDecision(HUMAN, "risk")
        return GateDecision(ROBOT, "ok")

    def human_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        ok = True
        if self.use_novelty:
            d = _need_value("discrepancy", s.discrepancy, self.name)
            ok = ok and d < _need_threshold(th, "delta_r", self.name)
        if self.use_risk:
            risk = _need_value("risk", s.risk, self.name)
            ok = ok and risk < _need_threshold(th, "beta_r", self.name)
        return GateDecision(ROBOT, "cede") if ok else GateDecision(HUMAN, "hold")


class SafeDAggerGate(Gate):
    """Ask whenever the classifier says unsafe; hand back as soon as it says safe."""

    name = "safedagger"

    def robot_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        if _need_bool("unsafe", s.unsafe, self.name):
            return GateDecision(HUMAN, "unsafe")
        return GateDecision(ROBOT, "ok")

    def human_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        if _need_bool("unsafe", s.unsafe, self.name):
            return GateDecision(HUMAN, "hold")
        return GateDecision(ROBOT, "safe")


class LazyDAggerGate(Gate):
    """Ask on the classifier; return only when the TRUE discrepancy < lazy_cede_discrepancy."""

    name = "lazydagger"

    def robot_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        if _need_bool("unsafe", s.unsafe, self.name):
            return GateDecision(HUMAN, "unsafe")
        return GateDecision(ROBOT, "ok")

    def human_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        d = _need_value("discrepancy", s.discrepancy, self.name)
        if d < _need_threshold(th, "lazy_cede_discrepancy", self.name):
            return GateDecision(ROBOT, "cede")
        return GateDecision(HUMAN, "hold")


class HGDAggerGate(Gate):
    """Human-gated: the supervisor's wish decides (``human_wants_control``)."""

    name = "hgdagger"

    def robot_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        if _need_bool("human_wants_control", s.human_wants_control, self.name):
            return GateDecision(HUMAN, "human")
        return GateDecision(ROBOT, "ok")

    def human_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        if _need_bool("human_wants_control", s.human_wants_control, self.name):
            return GateDecision(HUMAN, "hold")
        return GateDecision(ROBOT, "handback")


class BCGate(Gate):
    """Behavior cloning never asks; a robot found in human mode goes straight back."""

    name = "bc"

    def robot_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        return GateDecision(ROBOT, "ok")

    def human_step(self, s: GateSignals, th: Thresholds) -> GateDecision:
        return GateDecision(ROBOT, "cede")


# ---- algorithms ---------------------------------------------------------------------------


@dataclass(frozen=True)
class AlgorithmSpec:
    """Static facts about one algorithm that the agent and the runner need."""

    name: str
    description: str
    robot_gated: bool
    uses_novelty: bool
    uses_risk: bool
    uses_classifier: bool
    tunes_thresholds: bool  # ThriftyDAgger's online tuning from alpha_h
    learns_online: bool  # False for BC: trained on offline demos, then frozen
    # SafeDAgger/LazyDAgger discrepancy threshold as in the paper, before action-range scaling
    discrepancy_beta_h: float | None = None
    lazy_beta_r_ratio: float | None = None
    # Gaussian noise added to EXECUTED supervisor actions (the stored label stays clean).
    # The paper writes "noise covariance matrix of 0.02 N(0, I)"; the authors' code passes
    # 0.02 * I as the covariance to multivariate_normal, i.e. variance 0.02, std ~0.141.
    # The runner applies it (clip to the action box afterwards).
    supervisor_noise_var: float = 0.0
    # Fraction of the offline demos held out in the initial fit (thresholds from held-out
    # novelty for Thrifty; held-out rows give the classifier "unsafe" examples). The authors'
    # code: 10% (thriftydagger.py) and 30% (lazydagger.py).
    initial_holdout_fraction: float = 0.0

    @property
    def supervisor_noise_std(self) -> float:
        return math.sqrt(self.supervisor_noise_var)


ALGORITHMS: dict[str, AlgorithmSpec] = {
    "thrifty": AlgorithmSpec(
        "thrifty",
        "ThriftyDAgger: novelty or risk asks; low discrepancy and risk cede",
        True,
        True,
        True,
        False,
        True,
        True,
        initial_holdout_fraction=0.1,
    ),
    "thrifty-no-novelty": AlgorithmSpec(
        "thrifty-no-novelty",
        "ThriftyDAgger ablation without novelty/discrepancy",
        True,
        False,
        True,
        False,
        True,
        True,
        initial_holdout_fraction=0.1,
    ),
    "thrifty-no-risk": AlgorithmSpec(
        "thrifty-no-risk",
        "ThriftyDAgger ablation without risk",
        True,
        True,
        False,
        False,
        True,
        True,
        initial_holdout_fraction=0.1,
    ),
    "safedagger": AlgorithmSpec(
        "safedagger",
        "SafeDAgger: classifier asks, classifier hands back",
        True,
        False,
        False,
        True,
        False,
        True,
        discrepancy_beta_h=0.008,
        initial_holdout_fraction=0.3,
    ),
    "lazydagger": AlgorithmSpec(
        "lazydagger",
        "LazyDAgger: classifier asks, true discrepancy < beta_r cedes",
        True,
        False,
        False,
        True,
        False,
        True,
        discrepancy_beta_h=0.015,
        lazy_beta_r_ratio=0.25,
        supervisor_noise_var=0.02,
        initial_holdout_fraction=0.3,
    ),
    "hgdagger": AlgorithmSpec(
        "hgdagger",
        "HG-DAgger: the supervisor decides when to intervene",
        False,
        False,
        False,
        False,
        False,
        True,
    ),
    "bc": AlgorithmSpec(
        "bc", "Behavior cloning on offline demos, frozen; never asks", True, False, False, False, False, False
    ),
}
ALGORITHM_NAMES: tuple[str, ...] = tuple(ALGORITHMS)


def get_algorithm(name: str) -> AlgorithmSpec:
    try:
        return ALGORITHMS[name]
    except (KeyError, TypeError):
        raise UnknownNameError(f"unknown algorithm {name!r}; valid: {', '.join(ALGORITHM_NAMES)}") from None


def make_gate(name: str) -> Gate:
    get_algorithm(name)
    if name == "thrifty":
        return ThriftyGate(name, True, True)
    if name == "thrifty-no-novelty":
        return ThriftyGate(name, use_novelty=False, use_risk=True)
    if name == "thrifty-no-risk":
        return ThriftyGate(name, use_novelty=True, use_risk=False)
    if name == "safedagger":
        return SafeDAggerGate()
    if name == "lazydagger":
        return LazyDAggerGate()
    if name == "hgdagger":
        return HGDAggerGate()
    return BCGate()


def scaled_discrepancy_threshold(
    beta: float, act_dim: int, action_range: float = 2.0, scale: bool = True
) -> float:
    """The SafeDAgger/LazyDAgger threshold in raw squared-action units.

    The authors' code compares ||pi_r(s) - a_h||^2 (raw units, summed over dims) with
    ``beta * sum((high - low)^2)``, i.e. 0.008 * 5 * 2^2 = 0.16 on a 5-D [-1, 1] box. That is
    the same as asking whether the MEAN over dims of the squared discrepancy in range-
    normalized units ((a - low) / (high - low) in [0, 1]) exceeds beta. We keep the scaling
    (``scale=True``): the appendix's "marks about 20% of states unsafe" was measured with it,
    and a raw 0.008 (one dim off by 0.09) would flag nearly every state of a keyboard
    supervisor whose labels are in {-1, 0, 1}. ``scale=False`` uses beta as is.
    """
    check_range("discrepancy beta", beta, 0.0, 1e9, lo_open=True)
    check_positive_int("act_dim", act_dim)
    return float(beta * act_dim * action_range**2) if scale else float(beta)


# ---- simulated human for headless HG-DAgger --------------------------------------------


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
        check_range("takeover_threshold", self.takeover_threshold, 0.0, 1e9)
        check_range("handback_threshold", self.handback_threshold, 0.0, 1e9)
        check_positive_int("takeover_patience", self.takeover_patience)
        check_positive_int("handback_patience", self.handback_patience)


class SimulatedHuman:
    """Headless stand-in for the HG-DAgger supervisor; one instance per robot.

    Every step the expert "watches": it computes its own action a_e(s) and the robot's
    proposal a_r(s). Call :meth:`wants_control` with the current mode; the result is the
    ``human_wants_control`` signal for :class:`HGDAggerGate`. Rule: in robot mode, take over
    after ``takeover_patience`` consecutive steps with ||a_e - a_r||^2 > takeover_threshold;
    in human mode, hand back after ``handback_patience`` consecutive steps with
    ||a_e - a_r||^2 < handback_threshold. Streaks restart when the mode changes; call
    :meth:`reset` at each episode start.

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
            raise LearningError("simulated human: actions must be finite")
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
