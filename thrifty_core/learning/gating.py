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
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, NamedTuple

import numpy as np

from thrifty_core.control import Control
from thrifty_core.errors import UnknownNameError
from thrifty_core.learning._config import check_positive_int, check_range
from thrifty_core.learning.errors import LearningError

ROBOT = Control.ROBOT
HUMAN = Control.HUMAN
MODES = tuple(Control)
REASONS = ("ok", "novelty", "risk", "unsafe", "human", "hold", "cede", "safe", "handback")
NAN = float("nan")


class GateDecision(NamedTuple):
    mode: Control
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


@dataclass(frozen=True, kw_only=True)
class AlgorithmSpec:
    """Static facts about one algorithm: what the agent, the runner, the study config, the CLI,
    the preparation, the tables and the app read. :data:`ALGORITHMS` is the one registry;
    adding an algorithm means one entry there (and its gate class)."""

    name: str
    description: str
    gate: Callable[[], Gate]  # makes the algorithm's gate (its switching rule)
    label: str  # the short name on pages and in the study's demo menu ("ThriftyDAgger")
    table_name: str  # its row in the appendix tables ("Ours: ThriftyDAgger")
    table_rank: int  # the row's position in those tables
    robot_gated: bool = True  # False: the human decides when to intervene (HG-DAgger)
    uses_novelty: bool = False
    uses_risk: bool = False
    uses_classifier: bool = False
    tunes_thresholds: bool = False  # ThriftyDAgger's online tuning from alpha_h
    learns_online: bool = True  # False for BC: trained on offline demos, then frozen
    in_user_study: bool = False  # one of the paper's user study conditions (prepared by default)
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

    @property
    def asks_for_help(self) -> bool:
        """Robot-gated with a signal to ask on (BC is robot-gated but never asks)."""
        return self.robot_gated and (self.uses_novelty or self.uses_risk or self.uses_classifier)

    @property
    def gating(self) -> str:
        """Who gates a study condition of this algorithm by default: ``robot`` or ``human``."""
        return ROBOT if self.robot_gated else HUMAN


# The registry (the appendix tables sort by table_rank).
_SPECS = (
    AlgorithmSpec(
        name="thrifty",
        description="ThriftyDAgger: novelty or risk asks; low discrepancy and risk cede",
        gate=lambda: ThriftyGate("thrifty", use_novelty=True, use_risk=True),
        label="ThriftyDAgger",
        table_name="Ours: ThriftyDAgger",
        table_rank=6,
        uses_novelty=True,
        uses_risk=True,
        tunes_thresholds=True,
        in_user_study=True,
        initial_holdout_fraction=0.1,
    ),
    AlgorithmSpec(
        name="thrifty-no-novelty",
        description="ThriftyDAgger ablation without novelty/discrepancy",
        gate=lambda: ThriftyGate("thrifty-no-novelty", use_novelty=False, use_risk=True),
        label="ThriftyDAgger (-Novelty)",
        table_name="Ours (-Novelty)",
        table_rank=4,
        uses_risk=True,
        tunes_thresholds=True,
        initial_holdout_fraction=0.1,
    ),
    AlgorithmSpec(
        name="thrifty-no-risk",
        description="ThriftyDAgger ablation without risk",
        gate=lambda: ThriftyGate("thrifty-no-risk", use_novelty=True, use_risk=False),
        label="ThriftyDAgger (-Risk)",
        table_name="Ours (-Risk)",
        table_rank=5,
        uses_novelty=True,
        tunes_thresholds=True,
        initial_holdout_fraction=0.1,
    ),
    AlgorithmSpec(
        name="safedagger",
        description="SafeDAgger: classifier asks, classifier hands back",
        gate=SafeDAggerGate,
        label="SafeDAgger",
        table_name="SafeDAgger",
        table_rank=1,
        uses_classifier=True,
        in_user_study=True,
        discrepancy_beta_h=0.008,
        initial_holdout_fraction=0.3,
    ),
    AlgorithmSpec(
        name="lazydagger",
        description="LazyDAgger: classifier asks, true discrepancy < beta_r cedes",
        gate=LazyDAggerGate,
        label="LazyDAgger",
        table_name="LazyDAgger",
        table_rank=2,
        uses_classifier=True,
        in_user_study=True,
        discrepancy_beta_h=0.015,
        lazy_beta_r_ratio=0.25,
        supervisor_noise_var=0.02,
        initial_holdout_fraction=0.3,
    ),
    AlgorithmSpec(
        name="hgdagger",
        description="HG-DAgger: the supervisor decides when to intervene",
        gate=HGDAggerGate,
        label="HG-DAgger",
        table_name="HG-DAgger",
        table_rank=3,
        robot_gated=False,
        in_user_study=True,
    ),
    AlgorithmSpec(
        name="bc",
        description="Behavior cloning on offline demos, frozen; never asks",
        gate=BCGate,
        label="Behavior Cloning",
        table_name="Behavior Cloning",
        table_rank=0,
        learns_online=False,
    ),
)
ALGORITHMS: dict[str, AlgorithmSpec] = {spec.name: spec for spec in _SPECS}
ALGORITHM_NAMES: tuple[str, ...] = tuple(ALGORITHMS)
# the study config's sets: algorithms that ask for help, and those whose gate is the human
ROBOT_GATED_ALGORITHMS: frozenset[str] = frozenset(n for n, s in ALGORITHMS.items() if s.asks_for_help)
HUMAN_GATED_ALGORITHMS: frozenset[str] = frozenset(n for n, s in ALGORITHMS.items() if not s.robot_gated)
USER_STUDY_ALGORITHMS: tuple[str, ...] = tuple(n for n, s in ALGORITHMS.items() if s.in_user_study)


def get_algorithm(name: str) -> AlgorithmSpec:
    try:
        return ALGORITHMS[name]
    except (KeyError, TypeError):
        raise UnknownNameError(f"unknown algorithm {name!r}; valid: {', '.join(ALGORITHM_NAMES)}") from None


def make_gate(name: str) -> Gate:
    """The gate of algorithm ``name`` (a new object each call)."""
    return get_algorithm(name).gate()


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
