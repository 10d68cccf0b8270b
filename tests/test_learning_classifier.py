"""Discrepancy classifier: labels, learning an imbalanced rule, threshold scaling in the agent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from thrifty_core.learning import (
    Agent,
    ClassifierConfig,
    DiscrepancyClassifier,
    EnsembleConfig,
    LearningError,
    discrepancy,
    discrepancy_labels,
)


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def test_discrepancy_and_labels() -> None:
    a = np.array([[0.0, 0.0], [1.0, 0.0], [0.3, 0.4]])
    b = np.zeros((3, 2))
    np.testing.assert_allclose(discrepancy(a, b), [0.0, 1.0, 0.25])
    assert discrepancy_labels(a, b, 0.25).tolist() == [False, True, False]  # strictly greater
    assert discrepancy(np.ones(3), np.zeros(3)) == 3.0


@pytest.mark.parametrize("balance", [True, False])
def test_classifier_learns_an_imbalanced_rule(balance: bool) -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(3000, 3))
    y = (x[:, 0] > 0.6) & (x[:, 1] > -0.5)  # ~15% positives
    clf = DiscrepancyClassifier(
        3, ClassifierConfig(hidden=(32, 32), steps=1500, balance_classes=balance), rng
    )
    rep = clf.fit(x, y, rng)
    assert 0.1 < y.mean() < 0.2
    if balance:
        assert rep.extra["pos_weight"] == pytest.approx((~y).sum() / y.sum())
    else:
        assert rep.extra["pos_weight"] == 1.0
    xt = rng.uniform(-1, 1, size=(4000, 3))
    yt = (xt[:, 0] > 0.6) & (xt[:, 1] > -0.5)
    pred = np.asarray(clf.unsafe_prob(xt)) > 0.5
    assert np.mean(pred == yt) > 0.93
    assert np.mean(pred[yt]) > 0.8  # recall on the minority class
    p1 = clf.unsafe_prob(xt[0])
    assert isinstance(p1, float) and 0.0 <= p1 <= 1.0


def test_balancing_flags_a_region_where_unsafe_is_likely_but_not_the_majority() -> None:
    # P(unsafe | x) = 0.4 for x > 0.5, else 0. Unweighted BCE predicts "safe" everywhere (0.4 <
    # 0.5); class balancing (documented choice) flags the region, catching the unsafe states.
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, size=(4000, 1))
    y = (x[:, 0] > 0.5) & (rng.uniform(size=4000) < 0.4)
    region = np.linspace(0.6, 1.0, 50)[:, None]
    outside = np.linspace(-1.0, 0.4, 50)[:, None]
    recalls = {}
    for balance in (True, False):
        clf = DiscrepancyClassifier(
            1, ClassifierConfig(hidden=(16, 16), steps=1500, balance_classes=balance), rng
        )
        clf.fit(x, y, rng)
        recalls[balance] = float(np.mean(np.asarray(clf.unsafe_prob(region)) > 0.5))
        assert np.mean(np.asarray(clf.unsafe_prob(outside)) > 0.5) < 0.1
    assert recalls[True] > 0.9 and recalls[False] < 0.2, recalls


def test_default_is_plain_bce_and_reports_the_unsafe_fraction() -> None:
    # the authors' loss: no class weights unless asked for (issue 13). In a region where
    # P(unsafe | x) = 0.4 plain BCE says "safe" (0.4 < 0.5); the old default (balanced) flagged it.
    assert ClassifierConfig().balance_classes is False
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, size=(4000, 1))
    y = (x[:, 0] > 0.5) & (rng.uniform(size=4000) < 0.4)
    clf = DiscrepancyClassifier(1, ClassifierConfig(hidden=(16, 16), steps=1500), rng)
    rep = clf.fit(x, y, rng)
    assert rep.extra["pos_weight"] == 1.0
    assert rep.extra["unsafe_fraction"] == pytest.approx(y.mean()) and 0.05 < y.mean() < 0.15
    region = np.linspace(0.6, 1.0, 50)[:, None]
    assert np.mean(np.asarray(clf.unsafe_prob(region)) > 0.5) < 0.2


def test_pos_weight_is_capped_and_single_class_ok() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(size=(500, 2))
    y = np.zeros(500, bool)
    y[:2] = True  # 2 positives vs 498 negatives
    clf = DiscrepancyClassifier(
        2, ClassifierConfig(hidden=(8,), steps=20, max_class_weight=10.0, balance_classes=True), rng
    )
    assert clf.fit(x, y, rng).extra["pos_weight"] == 10.0
    rep = clf.fit(x, np.zeros(500, bool), rng, steps=300)
    assert rep.extra["pos_weight"] == 1.0 and np.all(np.asarray(clf.unsafe_prob(x)) < 0.5)
    with pytest.raises(LearningError, match="one label per observation"):
        clf.fit(x, y[:10], rng)


def test_agent_scales_the_paper_thresholds_and_labels_with_the_current_policy() -> None:
    safe = Agent(algorithm="safedagger", obs_dim=4, act_dim=5)
    assert safe.thresholds.unsafe_discrepancy == pytest.approx(0.16)  # 0.008 * 5 * 2^2
    lazy = Agent(algorithm="lazydagger", obs_dim=4, act_dim=5)
    assert lazy.thresholds.unsafe_discrepancy == pytest.approx(0.3)
    assert lazy.thresholds.lazy_cede_discrepancy == pytest.approx(0.075)
    raw = Agent(
        algorithm="lazydagger",
        obs_dim=4,
        act_dim=5,
        scale_discrepancy_by_action_range=False,
        discrepancy_beta_h=0.05,
        lazy_beta_r_ratio=0.5,
    )
    assert raw.thresholds.unsafe_discrepancy == 0.05 and raw.thresholds.lazy_cede_discrepancy == 0.025
    assert Agent(algorithm="thrifty", obs_dim=4, act_dim=5).classifier is None
    # labels come from the current policy: fit the policy to zeros, supervisor labels differ
    rng = np.random.default_rng(2)
    obs = rng.uniform(-1, 1, size=(400, 4))
    act = np.zeros((400, 5))
    act[:100, 0] = 1.0  # discrepancy ~1 > 0.16 on these rows
    a = Agent(
        algorithm="safedagger",
        obs_dim=4,
        act_dim=5,
        ensemble=EnsembleConfig(hidden=(16,), epochs=1, steps_per_epoch=300),
    )
    a.fit_policy(obs, np.zeros((400, 5)))
    labels = a.classifier_labels(obs, act)
    assert labels[:100].all() and not labels[100:].any()
    with pytest.raises(LearningError, match="no discrepancy classifier"):
        Agent(algorithm="thrifty", obs_dim=4, act_dim=5).fit_classifier(obs, act)
