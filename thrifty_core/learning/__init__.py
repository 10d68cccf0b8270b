"""The learning core: ensemble policy, Q-risk, discrepancy classifier, gating, tuning, agent.

Pure torch/numpy; no simulator. The runner and the app use :class:`Agent`; see
``docs/notes/learning.md`` for the rules, constants and measured speed.

The names below are loaded on first use, so importing a light submodule (the algorithm registry
in ``gating``, read by the study config and the CLI) does not import torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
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
        HUMAN_GATED_ALGORITHMS,
        REASONS,
        ROBOT,
        ROBOT_GATED_ALGORITHMS,
        USER_STUDY_ALGORITHMS,
        AlgorithmSpec,
        Gate,
        GateDecision,
        GateSignals,
        Thresholds,
        get_algorithm,
        make_gate,
        scaled_discrepancy_threshold,
    )
    from thrifty_core.learning.qrisk import QConfig, QRisk, Transitions
    from thrifty_core.learning.tuning import ThresholdTuner, initial_thresholds, order_statistic

# name -> the submodule that defines it
_WHERE = {
    **dict.fromkeys(
        ("Agent", "AgentConfig", "Evaluation", "HumanDecision", "InitialFit", "RobotDecision"), "agent"
    ),
    **dict.fromkeys(("load_agent", "read_checkpoint_meta", "save_agent"), "checkpoint"),
    **dict.fromkeys(
        ("ClassifierConfig", "DiscrepancyClassifier", "discrepancy", "discrepancy_labels"), "classifier"
    ),
    **dict.fromkeys(("EnsembleConfig", "EnsemblePolicy", "FitReport", "LoopEnsemble"), "ensemble"),
    **dict.fromkeys(("CheckpointError", "LearningError", "NotFittedError"), "errors"),
    **dict.fromkeys(("QConfig", "QRisk", "Transitions"), "qrisk"),
    **dict.fromkeys(("ThresholdTuner", "initial_thresholds", "order_statistic"), "tuning"),
}


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name, "gating" if name in __all__ else None)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


__all__ = [
    "ALGORITHMS",
    "ALGORITHM_NAMES",
    "HUMAN",
    "HUMAN_GATED_ALGORITHMS",
    "REASONS",
    "ROBOT",
    "ROBOT_GATED_ALGORITHMS",
    "USER_STUDY_ALGORITHMS",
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
