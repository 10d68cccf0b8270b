"""Agent: evaluate/decide flows per algorithm, initial thresholds, tuning, training, copies."""

from __future__ import annotations

import copy
import math
import pickle

import numpy as np
import pytest
import torch

from thrifty_core.errors import UnknownNameError
from thrifty_core.learning import (
    Agent,
    AgentConfig,
    ClassifierConfig,
    EnsembleConfig,
    LearningError,
    NotFittedError,
    QConfig,
    Transitions,
    order_statistic,
)

TINY = dict(
    obs_dim=6,
    act_dim=3,
    ensemble=EnsembleConfig(hidden=(16, 16), epochs=2, steps_per_epoch=60),
    q=QConfig(hidden=(16, 16), steps=100),
    classifier=ClassifierConfig(hidden=(16, 16), steps=100),
)


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _data(n: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, size=(n, 6))
    return obs, np.tanh(obs[:, :3])


def _transitions(obs: np.ndarray, act: np.ndarray) -> Transitions:
    parts = [
        Transitions.from_trajectory(obs[i : i + 31], act[i : i + 30], success=(i // 30) % 2 == 0)
        for i in range(0, 270, 30)
    ]
    return Transitions.concat(parts)


def _thrifty(**kw) -> Agent:
    a = Agent(algorithm=kw.pop("algorithm", "thrifty"), **{**TINY, **kw})
    obs, act = _data()
    a.fit_initial(obs, act)
    if a.spec.uses_risk:
        a.fit_q(_transitions(obs, act))
    return a


def test_fit_initial_sets_delta_h_and_delta_r_from_the_split() -> None:
    a = Agent(algorithm="thrifty", **TINY)
    obs, act = _data()
    init = a.fit_initial(obs, act, refit=False)
    assert (init.n_train, init.n_holdout) == (270, 30) and init.refit is None
    assert sorted(np.concatenate([init.train_index, init.holdout_index]).tolist()) == list(range(300))
    ho, tr = init.holdout_index, init.train_index
    assert a.thresholds.delta_h == order_statistic(np.asarray(a.policy.novelty(obs[ho])), 1 - 0.01)
    expected_r = float(np.mean(np.sum((a.policy.act(obs[tr]) - act[tr]) ** 2, axis=1)))
    assert a.thresholds.delta_r == pytest.approx(expected_r, rel=1e-6)  # labels are float32 inside
    assert (a.thresholds.beta_h, a.thresholds.beta_r) == (pytest.approx(0.52), pytest.approx(0.505))
    assert len(init.policy.val_loss) == 2 and a.version == 1


@pytest.mark.parametrize(
    ("algorithm", "rows"), [("thrifty", [270, 300]), ("lazydagger", [210, 300]), ("hgdagger", [300])]
)
def test_fit_initial_refits_on_all_demos_after_the_thresholds(algorithm: str, rows: list[int]) -> None:
    # Algorithm 1 line 2: pi_r is BC on all of D_h; the split only sets thresholds / classifier
    obs, act = _data()
    split = Agent(algorithm=algorithm, **TINY)
    split.fit_initial(obs, act, refit=False)
    a = Agent(algorithm=algorithm, **TINY)
    seen: list[int] = []
    real_fit = a.policy.fit

    def spy(o, *args, **kw):
        seen.append(len(o))
        return real_fit(o, *args, **kw)

    a.policy.fit = spy  # type: ignore[method-assign]  # records the rows each fit trained on
    init = a.fit_initial(obs, act)
    assert seen == rows and (init.refit is not None) == (len(rows) == 2)
    assert a.thresholds == split.thresholds  # set from the split, before the refit
    if init.refit is not None:
        ho = init.holdout_index
        err_split = np.mean((split.policy.act(obs[ho]) - act[ho]) ** 2)
        err_refit = np.mean((a.policy.act(obs[ho]) - act[ho]) ** 2)
        assert err_refit < err_split  # the held-out rows are now training rows
        assert a.version == split.version + 1


def test_evaluate_shapes_and_consistency() -> None:
    a = _thrifty()
    obs, _ = _data(20, seed=5)
    ev = a.evaluate(obs[0])
    assert ev.action.shape == (3,) and isinstance(ev.novelty, float) and 0.0 <= ev.risk <= 1.0
    assert math.isnan(ev.unsafe_prob)  # Thrifty has no classifier
    evb = a.evaluate(obs)
    assert evb.action.shape == (20, 3) and evb.novelty.shape == (20,) and evb.risk.shape == (20,)
    np.testing.assert_allclose(evb.action[0], ev.action, atol=1e-6)  # float32 round-off: batch vs single
    np.testing.assert_allclose(a.policy.act(obs), evb.action)
    np.testing.assert_allclose(
        evb.risk, 1.0 - np.asarray(a.q.q(obs, evb.action.astype(np.float32))), rtol=1e-6
    )


def test_thrifty_decisions_follow_thresholds_and_feed_the_tuner() -> None:
    a = _thrifty()
    o = _data(1, seed=9)[0][0]
    ev = a.evaluate(o)
    a.set_thresholds(delta_h=ev.novelty * 0.5, beta_h=2.0)
    d = a.decide_robot(o)
    assert d.ask_help and d.reason == "novelty" and d.novelty == ev.novelty and d.risk == ev.risk
    np.testing.assert_array_equal(d.action, ev.action)
    a.set_thresholds(delta_h=ev.novelty * 2 + 1, beta_h=ev.risk - 1e-6)
    assert a.decide_robot(o)[:2] == (True, "risk")
    a.set_thresholds(beta_h=ev.risk + 1e-6)
    assert a.decide_robot(o)[:2] == (False, "ok")
    assert a.tuner.n_novelty == 3
    a.decide_robot(o, observe=False)
    assert a.tuner.n_novelty == 3
    # human mode: cede needs discrepancy < delta_r and risk < beta_r
    a_h = ev.action + 0.1
    disc = float(np.sum((ev.action - a_h) ** 2))
    a.set_thresholds(delta_r=disc + 1e-6, beta_r=ev.risk + 1e-6)
    assert a.decide_human(o, a_h) == (True, "cede")
    assert a.last_signals.discrepancy == pytest.approx(disc)
    a.set_thresholds(delta_r=disc - 1e-6)
    assert a.decide_human(o, a_h) == (False, "hold")
    a.set_thresholds(delta_r=disc + 1e-6, beta_r=ev.risk - 1e-6)
    assert a.decide_human(o, a_h) == (False, "hold")
    # the tuner re-tunes after an episode only once > 25 robot-mode samples exist
    assert not a.end_episode()
    obs, _ = _data(30, seed=11)
    for x in obs:
        a.decide_robot(x)
    assert a.end_episode()
    assert a.thresholds.beta_r == pytest.approx(float(np.median(a.tuner.state_dict()["risk"])))
    a.new_iteration()
    assert a.tuner.n_risk == 0


def test_models_must_be_trained_first() -> None:
    a = Agent(algorithm="thrifty", **TINY)
    o = np.zeros(6)
    with pytest.raises(NotFittedError, match="policy"):
        a.evaluate(o)
    obs, act = _data()
    a.fit_initial(obs, act)
    assert math.isnan(a.evaluate(o).risk)  # untrained Q: no risk yet
    with pytest.raises(NotFittedError, match="Q-function"):
        a.decide_robot(o)
    nr = Agent(algorithm="thrifty-no-risk", **TINY)
    nr.fit_initial(obs, act)
    assert nr.decide_robot(o).reason in ("ok", "novelty")  # -Risk needs no Q
    with pytest.raises(LearningError, match="obs"):
        nr.decide_robot(np.zeros(5))
    with pytest.raises(LearningError, match="one observation"):
        nr.decide_robot(np.zeros((2, 6)))
    with pytest.raises(LearningError, match="supervisor action"):
        nr.decide_human(o, np.zeros(4))


def test_safedagger_and_lazydagger_use_the_classifier() -> None:
    obs, act = _data()
    for name in ("safedagger", "lazydagger"):
        a = Agent(algorithm=name, **TINY)
        init = a.fit_initial(obs, act)
        assert (init.n_train, init.n_holdout) == (210, 90)  # 30% hold-out (authors' code)
        assert init.classifier is not None and a.classifier.fitted
        o = obs[0]
        p = a.evaluate(o).unsafe_prob
        a.set_thresholds(unsafe_prob=p - 1e-9)
        assert a.decide_robot(o)[:2] == (True, "unsafe")
        a.set_thresholds(unsafe_prob=min(p + 1e-9, 1.0))
        assert a.decide_robot(o)[:2] == (False, "ok")
        a_r = a.evaluate(o).action
        if name == "safedagger":
            assert a.decide_human(o, a_r + 5.0) == (True, "safe")  # only the classifier counts
        else:
            assert a.decide_human(o, a_r) == (True, "cede")
            assert a.decide_human(o, a_r + 1.0) == (False, "hold")  # 3 > 0.075
        assert not a.end_episode()  # no tuning for these


def test_hgdagger_and_bc() -> None:
    obs, act = _data()
    hg = Agent(algorithm="hgdagger", **TINY)
    init = hg.fit_initial(obs, act)
    assert init.n_holdout == 0
    assert hg.decide_robot(obs[0], human_wants_control=True)[:2] == (True, "human")
    assert hg.decide_robot(obs[0], human_wants_control=False)[:2] == (False, "ok")
    assert hg.decide_human(obs[0], act[0], human_wants_control=False) == (True, "handback")
    with pytest.raises(LearningError, match="human_wants_control"):
        hg.decide_robot(obs[0])
    bc = Agent(algorithm="bc", **TINY)
    bc.fit_initial(obs, act)
    assert bc.decide_robot(obs[0])[:2] == (False, "ok")
    assert bc.retrain(obs, act) == {}  # frozen after the offline fit
    assert bc.version == 1


def test_progress_callback_and_retrain() -> None:
    a = _thrifty()
    calls: list[tuple[str, int, int]] = []
    obs, act = _data()
    reports = a.retrain(
        obs,
        act,
        _transitions(obs, act),
        lambda s, d, t: calls.append((s, d, t)),
        policy_steps=120,
        q_steps=250,
    )
    assert set(reports) == {"policy", "q"}
    for stage, total in (("policy", 120), ("q", 250)):
        mine = [c for c in calls if c[0] == stage]
        assert mine[-1] == (stage, total, total)
        done = [c[1] for c in mine]
        assert done == sorted(done) and len(done) >= 2
    assert a.version == 5  # initial (split + refit on all) + q + policy + q


def test_clone_and_pickle_are_independent_exact_copies() -> None:
    a = _thrifty()
    obs, _ = _data(16, seed=3)
    for b in (a.clone(), pickle.loads(pickle.dumps(a)), copy.deepcopy(a)):
        e1, e2 = a.evaluate(obs), b.evaluate(obs)
        for x, y in zip(e1, e2):
            np.testing.assert_array_equal(x, y)
        assert b.thresholds == a.thresholds and b.version == a.version
        b.set_thresholds(delta_h=123.0)
        b.decide_robot(obs[0])
        assert a.thresholds.delta_h != 123.0 and a.tuner.n_novelty == 0
    # the copy continues the same random stream: the same fit gives the same weights
    c = a.clone()
    o, ac = _data(100, seed=4)
    a.fit_policy(o, ac, steps=20)
    c.fit_policy(o, ac, steps=20)
    np.testing.assert_array_equal(a.evaluate(obs).action, c.evaluate(obs).action)
    with pytest.raises(LearningError, match="not a serialized agent"):
        Agent.from_bytes(b"garbage")


def test_lazydagger_noise_hits_every_action_dim_on_the_fleet_path() -> None:
    # the one noise path: the fleet (used by the experiment runner and the app) perturbs the
    # EXECUTED supervisor action on all 5 dims, gripper included (the authors'); the label stays clean
    from fakes import NeverAsk

    from thrifty_core.control import Control
    from thrifty_core.events import Emitter, FakeClock, ListSink
    from thrifty_core.fleet import Fleet
    from thrifty_core.learning import get_algorithm

    std = get_algorithm("lazydagger").supervisor_noise_std
    assert std == pytest.approx(np.sqrt(0.02)) and get_algorithm("thrifty").supervisor_noise_std == 0
    fleet = Fleet(
        1, NeverAsk(), Emitter(ListSink(), FakeClock()), human_noise_std=std, rng=np.random.default_rng(0)
    )
    a_h = np.array([0.0, 0.5, 1.0, -0.45, 1.0])
    steps = [fleet._step_cmd(fleet.robots[0], a_h, Control.HUMAN) for _ in range(4000)]
    noisy = np.array([st.action for st in steps])
    assert all(np.array_equal(st.label, a_h) for st in steps)
    assert np.all(np.abs(noisy) <= 1.0)
    assert noisy[:, 0].std() == pytest.approx(np.sqrt(0.02), rel=0.05)  # variance 0.02 per dim
    assert noisy[:, 1].mean() == pytest.approx(0.5, abs=0.01)
    assert noisy[:, 3].std() == pytest.approx(np.sqrt(0.02), rel=0.05)
    # the gripper dim is perturbed too (the old path left it exact), then clipped at the box
    assert np.mean(noisy[:, 4] < 1.0) > 0.4 and np.mean(noisy[:, 4] == 1.0) > 0.4
    assert np.all(noisy[:, 2] <= 1.0) and np.mean(noisy[:, 2] == 1.0) > 0.4
    assert not hasattr(Agent, "executed_supervisor_action")  # no second, unused path


def test_model_swap() -> None:
    obs, act = _data()
    # swap: trained networks, live thresholds/tuner
    live = _thrifty()
    trained = live.clone()
    trained.fit_policy(obs, act, steps=30)
    live.set_thresholds(delta_h=0.5)
    live.decide_robot(obs[0])
    new = live.with_models_from(trained)
    np.testing.assert_array_equal(new.evaluate(obs).action, trained.evaluate(obs).action)
    assert new.thresholds.delta_h == 0.5 and new.tuner.n_novelty == 1 and new.version == trained.version
    with pytest.raises(LearningError, match="same configuration"):
        live.with_models_from(Agent(algorithm="thrifty-no-risk", **TINY))


def test_config_errors() -> None:
    with pytest.raises(UnknownNameError, match="valid: thrifty"):
        Agent(algorithm="dagger")
    with pytest.raises(LearningError, match="unknown AgentConfig field"):
        AgentConfig.from_dict({"algorithm": "thrifty", "alpha": 0.1})
    with pytest.raises(LearningError, match="alpha_h"):
        Agent(alpha_h=1.5)
    with pytest.raises(LearningError, match="unknown AgentConfig field"):
        Agent(algorthm="thrifty")
    with pytest.raises(LearningError, match="torch_threads"):
        Agent(torch_threads=0)
    cfg = AgentConfig(**TINY)
    assert AgentConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(LearningError, match="hold out"):
        Agent(algorithm="thrifty", **TINY).fit_initial(*_data(1), holdout_fraction=0.1)
