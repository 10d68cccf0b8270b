"""Threshold tuning from alpha_h: order statistic, tuner rules, achieved switch rates."""

from __future__ import annotations

import numpy as np
import pytest

from thrifty_core.learning import (
    ROBOT,
    GateSignals,
    LearningError,
    Thresholds,
    ThresholdTuner,
    initial_thresholds,
    make_gate,
    order_statistic,
)


def test_order_statistic() -> None:
    x = [5.0, 1.0, 4.0, 2.0, 3.0]
    assert order_statistic(x, 0.0) == 1.0
    assert order_statistic(x, 0.5) == 3.0  # sorted(x)[int(2.5)] = sorted(x)[2]
    assert order_statistic(x, 0.99) == 5.0  # int(4.95) = 4
    assert order_statistic(x, 1.0) == 5.0  # index 5 clamped to n - 1
    assert order_statistic([7.0], 0.99) == 7.0
    rng = np.random.default_rng(0)
    y = rng.standard_normal(1001)
    assert order_statistic(y, 0.9) == sorted(y)[900]
    with pytest.raises(LearningError, match="empty"):
        order_statistic([], 0.5)
    with pytest.raises(LearningError, match="p"):
        order_statistic(x, 1.5)
    with pytest.raises(LearningError, match="NaN"):
        order_statistic([1.0, np.nan], 0.5)


def test_initial_thresholds() -> None:
    nov = np.arange(100, dtype=float)
    th = initial_thresholds(nov, np.array([0.1, 0.3]), alpha_h=0.05)
    assert th.delta_h == 95.0 and th.delta_r == pytest.approx(0.2)
    assert (th.beta_h, th.beta_r) == (pytest.approx(0.52), pytest.approx(0.505))  # a priori Q 0.48 / 0.495


def test_tuner_rules() -> None:
    t = ThresholdTuner(Thresholds(delta_h=1.0, delta_r=0.5), alpha_h=0.1, min_samples=25)
    rng = np.random.default_rng(1)
    nov = rng.uniform(size=25)
    risk = rng.uniform(size=25)
    for n, r in zip(nov, risk):
        t.observe_robot_state(n, r)
    assert not t.end_episode()  # 25 is not MORE than 25
    assert t.thresholds.delta_h == 1.0 and t.thresholds.beta_h == pytest.approx(0.52)
    t.observe_robot_state(0.5, 0.5)
    assert t.end_episode()
    allnov, allrisk = np.append(nov, 0.5), np.append(risk, 0.5)
    assert t.thresholds.delta_h == sorted(allnov)[int(0.9 * 26)]
    assert t.thresholds.beta_h == sorted(allrisk)[int(0.9 * 26)]
    assert t.thresholds.beta_r == float(np.median(allrisk))
    assert t.thresholds.delta_r == 0.5  # never re-tuned
    # a new iteration forgets the samples but keeps the thresholds
    before = t.thresholds
    t.new_iteration()
    assert t.n_novelty == 0 and t.thresholds == before
    for _ in range(30):
        t.observe_robot_state(0.123, None)  # no risk (e.g. the -Risk ablation)
    assert t.end_episode()
    assert t.thresholds.delta_h == 0.123 and t.thresholds.beta_h == before.beta_h
    state = t.state_dict()
    t2 = ThresholdTuner.from_state_dict(state)
    assert t2.state_dict() == state
    with pytest.raises(LearningError):
        ThresholdTuner(alpha_h=0.0)


def _tune(stream_nov: np.ndarray, stream_risk: np.ndarray, alpha: float, episode: int = 1000) -> Thresholds:
    t = ThresholdTuner(Thresholds(delta_h=0.0, delta_r=0.1), alpha_h=alpha)
    for start in range(0, stream_nov.size, episode):
        for n, r in zip(stream_nov[start : start + episode], stream_risk[start : start + episode]):
            t.observe_robot_state(n, r)
        t.end_episode()
    return t.thresholds


def _switch_rate(name: str, th: Thresholds, nov: np.ndarray, risk: np.ndarray) -> float:
    """Fraction of fresh robot-mode states at which the gate asks for help (a context switch)."""
    use_nov = name in ("thrifty", "thrifty-no-risk")
    use_risk = name in ("thrifty", "thrifty-no-novelty")
    ask = np.zeros(nov.size, bool)
    if use_nov:
        ask |= nov > th.delta_h
    if use_risk:
        ask |= risk > th.beta_h
    gate = make_gate(name)  # the vectorized rule must agree with the gate itself
    for i in range(3000):
        d = gate.decide(ROBOT, GateSignals(novelty=float(nov[i]), risk=float(risk[i])), th)
        assert (d.mode != ROBOT) == ask[i]
    return float(ask.mean())


def _streams(rng: np.random.Generator, n: int, correlated: bool) -> tuple[np.ndarray, np.ndarray]:
    nov = rng.lognormal(-5.0, 1.0, size=n)
    risk = 1.0 - np.exp(-40.0 * nov) if correlated else rng.beta(2.0, 5.0, size=n)
    return nov, risk


@pytest.mark.parametrize("alpha", [0.01, 0.05])
@pytest.mark.parametrize("name", ["thrifty-no-risk", "thrifty-no-novelty"])
def test_single_criterion_achieves_alpha_within_10_percent(name: str, alpha: float) -> None:
    rng = np.random.default_rng(2)
    th = _tune(*_streams(rng, 100_000, correlated=False), alpha=alpha)
    rate = _switch_rate(name, th, *_streams(rng, 400_000, correlated=False))
    assert abs(rate - alpha) / alpha < 0.10, f"{name}: achieved {rate:.4f} for alpha_h {alpha}"


def test_thrifty_union_rate_between_alpha_and_twice_alpha() -> None:
    alpha = 0.01
    rng = np.random.default_rng(3)
    # novelty and risk measure the same thing: the union fires on the same states -> alpha
    th = _tune(*_streams(rng, 100_000, correlated=True), alpha=alpha)
    rate = _switch_rate("thrifty", th, *_streams(rng, 400_000, correlated=True))
    assert abs(rate - alpha) / alpha < 0.10, f"correlated: {rate:.4f}"
    # independent criteria: 2 alpha - alpha^2 (documented consequence of the paper's rule)
    th = _tune(*_streams(rng, 100_000, correlated=False), alpha=alpha)
    rate = _switch_rate("thrifty", th, *_streams(rng, 400_000, correlated=False))
    expected = 2 * alpha - alpha**2
    assert abs(rate - expected) / expected < 0.10, f"independent: {rate:.4f} vs {expected:.4f}"
