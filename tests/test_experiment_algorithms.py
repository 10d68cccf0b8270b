"""Algorithm 1 for all seven algorithms on the fake line task (issue 13): the real Experiment,
agent, gates, fleet and tuner; only the simulator and the scripted supervisor are stand-ins.

Per algorithm: the reasons its gate gives (steps/iter_K.csv), thresholds re-tuned at episode
ends only (Thrifty family) or fixed, D_r = robot-mode labels + the Q rollouts (risk
algorithms) or robot-mode labels only, BC's 1.5x demos and frozen policy, and the
execution-time phase (learning off: D_h unchanged, thresholds frozen).
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from fakes import FakeTask

import thrifty_core.experiment as experiment_mod
import thrifty_core.supervisors as supervisors_mod
from thrifty_core.demos import DemoStats, run_supervisor_episode
from thrifty_core.experiment import Experiment, ExperimentConfig
from thrifty_core.learning import order_statistic
from thrifty_core.learning.checkpoint import load_agent

HORIZON = 16
ALGOS = ["thrifty", "thrifty-no-novelty", "thrifty-no-risk", "safedagger", "lazydagger", "hgdagger", "bc"]
# reasons a gate may give in robot mode / human mode (thrifty_core/learning/gating.py)
ROBOT_REASONS = {
    "thrifty": {"ok", "novelty", "risk"},
    "thrifty-no-novelty": {"ok", "risk"},
    "thrifty-no-risk": {"ok", "novelty"},
    "safedagger": {"ok", "unsafe"},
    "lazydagger": {"ok", "unsafe"},
    "hgdagger": {"ok"},  # the simulated human takes over through the fleet, not the gate
    "bc": {"ok"},
}
HUMAN_REASONS = {
    "thrifty": {"hold", "cede"},
    "thrifty-no-novelty": {"hold", "cede"},
    "thrifty-no-risk": {"hold", "cede"},
    "safedagger": {"hold", "safe"},
    "lazydagger": {"hold", "cede"},
}
# the asking reason each robot-gated algorithm must actually use in this run
MUST_ASK = {
    "thrifty": {"novelty", "risk"},
    "thrifty-no-novelty": {"risk"},
    "thrifty-no-risk": {"novelty"},
    "safedagger": {"unsafe"},
    "lazydagger": {"unsafe"},
}
TUNED = ("delta_h", "beta_h", "beta_r")


class LineSupervisor:
    """Moves right (success at x >= 1 after 13 steps); for 0.3 <= x < 0.6 it also moves along y,
    +1 or -1 by the parity of t: a region no policy of the mean can fit (discrepancy 1 there),
    so every gate has disagreements to act on, and the classifier a learnable unsafe region."""

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        x, t = float(obs[0]), int(round(obs[1]))
        dy = (1.0 if t % 2 else -1.0) if 0.3 <= x < 0.6 else 0.0
        return np.array([0.8, dy, 0.0, 0.0, -1.0])


@pytest.fixture(autouse=True)
def _fake_world(monkeypatch):
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    demo_calls: list[int] = []

    def fake_collect(task_name, episodes, *, mode, seed, task_options, progress=None, **_):
        demo_calls.append(episodes)
        task, sup = FakeTask(HORIZON), LineSupervisor()
        eps = [run_supervisor_episode(task, sup, seed + i) for i in range(episodes)]
        return eps, DemoStats(episodes, episodes, sum(len(e) for e in eps)), task

    monkeypatch.setattr(experiment_mod, "make_task", lambda name, **opts: FakeTask(HORIZON))
    monkeypatch.setattr(experiment_mod, "collect_demos", fake_collect)
    monkeypatch.setattr(supervisors_mod, "make_supervisor", lambda spec, mode="keys": LineSupervisor())
    yield demo_calls
    torch.set_num_threads(old)


def _steps(path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("algo", ALGOS)
def test_every_algorithm_runs_algorithm_1(algo, tmp_path, monkeypatch, _fake_world):
    q_lengths: list[int] = []
    real_rollouts = Experiment._rollouts

    def counting_rollouts(self, n, seed0, stage, **kw):
        trans, succ = real_rollouts(self, n, seed0, stage, **kw)
        if stage == "rollouts for Q":
            q_lengths.append(len(trans["obs"]) if trans else 0)
        return trans, succ

    monkeypatch.setattr(Experiment, "_rollouts", counting_rollouts)  # passes through, counts rows
    cfg = ExperimentConfig(
        algo=algo,
        online_steps=200,
        iteration_steps=100,
        demos=4,
        eval_episodes=3,
        exec_episodes=3,
        q_rollouts=2,
        alpha_h=0.2,
        # the classifier shares this budget and needs a few hundred steps to find the region
        policy_steps=250 if algo in ("safedagger", "lazydagger") else 40,
        q_steps=40,
    )
    out = tmp_path / "run"
    s = Experiment(cfg, out, log=lambda m: None).run()
    assert s["phase"] == "complete" and s["auto_episodes"] == 3
    with np.load(out / "data" / "D_h.npz") as z:
        n_dh = len(z["obs"])
    with np.load(out / "data" / "D_r.npz") as z:
        n_dr = len(z["obs"]) if "obs" in z.files else 0
    state = json.loads((out / "state.json").read_text())

    if algo == "bc":
        # 1.5x the demos (peg), trained once, frozen: no online phase, no execution phase
        assert _fake_world == [6] and s["t_acts_h_offline"] == n_dh == sum(1 for _ in range(n_dh))
        assert s["iterations"] == 0 and s["episodes"] == 0 and s["online_steps"] == 0
        assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["iter_0"]
        assert not (out / "steps").exists() and n_dr == 0 and q_lengths == []
        assert s["exec_episodes"] is None and s["exec_t_ints"] is None
        agent = load_agent(out / "checkpoints" / "iter_0")
        assert agent.version == 1  # one fit: no refit (no hold-out), no retraining
        return

    assert _fake_world == [4]
    assert s["iterations"] == 2 and s["online_steps"] >= 200
    # every human label is in D_h; every robot-mode step (and, for risk, every Q rollout step) in D_r
    assert n_dh == s["t_acts_h"]
    spec = load_agent(out / "checkpoints" / "iter_2").spec
    if spec.uses_risk:
        assert len(q_lengths) == 3 and all(n >= 2 for n in q_lengths)  # setup + after each iteration
        assert n_dr == state["robot_mode_steps"] + sum(q_lengths)
    else:
        assert q_lengths == [] and n_dr == state["robot_mode_steps"]

    rows = _steps(out / "steps" / "iter_1.csv") + _steps(out / "steps" / "iter_2.csv")
    robot = {r["reason"] for r in rows if r["mode"] == "robot"}
    human = {r["reason"] for r in rows if r["mode"] == "human"}
    assert robot <= ROBOT_REASONS[algo], robot
    if algo == "hgdagger":
        assert human == set() and s["t_ints"] > 0  # the simulated human took over (fleet events)
    else:
        assert human <= HUMAN_REASONS[algo], human
        assert robot & MUST_ASK[algo], (robot, state["classifier_fits"])  # asked for its own reason
        assert s["t_ints"] == sum(int(r["ask_or_cede"]) for r in rows if r["mode"] == "robot")

    # thresholds: re-tuned at every episode end from this iteration's robot-mode states
    # (delta_h = q(novelty, 1 - alpha_h), beta_h = q(risk, 1 - alpha_h), beta_r = median risk,
    # once > 25 samples), never within an episode (Thrifty family); fixed otherwise
    retunes = 0
    for it in (1, 2):
        it_rows = _steps(out / "steps" / f"iter_{it}.csv")
        nov: list[float] = []
        risk: list[float] = []
        prev = None
        for r in it_rows:
            th = {k: r[k] for k in TUNED}  # as logged (strings; "nan" where unused)
            if prev is not None and r["episode"] == prev[0]:
                assert th == prev[1]  # constant within an episode
            elif prev is not None:  # a new episode of this iteration
                want: dict[str, float] = {}
                if spec.tunes_thresholds and len(nov) > 25:
                    want["delta_h"] = order_statistic(np.array(nov), 1 - cfg.alpha_h)
                if spec.tunes_thresholds and len(risk) > 25:
                    want["beta_h"] = order_statistic(np.array(risk), 1 - cfg.alpha_h)
                    want["beta_r"] = float(np.median(risk))
                for k in TUNED:
                    if k in want:  # re-tuned from the logged (6-digit) samples
                        assert float(th[k]) == pytest.approx(want[k], abs=2e-6), (it, r["episode"], k)
                    else:
                        assert th[k] == prev[1][k], (it, r["episode"], k)
                retunes += th != prev[1]
            if r["mode"] == "robot":
                nov += [float(r["novelty"])] if r["novelty"] else []
                risk += [float(r["risk"])] if r["risk"] else []
            prev = (r["episode"], th)
    assert (retunes > 0) == spec.tunes_thresholds, retunes

    # classifier: the labelled-unsafe share of D_h, measured at every fit
    fits = state["classifier_fits"]
    if spec.uses_classifier:
        assert [f["iteration"] for f in fits] == [0, 1, 2]
        assert fits[0]["rows"] == s["t_acts_h_offline"] and fits[-1]["rows"] == n_dh
        assert all(f["unsafe_fraction"] == pytest.approx(f["unsafe"] / f["rows"]) for f in fits)
        assert s["unsafe_fraction_initial"] == fits[0]["unsafe_fraction"] > 0
    else:
        assert fits == [] and s["unsafe_fraction_initial"] is None

    # execution time: the final gate with the supervisor answering, learning off
    ex = state["exec_episodes"]
    assert s["exec_episodes"] == len(ex) == 3 and [e["seed"] for e in ex] == [0, 1, 2]
    assert s["exec_t_acts_h"] == sum(e["human_actions"] for e in ex)
    assert s["exec_t_acts_r"] == sum(e["robot_actions"] for e in ex)
    assert s["exec_t_ints"] == sum(e["interventions"] for e in ex)
    assert s["exec_success"] == sum(e["success"] for e in ex)
    assert all(e["steps"] == e["human_actions"] + e["robot_actions"] for e in ex)
    exec_rows = _steps(out / "steps" / "exec.csv")
    assert len({tuple(r[k] for k in TUNED) for r in exec_rows}) == 1  # thresholds frozen
    with np.load(out / "data" / "D_h.npz") as z:
        assert len(z["obs"]) == n_dh  # no execution label joined D_h
    with open(out / "episodes.csv") as f:
        stages = [r["stage"] for r in csv.DictReader(f)]
    assert stages == ["train"] * s["episodes"] + ["exec"] * 3


@pytest.mark.parametrize("schedule", ["fixed", "growing"])
def test_refit_schedule_sets_the_gradient_steps_of_each_refit(schedule, tmp_path, monkeypatch):
    """growing: 500 x (5 + k) after iteration k as the authors' code (here with a 20-step base:
    24, 28), for the policy and the classifier; fixed: the initial fit's count every time."""
    from thrifty_core.learning.agent import Agent

    fits: list[tuple[str, int]] = []
    real_policy, real_classifier = Agent.fit_policy, Agent.fit_classifier

    def policy(self, *a, **kw):
        rep = real_policy(self, *a, **kw)
        fits.append(("policy", rep.steps))
        return rep

    def classifier(self, *a, **kw):
        rep = real_classifier(self, *a, **kw)
        fits.append(("classifier", rep.steps))
        return rep

    monkeypatch.setattr(Agent, "fit_policy", policy)
    monkeypatch.setattr(Agent, "fit_classifier", classifier)
    cfg = ExperimentConfig(
        algo="lazydagger",
        online_steps=64,
        iteration_steps=32,
        demos=4,
        eval_episodes=1,
        exec_episodes=0,
        policy_steps=20,
        refit_schedule=schedule,
    )
    s = Experiment(cfg, tmp_path / "run", log=lambda m: None).run()
    assert s["iterations"] == 2
    # fit_initial: classifier on the split, policy refit on all of D_h (20 each); then per iteration
    online = fits[-4:]
    want = [20, 20] if schedule == "fixed" else [24, 28]
    assert [n for kind, n in online if kind == "policy"] == want
    assert [n for kind, n in online if kind == "classifier"] == want
    assert all(n == 20 for _, n in fits[:-4])


def test_an_unknown_refit_schedule_is_refused():
    from thrifty_core.errors import ThriftyError
    from thrifty_core.experiment import refit_steps

    with pytest.raises(ThriftyError, match="fixed or growing"):
        ExperimentConfig(algo="thrifty", refit_schedule="doubling").validate()
    growing = ExperimentConfig(algo="thrifty", refit_schedule="growing")
    assert [refit_steps(growing, k, 2_500) for k in range(1, 6)] == [3_000, 3_500, 4_000, 4_500, 5_000]
    assert refit_steps(ExperimentConfig(algo="thrifty"), 3, 2_500) is None  # fixed: the model's own
