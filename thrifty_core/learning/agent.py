"""One object per robot fleet: ensemble + Q-risk + classifier + gate + thresholds/tuner.

The runner (Algorithm 1) and the app's fleet loop call:

- ``evaluate(obs) -> Evaluation(action, novelty, risk, unsafe_prob)``
- ``decide_robot(obs) -> RobotDecision(ask_help, reason, action, novelty, risk)``: the gate
  in robot mode. Ask = the supervisor acts at THIS state (Algorithm 1). For the Thrifty
  family the state's novelty/risk are also recorded for threshold tuning (``observe=False``
  to preview without recording).
- ``decide_human(obs, a_h) -> HumanDecision(cede, reason)``: the gate in human mode after
  the supervisor chose ``a_h`` (the clean label, before any LazyDAgger noise) at ``obs``;
  cede = the robot takes over from the next step.
- ``end_episode()`` after each episode (re-tunes thresholds), ``new_iteration()`` when a new
  Algorithm-1 iteration starts (forgets the tuning samples).
- Training: ``fit_initial(obs, act)`` (initial BC with hold-out + initial thresholds
  + classifier), ``fit_policy``, ``fit_q``, ``fit_classifier``, ``retrain`` — each with an
  optional ``progress(stage, done, total)`` callback.

Copying: ``clone()``, ``to_bytes()`` / ``Agent.from_bytes()``; pickling goes through the
same tensors-plus-JSON format (no pickled objects), so an agent can be trained in a
background process and swapped in with one reference assignment. ``version`` increases on
every fit. Checkpoint files: :mod:`thrifty_core.learning.checkpoint`.

Inference runs on float32 numpy copies of the weights (see ``_nets.py``); training uses
torch with ``torch_threads`` threads (default 1: the app shares 2 cores with a simulator).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from thrifty_core.learning._config import (
    ProgressFn,
    check_positive_int,
    check_range,
    config_from_dict,
    config_to_dict,
)
from thrifty_core.learning._nets import as_obs_batch, check_pairs, torch_threads
from thrifty_core.learning.classifier import (
    ClassifierConfig,
    DiscrepancyClassifier,
    discrepancy,
    discrepancy_labels,
)
from thrifty_core.learning.ensemble import EnsembleConfig, EnsemblePolicy, FitReport
from thrifty_core.learning.errors import LearningError
from thrifty_core.learning.gating import (
    HUMAN,
    ROBOT,
    AlgorithmSpec,
    GateSignals,
    Thresholds,
    get_algorithm,
    make_gate,
    scaled_discrepancy_threshold,
)
from thrifty_core.learning.qrisk import QConfig, QRisk, Transitions
from thrifty_core.learning.tuning import ThresholdTuner, initial_thresholds

FORMAT_VERSION = 1


@dataclass(frozen=True)
class AgentConfig:
    algorithm: str = "thrifty"
    obs_dim: int = 51
    act_dim: int = 5
    # high - low of every action dim ([-1, 1] -> 2); used to scale SafeDAgger/LazyDAgger beta
    action_range: float = 2.0
    alpha_h: float = 0.01
    min_tuning_samples: int = 25
    q_switch_to_human: float = 0.48  # a priori: ask if Q < 0.48 (risk > 0.52)
    q_switch_to_robot: float = 0.495  # a priori: back if Q > 0.495 (risk < 0.505)
    discrepancy_beta_h: float | None = None  # None: the algorithm's (0.008 / 0.015)
    lazy_beta_r_ratio: float | None = None  # None: the algorithm's (0.25)
    scale_discrepancy_by_action_range: bool = True
    unsafe_prob_threshold: float = 0.5
    holdout_fraction: float | None = None  # None: the algorithm's initial hold-out
    seed: int = 0
    torch_threads: int | None = 1
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    q: QConfig = field(default_factory=QConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)

    def __post_init__(self) -> None:
        get_algorithm(self.algorithm)
        check_positive_int("obs_dim", self.obs_dim)
        check_positive_int("act_dim", self.act_dim)
        check_range("action_range", self.action_range, 0.0, 1e9, lo_open=True)
        check_range("alpha_h", self.alpha_h, 0.0, 1.0, lo_open=True, hi_open=True)
        check_positive_int("min_tuning_samples", self.min_tuning_samples)
        check_range("q_switch_to_human", self.q_switch_to_human, 0.0, 1.0)
        check_range("q_switch_to_robot", self.q_switch_to_robot, 0.0, 1.0)
        check_range("unsafe_prob_threshold", self.unsafe_prob_threshold, 0.0, 1.0, lo_open=True, hi_open=True)
        if self.holdout_fraction is not None:
            check_range("holdout_fraction", self.holdout_fraction, 0.0, 1.0, hi_open=True)
        if self.lazy_beta_r_ratio is not None:
            check_range("lazy_beta_r_ratio", self.lazy_beta_r_ratio, 0.0, 1.0, lo_open=True)
        if self.torch_threads is not None:
            check_positive_int("torch_threads", self.torch_threads)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise LearningError(f"seed must be a non-negative integer, got {self.seed!r}")
        for name, cls in (("ensemble", EnsembleConfig), ("q", QConfig), ("classifier", ClassifierConfig)):
            if not isinstance(getattr(self, name), cls):
                raise LearningError(f"AgentConfig.{name} must be a {cls.__name__}")

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> AgentConfig:
        return config_from_dict(
            cls, data, nested={"ensemble": EnsembleConfig, "q": QConfig, "classifier": ClassifierConfig}
        )


class Evaluation(NamedTuple):
    action: np.ndarray  # pi_r(s), float64, (A,) or (B, A)
    novelty: float | np.ndarray
    risk: float | np.ndarray  # 1 - Q(s, pi_r(s)); NaN if Q is untrained
    unsafe_prob: float | np.ndarray  # classifier P(unsafe); NaN if the algorithm has none / untrained


class RobotDecision(NamedTuple):
    ask_help: bool
    reason: str
    action: np.ndarray
    novelty: float
    risk: float


class HumanDecision(NamedTuple):
    cede: bool
    reason: str


@dataclass
class InitialFit:
    policy: FitReport
    n_train: int
    n_holdout: int
    thresholds: Thresholds
    classifier: FitReport | None = None
    train_index: np.ndarray | None = None  # rows of the demos used for the initial BC
    holdout_index: np.ndarray | None = None  # rows held out (delta_h is computed on them)
    refit: FitReport | None = None  # the refit on all demos after the thresholds were set


class Agent:
    """See the module docstring."""

    def __init__(self, config: AgentConfig | None = None, **overrides: Any) -> None:
        if config is None:
            config = AgentConfig.from_dict(overrides)
        elif overrides:
            config = AgentConfig.from_dict({**config.to_dict(), **overrides})
        self.config = config
        self.spec: AlgorithmSpec = get_algorithm(config.algorithm)
        self.gate = make_gate(config.algorithm)
        self._rng = np.random.default_rng(config.seed)
        self.policy = EnsemblePolicy(config.obs_dim, config.act_dim, config.ensemble, self._rng)
        self.q = QRisk(config.obs_dim, config.act_dim, config.q, self._rng)
        self.classifier: DiscrepancyClassifier | None = (
            DiscrepancyClassifier(config.obs_dim, config.classifier, self._rng)
            if self.spec.uses_classifier
            else None
        )
        self.tuner = ThresholdTuner(self._default_thresholds(), config.alpha_h, config.min_tuning_samples)
        self.version = 0
        self.last_signals: GateSignals | None = None

    def _default_thresholds(self) -> Thresholds:
        c, s = self.config, self.spec
        unsafe = lazy = math.nan
        beta = c.discrepancy_beta_h if c.discrepancy_beta_h is not None else s.discrepancy_beta_h
        if s.uses_classifier and beta is not None:
            unsafe = scaled_discrepancy_threshold(
                beta, c.act_dim, c.action_range, c.scale_discrepancy_by_action_range
            )
            ratio = c.lazy_beta_r_ratio if c.lazy_beta_r_ratio is not None else s.lazy_beta_r_ratio
            if ratio is not None:
                lazy = ratio * unsafe
        return Thresholds(
            beta_h=1.0 - c.q_switch_to_human,
            beta_r=1.0 - c.q_switch_to_robot,
            unsafe_discrepancy=unsafe,
            lazy_cede_discrepancy=lazy,
            unsafe_prob=c.unsafe_prob_threshold,
        )

    # ---- thresholds -----------------------------------------------------------------------
    @property
    def thresholds(self) -> Thresholds:
        return self.tuner.thresholds

    def set_thresholds(self, **values: float) -> Thresholds:
        """Override thresholds by name (e.g. ``delta_h=0.01``); returns the new set."""
        self.tuner.thresholds = Thresholds.from_dict({**self.thresholds.to_dict(), **values})
        return self.thresholds

    def end_episode(self) -> bool:
        """Re-tune thresholds after an episode (Thrifty family only). True if they changed."""
        return self.tuner.end_episode() if self.spec.tunes_thresholds else False

    def new_iteration(self) -> None:
        self.tuner.new_iteration()

    # ---- decisions --------------------------------------------------------------------------
    def _eval_batch(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        mean, nov = self.policy.stats_batch(x)
        bsz = x.shape[0]
        if self.q.fitted:
            risk = 1.0 - self.q.q_batch(x, mean.astype(np.float32))
        else:
            risk = np.full(bsz, np.nan)
        if self.classifier is not None and self.classifier.fitted:
            up = self.classifier.prob_batch(x)
        else:
            up = np.full(bsz, np.nan)
        return mean, nov, risk, up

    def evaluate(self, obs: np.ndarray) -> Evaluation:
        """pi_r(s), novelty, risk and P(unsafe) for obs (D,) or (B, D)."""
        self.policy.require_fitted()
        x, single = as_obs_batch(obs, self.config.obs_dim)
        a, nov, risk, up = self._eval_batch(x)
        if single:
            return Evaluation(a[0], float(nov[0]), float(risk[0]), float(up[0]))
        return Evaluation(a, nov, risk, up)

    def _require_models(self) -> None:
        self.policy.require_fitted()
        if self.spec.uses_risk:
            self.q.require_fitted()
        if self.classifier is not None:
            self.classifier.require_fitted()

    def _signals(
        self, nov: float, risk: float, up: float, disc: float | None, human_wants_control: bool | None
    ) -> GateSignals:
        unsafe = None if self.classifier is None else bool(up > self.thresholds.unsafe_prob)
        return GateSignals(
            novelty=nov,
            risk=None if math.isnan(risk) else risk,
            unsafe=unsafe,
            discrepancy=disc,
            human_wants_control=human_wants_control,
        )

    def decide_robot(
        self, obs: np.ndarray, human_wants_control: bool | None = None, observe: bool = True
    ) -> RobotDecision:
        """Robot mode at ``obs``: should the supervisor take over at this state?

        ``human_wants_control`` is HG-DAgger's signal (the person or :class:`thrifty_core.simulated_human.SimulatedHuman`).
        """
        self._require_models()
        x, single = as_obs_batch(obs, self.config.obs_dim)
        if not single:
            raise LearningError("decide_robot takes one observation of shape (obs_dim,)")
        a, nov, risk, up = self._eval_batch(x)
        action, n, r, u = a[0], float(nov[0]), float(risk[0]), float(up[0])
        sig = self._signals(n, r, u, None, human_wants_control)
        self.last_signals = sig
        if observe and self.spec.tunes_thresholds:
            self.tuner.observe_robot_state(n, r)
        d = self.gate.decide(ROBOT, sig, self.thresholds)
        return RobotDecision(d.mode == HUMAN, d.reason, action, n, r)

    def decide_human(
        self, obs: np.ndarray, a_h: np.ndarray, human_wants_control: bool | None = None
    ) -> HumanDecision:
        """Human mode: the supervisor chose ``a_h`` at ``obs``; does control return to the robot?"""
        self._require_models()
        x, single = as_obs_batch(obs, self.config.obs_dim)
        ah, single_a = as_obs_batch(a_h, self.config.act_dim, "supervisor action")
        if not (single and single_a):
            raise LearningError("decide_human takes one observation and one supervisor action")
        a, nov, risk, up = self._eval_batch(x)
        disc = float(np.sum((a[0] - ah[0].astype(np.float64)) ** 2))
        sig = self._signals(float(nov[0]), float(risk[0]), float(up[0]), disc, human_wants_control)
        self.last_signals = sig
        d = self.gate.decide(HUMAN, sig, self.thresholds)
        return HumanDecision(d.mode == ROBOT, d.reason)

    # ---- training -----------------------------------------------------------------------------
    def fit_policy(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        progress: ProgressFn | None = None,
        *,
        steps: int | None = None,
        val_obs: np.ndarray | None = None,
        val_act: np.ndarray | None = None,
    ) -> FitReport:
        """Retrain pi_r from scratch on D_h = (obs, act) (Algorithm 1 line 24)."""
        with torch_threads(self.config.torch_threads):
            rep = self.policy.fit(
                obs, act, self._rng, steps=steps, progress=progress, val_obs=val_obs, val_act=val_act
            )
        self.version += 1
        return rep

    def fit_q(
        self,
        transitions: Transitions,
        progress: ProgressFn | None = None,
        *,
        steps: int | None = None,
        reinit: bool = False,
    ) -> FitReport:
        """Fit Q-risk on D_r U D_h transitions, with pi_r(s') from the current policy."""
        self.policy.require_fitted()
        if not isinstance(transitions, Transitions):
            raise LearningError(f"fit_q needs Transitions, got {type(transitions).__name__}")
        if len(transitions) == 0:
            raise LearningError("Q training data is empty")
        next_a = self.policy.act(transitions.next_obs).astype(np.float32)
        with torch_threads(self.config.torch_threads):
            rep = self.q.fit(transitions, next_a, self._rng, steps=steps, reinit=reinit, progress=progress)
        self.version += 1
        return rep

    def classifier_labels(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        o, a = check_pairs(obs, act, self.config.obs_dim, self.config.act_dim, "classifier data")
        return discrepancy_labels(self.policy.act(o), a, self.thresholds.unsafe_discrepancy)

    def fit_classifier(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        progress: ProgressFn | None = None,
        *,
        steps: int | None = None,
    ) -> FitReport:
        """Fit the SafeDAgger/LazyDAgger classifier on D_h with labels from the current policy."""
        if self.classifier is None:
            raise LearningError(f"algorithm {self.spec.name!r} has no discrepancy classifier")
        self.policy.require_fitted()
        o, a = check_pairs(obs, act, self.config.obs_dim, self.config.act_dim, "classifier data")
        labels = self.classifier_labels(o, a)
        with torch_threads(self.config.torch_threads):
            rep = self.classifier.fit(o, labels, self._rng, steps=steps, progress=progress)
        self.version += 1
        return rep

    def fit_initial(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        progress: ProgressFn | None = None,
        *,
        holdout_fraction: float | None = None,
        steps: int | None = None,
        classifier_steps: int | None = None,
        refit: bool = True,
    ) -> InitialFit:
        """Algorithm 1 lines 1-2 and 5: BC on the offline demos minus a random hold-out, then
        delta_h = q(held-out novelty, 1 - alpha_h) and delta_r = mean training discrepancy
        (Thrifty family), and the classifier on all demos with labels from the split policy
        (SafeDAgger/LazyDAgger: the held-out rows give it real "unsafe" examples). Then, with
        ``refit`` (default), pi_r is refit on ALL of the demos: Algorithm 1 line 2 initialises
        pi_r by BC on D_h, and the appendix mentions no hold-out, so the first online iteration
        runs with a policy fit on all of D_h (the authors' code kept the split policy for the
        whole first iteration). The thresholds and the classifier stay as set from the split.
        Without a hold-out (HG-DAgger, BC) the first fit already used all rows."""
        o, a = check_pairs(obs, act, self.config.obs_dim, self.config.act_dim, "offline demos")
        frac = holdout_fraction
        if frac is None:
            frac = (
                self.config.holdout_fraction
                if self.config.holdout_fraction is not None
                else self.spec.initial_holdout_fraction
            )
        check_range("holdout_fraction", frac, 0.0, 1.0, hi_open=True)
        n = o.shape[0]
        n_train = int((1.0 - frac) * n) if frac > 0 else n
        if n_train < 1 or (frac > 0 and n_train == n):
            raise LearningError(f"cannot hold out {frac:.0%} of {n} demo rows")
        perm = self._rng.permutation(n)
        tr, ho = perm[:n_train], perm[n_train:]
        rep = self.fit_policy(
            o[tr],
            a[tr],
            progress,
            steps=steps,
            val_obs=o[ho] if ho.size else None,
            val_act=a[ho] if ho.size else None,
        )
        if self.spec.tunes_thresholds:
            if ho.size == 0:
                raise LearningError(f"{self.spec.name} needs a hold-out (> 0) to set delta_h")
            th = initial_thresholds(
                np.asarray(self.policy.novelty(o[ho])).reshape(-1),
                np.asarray(discrepancy(self.policy.act(o[tr]), a[tr])),
                self.config.alpha_h,
                self.thresholds,
            )
            self.tuner.thresholds = th
        clf = (
            self.fit_classifier(o, a, progress, steps=classifier_steps)
            if self.classifier is not None
            else None
        )
        refit_rep = self.fit_policy(o, a, progress, steps=steps) if refit and ho.size else None
        return InitialFit(rep, int(tr.size), int(ho.size), self.thresholds, clf, tr, ho, refit_rep)

    def retrain(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        transitions: Transitions | None = None,
        progress: ProgressFn | None = None,
        *,
        policy_steps: int | None = None,
        q_steps: int | None = None,
    ) -> dict[str, FitReport]:
        """Algorithm 1 lines 24-26 for this algorithm: policy on D_h; classifier (labels from
        the new policy); Q on ``transitions`` if the algorithm uses risk. BC: no-op."""
        out: dict[str, FitReport] = {}
        if not self.spec.learns_online:
            return out
        out["policy"] = self.fit_policy(obs, act, progress, steps=policy_steps)
        if self.classifier is not None:
            out["classifier"] = self.fit_classifier(obs, act, progress)
        if self.spec.uses_risk and transitions is not None and len(transitions):
            out["q"] = self.fit_q(transitions, progress, steps=q_steps)
        return out

    # ---- state ------------------------------------------------------------------------------
    def state_tensors(self) -> dict[str, torch.Tensor]:
        t = self.policy.state_tensors()
        t.update(self.q.state_tensors())
        if self.classifier is not None:
            t.update(self.classifier.state_tensors())
        return t

    def meta(self) -> dict[str, Any]:
        return {
            "format": FORMAT_VERSION,
            "config": self.config.to_dict(),
            "tuner": self.tuner.state_dict(),
            "fitted": {
                "policy": self.policy.fitted,
                "q": self.q.fitted,
                "classifier": bool(self.classifier is not None and self.classifier.fitted),
            },
            "version": self.version,
            "rng": self._rng.bit_generator.state,
        }

    @classmethod
    def from_parts(cls, meta: Mapping[str, Any], tensors: Mapping[str, torch.Tensor]) -> Agent:
        """Rebuild an agent from :meth:`meta` and :meth:`state_tensors` (raises LearningError)."""
        if not isinstance(meta, Mapping):
            raise LearningError("agent metadata must be a mapping")
        if meta.get("format") != FORMAT_VERSION:
            raise LearningError(
                f"agent format {meta.get('format')!r} is not supported (expected {FORMAT_VERSION})"
            )
        try:
            agent = cls(AgentConfig.from_dict(meta["config"]))
            fitted = meta["fitted"]
            tensors = dict(tensors)
            agent.policy.load_state_tensors(tensors)
            agent.q.load_state_tensors(tensors)
            if agent.classifier is not None:
                agent.classifier.load_state_tensors(tensors)
            expected = set(agent.state_tensors())
            extra = sorted(set(tensors) - expected)
            if extra:
                raise LearningError(f"unexpected tensors: {', '.join(extra[:5])}")
            agent.policy.fitted = bool(fitted["policy"])
            agent.q.fitted = bool(fitted["q"])
            if agent.classifier is not None:
                agent.classifier.fitted = bool(fitted["classifier"])
            agent.tuner = ThresholdTuner.from_state_dict(meta["tuner"])
            agent.version = int(meta["version"])
            agent._rng.bit_generator.state = meta["rng"]
        except LearningError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise LearningError(f"agent state does not match its config: {exc}") from exc
        return agent

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        torch.save({"meta": json.dumps(self.meta()), "tensors": self.state_tensors()}, buf)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> Agent:
        try:
            blob = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
            meta = json.loads(blob["meta"])
            tensors = blob["tensors"]
        except Exception as exc:  # torch raises many types for corrupt input
            raise LearningError(f"not a serialized agent: {exc}") from exc
        return cls.from_parts(meta, tensors)

    def with_models_from(self, trained: Agent) -> Agent:
        """A new agent with ``trained``'s networks (and version) and THIS agent's thresholds
        and tuner samples. For the app: train a clone in the background, then
        ``agent = agent.with_models_from(trained)`` in the fleet loop (one assignment)."""
        if not isinstance(trained, Agent) or trained.config != self.config:
            raise LearningError("with_models_from needs an agent with the same configuration")
        new = trained.clone()
        new.tuner = ThresholdTuner.from_state_dict(self.tuner.state_dict())
        return new

    def clone(self) -> Agent:
        """An independent deep copy (same weights, thresholds, tuner samples, RNG state)."""
        return Agent.from_bytes(self.to_bytes())

    def __reduce__(self) -> tuple[Any, tuple[bytes]]:
        return (Agent.from_bytes, (self.to_bytes(),))

    def __repr__(self) -> str:
        return (
            f"Agent({self.spec.name!r}, obs_dim={self.config.obs_dim}, act_dim={self.config.act_dim}, "
            f"version={self.version}, fitted policy={self.policy.fitted} q={self.q.fitted})"
        )
