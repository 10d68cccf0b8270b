"""Q-risk: the goal probability of a known Markov chain, goal-balanced batches, transitions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from thrifty_core.learning import LearningError, QConfig, QRisk, Transitions
from thrifty_core.learning.qrisk import GoalBalancedSampler


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


# Chain of 5 states (one-hot obs). From state i the robot reaches the goal with probability
# P_GOAL[i] (terminal); otherwise it moves to state i+1; from the last state a miss ends the
# episode at the horizon (terminal, no goal). Each state has N_PER transitions with exactly
# P_GOAL[i] * N_PER goal outcomes; overall 10% of transitions reach the goal, equal to the
# batch goal fraction, so goal-balanced sampling does not bias Q here.
P_GOAL = np.array([0.0, 0.05, 0.10, 0.15, 0.20])
N_PER = 400
GAMMA = 0.9999


def _analytic_q() -> np.ndarray:
    q = np.zeros(5)
    q[4] = P_GOAL[4]
    for i in range(3, -1, -1):
        q[i] = P_GOAL[i] + (1 - P_GOAL[i]) * GAMMA * q[i + 1]
    return q


def _chain_transitions(rng: np.random.Generator) -> Transitions:
    eye = np.eye(5, dtype=np.float32)
    obs, nxt, goal, done = [], [], [], []
    for i in range(5):
        n_goal = int(round(P_GOAL[i] * N_PER))
        for j in range(N_PER):
            hit = j < n_goal
            obs.append(eye[i])
            if hit:
                nxt.append(np.zeros(5, np.float32))
                goal.append(True)
                done.append(True)
            elif i < 4:
                nxt.append(eye[i + 1])
                goal.append(False)
                done.append(False)
            else:
                nxt.append(np.zeros(5, np.float32))
                goal.append(False)
                done.append(True)
    perm = rng.permutation(len(obs))
    act = np.zeros((len(obs), 1), np.float32)
    return Transitions(
        np.array(obs)[perm], act, np.array(nxt)[perm], np.array(goal)[perm], np.array(done)[perm]
    )


def test_q_learns_goal_probability_of_known_chain() -> None:
    rng = np.random.default_rng(0)
    data = _chain_transitions(rng)
    assert abs(data.goal.mean() - 0.1) < 1e-9
    q = QRisk(5, 1, QConfig(hidden=(64, 64), steps=3000, gamma=GAMMA), rng)
    rep = q.fit(data, np.zeros((len(data), 1), np.float32), rng)  # pi_r(s') = 0
    assert rep.extra["balanced"] == 1.0
    learned = np.asarray(q.q(np.eye(5), np.zeros((5, 1))))
    expected = _analytic_q()
    np.testing.assert_allclose(learned, expected, atol=0.05)
    # and it is not just the mean: the states are ordered like the analytic values
    assert learned[4] < learned[3] < learned[2]
    risk = np.asarray(q.risk(np.eye(5), np.zeros((5, 1))))
    np.testing.assert_allclose(risk, 1.0 - learned)


def test_goal_balanced_batches() -> None:
    rng = np.random.default_rng(1)
    goal = np.zeros(1000, bool)
    goal[:3] = True  # 0.3% goal rows in the data
    s = GoalBalancedSampler(goal, 50, 0.1)
    for _ in range(20):
        idx = s.sample(rng)
        assert idx.shape == (50,)
        assert goal[idx].sum() == 5
    none = GoalBalancedSampler(np.zeros(100, bool), 50, 0.1)
    assert not none.balanced and none.sample(rng).max() < 100
    allg = GoalBalancedSampler(np.ones(100, bool), 50, 0.1)
    assert not allg.balanced


def test_terminal_masks_and_goal_reward() -> None:
    # A single self-loop state that never reaches the goal and never ends: with gamma < 1 the
    # fixed point is 0; a terminal goal transition must give exactly 1.
    rng = np.random.default_rng(2)
    eye = np.eye(2, dtype=np.float32)
    obs = np.array([eye[0]] * 200 + [eye[1]] * 200)
    nxt = np.array([eye[0]] * 200 + [eye[1]] * 200)
    goal = np.array([False] * 200 + [True] * 200)
    data = Transitions(obs, np.zeros((400, 1)), nxt, goal, np.zeros(400))
    assert data.done[200:].all() and not data.done[:200].any()  # done forced at the goal
    q = QRisk(2, 1, QConfig(hidden=(32, 32), steps=1500, gamma=0.5, goal_fraction=0.5), rng)
    q.fit(data, np.zeros((400, 1)), rng)
    v = np.asarray(q.q(eye, np.zeros((2, 1))))
    assert v[0] < 0.1 and v[1] > 0.9


def test_q_is_the_min_over_heads() -> None:
    q = QRisk(3, 1, QConfig(hidden=(8,), steps=1), np.random.default_rng(0))
    with torch.no_grad():
        q.net.weights[-1].zero_()
        q.net.biases[-1][0] = 5.0
        q.net.biases[-1][1] = -5.0
    q.invalidate_cache()
    v = q.q(np.zeros(3), np.zeros(1))
    assert v == pytest.approx(1 / (1 + np.exp(5.0)), rel=1e-5)
    with torch.no_grad():
        q.net.biases[-1][1] = 7.0
    q.invalidate_cache()
    assert q.q(np.zeros(3), np.zeros(1)) == pytest.approx(1 / (1 + np.exp(-5.0)), rel=1e-5)


def test_transitions_from_trajectory_and_validation() -> None:
    obs = np.arange(12, dtype=float).reshape(4, 3)
    act = np.ones((3, 2))
    t = Transitions.from_trajectory(obs, act, success=True)
    assert len(t) == 3
    np.testing.assert_array_equal(t.next_obs, obs[1:])
    assert t.goal.tolist() == [False, False, True] and t.done.tolist() == [False, False, True]
    t2 = Transitions.from_trajectory(obs, act, success=False, ended=True)
    assert t2.goal.tolist() == [False] * 3 and t2.done.tolist() == [False, False, True]
    t3 = Transitions.from_trajectory(obs, act, success=False, ended=False)
    assert not t3.done.any()
    demo = Transitions.from_demo(obs, np.ones((4, 2)))
    assert len(demo) == 4 and demo.goal.tolist() == [False, False, False, True] and demo.done[-1]
    np.testing.assert_array_equal(demo.next_obs[:3], obs[1:])
    both = Transitions.concat([t, t2])
    assert len(both) == 6 and both.goal.sum() == 1
    with pytest.raises(LearningError, match="T\\+1"):
        Transitions.from_trajectory(obs, np.ones((4, 2)), True)
    with pytest.raises(LearningError, match="lengths differ"):
        Transitions(obs, np.ones((3, 2)), obs, np.zeros(4), np.zeros(4))
    with pytest.raises(LearningError, match="NaN"):
        Transitions(obs * np.nan, np.ones((4, 2)), obs, np.zeros(4), np.zeros(4))
    q = QRisk(3, 2, QConfig(hidden=(8,), steps=1))
    with pytest.raises(LearningError, match="next_actions"):
        q.fit(t, np.zeros((2, 2)), np.random.default_rng(0))
    with pytest.raises(LearningError, match="empty"):
        q.fit(Transitions.empty(3, 2), np.zeros((0, 2)), np.random.default_rng(0))
