"""ThriftyDAgger's threshold tuning from the context-switch budget alpha_h (paper Sec. 4.4).

- Order statistic ``q(x, p) = sorted(x)[int(p * n)]`` (index clamped to [0, n-1]; empty
  input is an error).
- Initial: ``delta_h = q(novelty on the held-out 10% of the offline demos, 1 - alpha_h)``;
  ``delta_r`` = mean ||pi_r(s) - a_h||^2 on the training part after the initial BC; risk
  thresholds a priori (ask if Q < 0.48, i.e. risk > 0.52; back if Q > 0.495).
- After every episode, once MORE than ``min_samples`` (25) robot-mode states were seen in the
  current iteration: ``delta_h = q(novelty, 1 - alpha_h)``, ``beta_h = q(risk, 1 - alpha_h)``,
  ``beta_r = median(risk)``, over all robot-mode states seen so far in that iteration.
  ``delta_r`` stays fixed.

Note on the achieved rate: each ask criterion alone fires on a fraction alpha_h of robot-mode
states from the same distribution; ThriftyDAgger asks on "novelty OR risk", so its per-step
ask rate lies between alpha_h (criteria perfectly correlated) and 2 alpha_h - alpha_h^2
(independent). That is the paper's rule and is kept; ``tests/test_learning_tuning.py``
measures both ends.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from thrifty_core.learning._config import check_positive_int, check_range
from thrifty_core.learning.errors import LearningError
from thrifty_core.learning.gating import Thresholds


def order_statistic(x: Iterable[float] | np.ndarray, p: float) -> float:
    """``sorted(x)[int(p * n)]`` with the index clamped to [0, n - 1]."""
    arr = np.asarray(list(x) if not isinstance(x, np.ndarray) else x, dtype=np.float64).reshape(-1)
    n = arr.size
    if n == 0:
        raise LearningError("order statistic of an empty sample")
    if not np.all(np.isfinite(arr)):
        raise LearningError("order statistic: sample contains NaN or infinity")
    check_range("quantile p", p, 0.0, 1.0)
    k = min(max(int(p * n), 0), n - 1)
    return float(np.partition(arr, k)[k])


def initial_thresholds(
    heldout_novelty: np.ndarray, train_discrepancy: np.ndarray, alpha_h: float, base: Thresholds | None = None
) -> Thresholds:
    """delta_h from held-out novelty, delta_r = mean training discrepancy; risk ones from base."""
    base = base or Thresholds()
    d = np.asarray(train_discrepancy, dtype=np.float64)
    if d.size == 0:
        raise LearningError("initial thresholds: no training rows for delta_r")
    return base.with_values(delta_h=order_statistic(heldout_novelty, 1.0 - alpha_h), delta_r=float(d.mean()))


class ThresholdTuner:
    """Keeps the current :class:`Thresholds` and re-tunes them from robot-mode samples."""

    def __init__(
        self, thresholds: Thresholds | None = None, alpha_h: float = 0.01, min_samples: int = 25
    ) -> None:
        check_range("alpha_h", alpha_h, 0.0, 1.0, lo_open=True, hi_open=True)
        check_positive_int("min_samples", min_samples)
        self.alpha_h = float(alpha_h)
        self.min_samples = int(min_samples)
        self.thresholds = thresholds or Thresholds()
        self._novelty: list[float] = []
        self._risk: list[float] = []
        self.updates = 0  # how many end_episode calls changed thresholds (all iterations)

    # samples -------------------------------------------------------------------------
    def observe_robot_state(self, novelty: float | None, risk: float | None) -> None:
        """Record one robot-mode state. Non-finite/None values are skipped per signal
        (e.g. no Q for the -Risk ablation)."""
        if novelty is not None and np.isfinite(novelty):
            self._novelty.append(float(novelty))
        if risk is not None and np.isfinite(risk):
            self._risk.append(float(risk))

    @property
    def n_novelty(self) -> int:
        return len(self._novelty)

    @property
    def n_risk(self) -> int:
        return len(self._risk)

    def end_episode(self) -> bool:
        """Recompute delta_h (novelty) and beta_h/beta_r (risk) where > min_samples exist.
        Returns True if a threshold changed."""
        kw: dict[str, float] = {}
        p = 1.0 - self.alpha_h
        if len(self._novelty) > self.min_samples:
            kw["delta_h"] = order_statistic(np.asarray(self._novelty), p)
        if len(self._risk) > self.min_samples:
            r = np.asarray(self._risk)
            kw["beta_h"] = order_statistic(r, p)
            kw["beta_r"] = float(np.median(r))
        if not kw:
            return False
        changed = any(getattr(self.thresholds, k) != v for k, v in kw.items())
        self.thresholds = self.thresholds.with_values(**kw)
        self.updates += int(changed)
        return changed

    def new_iteration(self) -> None:
        """Forget this iteration's samples (thresholds are kept)."""
        self._novelty.clear()
        self._risk.clear()

    # state -----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "alpha_h": self.alpha_h,
            "min_samples": self.min_samples,
            "thresholds": self.thresholds.to_dict(),
            "novelty": list(self._novelty),
            "risk": list(self._risk),
            "updates": self.updates,
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> ThresholdTuner:
        try:
            t = cls(
                Thresholds.from_dict(state["thresholds"]), float(state["alpha_h"]), int(state["min_samples"])
            )
            t._novelty = [float(v) for v in state["novelty"]]
            t._risk = [float(v) for v in state["risk"]]
            t.updates = int(state.get("updates", 0))
        except (KeyError, TypeError, ValueError) as exc:
            raise LearningError(f"bad tuner state: {exc}") from exc
        return t
