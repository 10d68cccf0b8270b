"""SafeDAgger / LazyDAgger discrepancy classifier f(s) = P(||pi_r(s) - pi_h(s)||^2 > beta).

MLP 128x128 ReLU with a sigmoid output (the authors' code), trained on D_h with labels
computed from the CURRENT policy against the supervisor's labels (the agent computes them,
see :func:`discrepancy_labels`). It trains on logits with ``binary_cross_entropy_with_logits``
(numerically safer than BCE on a sigmoid output); the sigmoid is applied at inference.

Loss: plain binary cross-entropy by default, as the authors' code (no class weights). The
policy was fit to the same D_h, so "unsafe" rows are usually the minority (the appendix says
beta_h = 0.008 marks about 20% of states unsafe); :meth:`DiscrepancyClassifier.fit` reports
the labelled-unsafe share of its rows (``report.extra["unsafe_fraction"]``) and the experiment
runner records it per fit. Class re-weighting is an explicit option only:
``balance_classes=True`` weights the positive class by n_neg / n_pos in the loss (capped at
``max_class_weight``), which makes the classifier flag more states at the 0.5 decision
threshold and so raises SafeDAgger's/LazyDAgger's intervention counts. With a single class
present the classifier learns that constant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from thrifty_core.learning._config import ProgressFn, call_progress, check_positive_int, check_range
from thrifty_core.learning._nets import BatchedMLP, NumpyMLP, _np_act, as_obs_batch, make_adam
from thrifty_core.learning.ensemble import FitReport
from thrifty_core.learning.errors import LearningError, NotFittedError


@dataclass(frozen=True)
class ClassifierConfig:
    hidden: tuple[int, ...] = (128, 128)
    lr: float = 1e-3
    batch_size: int = 100
    # 5 x 500 steps, the same budget as one policy fit (authors' code)
    steps: int = 2_500
    balance_classes: bool = False  # plain BCE (the authors'); True: weight positives n_neg/n_pos
    max_class_weight: float = 10.0
    progress_every: int = 100

    def __post_init__(self) -> None:
        for name in ("batch_size", "steps", "progress_every"):
            check_positive_int(f"classifier.{name}", getattr(self, name))
        object.__setattr__(self, "hidden", tuple(self.hidden))
        for h in self.hidden:
            check_positive_int("classifier.hidden sizes", h)
        check_range("classifier.lr", self.lr, 0.0, 1.0, lo_open=True)
        check_range("classifier.max_class_weight", self.max_class_weight, 1.0, 1e6)


def discrepancy(a: np.ndarray, b: np.ndarray) -> np.ndarray | float:
    """Squared L2 distance ||a - b||^2 over the last axis (float for single vectors)."""
    d = np.sum((np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)) ** 2, axis=-1)
    return float(d) if np.ndim(d) == 0 else d


def discrepancy_labels(
    robot_actions: np.ndarray, supervisor_actions: np.ndarray, threshold: float
) -> np.ndarray:
    """1 where ||pi_r(s) - a_h||^2 > threshold ("unsafe"), else 0."""
    return np.asarray(discrepancy(robot_actions, supervisor_actions) > threshold, dtype=bool)


class DiscrepancyClassifier:
    def __init__(
        self, obs_dim: int, config: ClassifierConfig | None = None, rng: np.random.Generator | None = None
    ) -> None:
        self.obs_dim = int(obs_dim)
        self.config = config or ClassifierConfig()
        self.net = BatchedMLP(1, (self.obs_dim, *self.config.hidden, 1), "relu", "identity", rng)
        self.fitted = False
        self._snap: NumpyMLP | None = None

    def fit(
        self,
        obs: np.ndarray,
        labels: np.ndarray,
        rng: np.random.Generator,
        *,
        steps: int | None = None,
        reinit: bool = True,
        progress: ProgressFn | None = None,
    ) -> FitReport:
        o, _ = as_obs_batch(obs, self.obs_dim, "classifier observations")
        y = np.asarray(labels, dtype=bool).reshape(-1)
        if y.shape[0] != o.shape[0] or o.shape[0] == 0:
            raise LearningError(
                f"classifier needs one label per observation (>0 rows), got {o.shape[0]} obs, {y.shape[0]} labels"
            )
        cfg = self.config
        total = cfg.steps if steps is None else int(steps)
        check_positive_int("steps", total)
        if reinit:
            self.net.reset_parameters(rng)
        n_pos = int(y.sum())
        n_neg = int(y.size - n_pos)
        pos_weight = 1.0
        if cfg.balance_classes and n_pos > 0 and n_neg > 0:
            pos_weight = float(np.clip(n_neg / n_pos, 1.0 / cfg.max_class_weight, cfg.max_class_weight))
        o_t = torch.from_numpy(o)
        y_t = torch.from_numpy(y.astype(np.float32))
        pw = torch.tensor(pos_weight)
        opt = make_adam(self.net.parameters(), cfg.lr)
        report = FitReport(steps=total)
        running: list[float] = []
        chunk = max(1, min(500, total))
        n = o.shape[0]
        for step in range(1, total + 1):
            idx = torch.from_numpy(rng.integers(0, n, size=cfg.batch_size))
            logits = self.net(o_t[idx])[0, :, 0]
            loss = F.binary_cross_entropy_with_logits(logits, y_t[idx], pos_weight=pw)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            running.append(float(loss.detach()))
            if step % chunk == 0 or step == total:
                report.train_loss.append(float(np.mean(running)))
                running = []
            call_progress(progress, "classifier", step, total, cfg.progress_every)
        self._snap = None
        self.fitted = True
        pred = np.asarray(self.unsafe_prob(o)) > 0.5
        report.extra = {
            "positives": float(n_pos),
            "rows": float(y.size),
            "unsafe_fraction": float(n_pos / y.size),
            "pos_weight": pos_weight,
            "train_accuracy": float(np.mean(pred == y)),
            "train_recall": float(np.mean(pred[y])) if n_pos else float("nan"),
            "train_false_alarm": float(np.mean(pred[~y])) if n_neg else float("nan"),
        }
        return report

    def _snapshot(self) -> NumpyMLP:
        if self._snap is None:
            self._snap = self.net.snapshot()
        return self._snap

    def invalidate_cache(self) -> None:
        self._snap = None

    def prob_batch(self, obs32: np.ndarray) -> np.ndarray:
        """P(unsafe) for validated float32 (B, D) -> (B,) float64."""
        logits = self._snapshot()(obs32)[0, :, 0].astype(np.float64)
        return _np_act("sigmoid", logits)

    def unsafe_prob(self, obs: np.ndarray) -> np.ndarray | float:
        o, single = as_obs_batch(obs, self.obs_dim)
        p = self.prob_batch(o)
        return float(p[0]) if single else p

    def require_fitted(self) -> None:
        if not self.fitted:
            raise NotFittedError(
                "the discrepancy classifier has not been trained yet: call fit_classifier first"
            )

    def state_tensors(self, prefix: str = "classifier.") -> dict[str, torch.Tensor]:
        return {prefix + k: v.detach().clone() for k, v in self.net.state_dict().items()}

    def load_state_tensors(self, tensors: dict[str, torch.Tensor], prefix: str = "classifier.") -> None:
        self.net.load_state_dict(
            {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}, strict=True
        )
        self._snap = None
