"""The learning core: ensemble policy, Q-risk, discrepancy classifier, gating, tuning, agent.

Pure torch/numpy; no simulator. The runner and the app use :class:`Agent`; see
``docs/notes/learning.md`` for the rules, constants and measured speed.
"""

from thrifty_core.learning.agent import (
    Agent,
    AgentConfig,
    Evaluation,
    HumanDecision,
    InitialFit,
    RobotDecision,
)
from thrifty_core.learning.checkpoint import load_agent, read_checkpoint_meta, save_agent
from thrifty_core.learning.classifier import (
    ClassifierConfig,
    DiscrepancyClassifier,
    discrepancy,
    discrepancy_labels,
)
from thrifty_core.learning.ensemble import EnsembleConfig, EnsemblePolicy, FitReport, LoopEnsemble
from thrifty_core.learning.errors import CheckpointError, LearningError, NotFittedError
from thrifty_core.learning.gating import (
    ALGORITHM_NAMES,
    ALGORITHMS,
    HUMAN,
    REASONS,
    ROBOT,
    AlgorithmSpec,
    Gate,
    GateDecision,
    GateSignals,
    SimulatedHuman,
    SimulatedHumanConfig,
    Thresholds,
    get_algorithm,
    make_gate,
    scaled_discrepancy_threshold,
)
from thrifty_core.learning.qrisk import QConfig, QRisk, Transitions
from thrifty_core.learning.tuning import ThresholdTuner, initial_thresholds, order_statistic

__all__ = [
    "ALGORITHMS",
    "ALGORITHM_NAMES",
    "HUMAN",
    "REASONS",
    "ROBOT",
    "Agent",
    "AgentConfig",
    "AlgorithmSpec",
    "CheckpointError",
    "ClassifierConfig",
    "DiscrepancyClassifier",
    "EnsembleConfig",
    "EnsemblePolicy",
    "Evaluation",
    "FitReport",
    "Gate",
    "GateDecision",
    "GateSignals",
    "HumanDecision",
    "InitialFit",
    "LearningError",
    "LoopEnsemble",
    "NotFittedError",
    "QConfig",
    "QRisk",
    "RobotDecision",
    "SimulatedHuman",
    "SimulatedHumanConfig",
    "ThresholdTuner",
    "Thresholds",
    "Transitions",
    "discrepancy",
    "discrepancy_labels",
    "get_algorithm",
    "initial_thresholds",
    "load_agent",
    "make_gate",
    "order_statistic",
    "read_checkpoint_meta",
    "save_agent",
    "scaled_discrepancy_threshold",
]
