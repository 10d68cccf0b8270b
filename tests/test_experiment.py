"""Algorithm 1 headless: metrics from episodes, a tiny real run, and resuming an interrupted run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from thrifty_core.errors import ThriftyError
from thrifty_core.experiment import Experiment, ExperimentConfig, RunState, summarize
from thrifty_core.tables import aggregate, csv_text, markdown, wilson


def ep(success, human, robot, ints):
    return {
        "iteration": 1,
        "episode": 0,
        "seed": 0,
        "success": success,
        "steps": human + robot,
        "human_actions": human,
        "robot_actions": robot,
        "interventions": ints,
    }


def test_summary_is_computed_as_in_the_appendix_tables():
    st = RunState(
        iteration=5,
        env_steps=10_000,
        offline_human_actions=2687,
        auto_success=52,
        auto_episodes=100,
        robot_mode_steps=6000,
        phase="complete",
        episodes=[ep(True, 30, 40, 1), ep(True, 50, 20, 3), ep(False, 10, 165, 2)],
    )
    s = summarize(ExperimentConfig(algo="thrifty"), st)
    # per successful trajectory, mean and population std
    assert s["ints_mean"] == 2.0 and s["ints_std"] == 1.0
    assert s["acts_h_mean"] == 40.0 and s["acts_h_std"] == 10.0
    assert s["acts_r_mean"] == 30.0
    # totals over all trajectories; T Acts (H) includes the offline demos
    assert s["t_ints"] == 6 and s["t_acts_h"] == 2687 + 90 and s["t_acts_r"] == 225
    assert (s["train_success"], s["train_episodes"]) == (2, 3)
    assert s["switch_rate"] == pytest.approx(6 / 6000)
    rows = aggregate([s, dict(s, seed=1, auto_success=48)])
    assert rows[0]["seeds"] == 2 and rows[0]["auto_success"] == 100 and rows[0]["auto_episodes"] == 200
    md = markdown(rows)
    assert "| Ours: ThriftyDAgger | 2.00 ± 1.00 | 40.0 ± 10.0 | 30.0 ±" in md
    # success pooled over seeds with its Wilson interval; totals as mean ± sd over the seeds
    assert "| 100/200 [0.43, 0.57] | 6 ± 0 | 2777 ± 0 | 225 ± 0 | 4/6 [0.30, 0.90] | 0.0010 (0.01) |" in md
    # the budget is shown only beside the algorithms tuned to it
    hg = markdown(aggregate([dict(s, algo="hgdagger")]))
    assert "| 2/3 [0.21, 0.94] | 0.0010 | 1 |" in hg and "(0.01)" not in hg
    assert rows[0]["auto_rate_sd"] == pytest.approx(np.std([0.52, 0.48], ddof=1))
    assert csv_text(rows).splitlines()[0].startswith("algo,task,seeds,ints_mean")
    # no execution phase / classifier in this state: N/A, not zeros
    assert s["exec_t_ints"] is None and s["unsafe_fraction_initial"] is None
    assert "| Ours: ThriftyDAgger | N/A | N/A | N/A | N/A | N/A | N/A | 2 |" in md


def test_wilson_interval_and_spread_over_seeds():
    # Wilson score interval, checked against its closed form at the edges and a textbook value
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1.959964**2 / 10 / (1 + 1.959964**2 / 10), abs=1e-6)
    assert wilson(10, 10)[1] == pytest.approx(1.0) and wilson(10, 10)[0] == pytest.approx(1 - hi, abs=1e-9)
    assert wilson(52, 100) == pytest.approx((0.4231, 0.6153), abs=1e-4)
    assert wilson(3, 0) == (None, None) and wilson(None, 5) == (None, None)
    # one seed: no sd, the cell is the plain total; three seeds: sample sd (ddof 1)
    base = summarize(
        ExperimentConfig(algo="thrifty"),
        RunState(iteration=1, env_steps=10, auto_success=5, auto_episodes=10, robot_mode_steps=10,
                 phase="complete", episodes=[ep(True, 3, 4, 1)]),
    )  # fmt: skip
    one = aggregate([base])[0]
    assert one["t_ints_sd"] is None and one["auto_rate_sd"] is None
    three = aggregate(
        [dict(base, seed=i, t_ints=v, auto_success=a) for i, (v, a) in enumerate([(1, 2), (4, 5), (7, 8)])]
    )
    assert three[0]["t_ints"] == 4 and three[0]["t_ints_sd"] == pytest.approx(3.0)
    assert three[0]["auto_rate_sd"] == pytest.approx(0.3)
    assert (three[0]["auto_ci_lo"], three[0]["auto_ci_hi"]) == wilson(15, 30)
    assert "| 15/30 [" in markdown(three) and "| 4 ± 3 |" in markdown(three)


def test_execution_metrics_and_unsafe_fraction_in_the_summary_and_table():
    st = RunState(
        iteration=5,
        env_steps=10_000,
        offline_human_actions=2687,
        auto_success=40,
        auto_episodes=100,
        robot_mode_steps=6000,
        phase="complete",
        episodes=[ep(True, 30, 40, 1)],
        exec_episodes=[ep(True, 12, 80, 2), ep(False, 0, 175, 0), ep(True, 20, 60, 1)],
        classifier_fits=[
            {"iteration": 0, "rows": 2687, "unsafe": 537, "unsafe_fraction": 537 / 2687},
            {"iteration": 5, "rows": 4000, "unsafe": 200, "unsafe_fraction": 0.05},
        ],
    )
    s = summarize(ExperimentConfig(algo="safedagger"), st)
    # Table 4, execution half: totals over the execution episodes; T Acts (H) is online only
    assert (s["exec_t_ints"], s["exec_t_acts_h"], s["exec_t_acts_r"]) == (3, 32, 315)
    assert (s["exec_success"], s["exec_episodes"]) == (2, 3)
    assert s["exec_switch_rate"] == pytest.approx(3 / 315)
    assert s["unsafe_fraction_initial"] == pytest.approx(0.19985, abs=1e-4)
    assert s["unsafe_fraction_last"] == 0.05
    md = markdown(aggregate([s]))
    assert "| SafeDAgger | 3 | 32 | 315 | 2/3 [0.21, 0.94] | 0.0095 | 0.200 → 0.050 | 1 |" in md
    assert "exec_t_ints" in csv_text(aggregate([s])).splitlines()[0]


def test_bad_configs_are_refused():
    with pytest.raises(ThriftyError, match="unknown algorithm"):
        ExperimentConfig(algo="thrify").validate()
    with pytest.raises(ThriftyError, match="alpha-h"):
        ExperimentConfig(algo="thrifty", alpha_h=2).validate()


def test_a_tiny_run_interrupted_and_resumed(tmp_path, monkeypatch):
    from thrifty_core.demos import write_demos

    demos = tmp_path / "demos.hdf5"
    write_demos(demos, "peg", 2, mode="continuous")
    cfg = ExperimentConfig(
        algo="thrifty",
        online_steps=50,
        iteration_steps=25,
        demos=2,
        eval_episodes=2,
        exec_episodes=2,
        q_rollouts=1,
        policy_steps=20,
        q_steps=20,
        demos_file=str(demos),
        horizon=30,
    )
    out = tmp_path / "run"
    calls = {"n": 0}
    real = Experiment._iteration

    def crash_on_second(self):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("power cut")
        return real(self)

    monkeypatch.setattr(Experiment, "_iteration", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        Experiment(cfg, out, log=lambda m: None).run()
    state = json.loads((out / "state.json").read_text())
    assert state["iteration"] == 1 and state["phase"] == "online"
    first_episodes = len(state["episodes"])
    assert (out / "checkpoints" / "iter_1").is_dir() and (out / "steps" / "iter_1.csv").exists()
    # a different configuration is refused, the same one resumes
    with pytest.raises(ThriftyError, match="different configuration"):
        Experiment(ExperimentConfig(**{**cfg.__dict__, "online_steps": 60}), out).run()
    monkeypatch.setattr(Experiment, "_iteration", real)
    logs = []
    summary = Experiment(cfg, out, log=logs.append).run()
    assert any("resuming" in m for m in logs)
    assert summary["iterations"] == 2 and summary["online_steps"] >= 50
    assert summary["auto_episodes"] == 2 and summary["phase"] == "complete"
    assert summary["exec_episodes"] == 2 and (out / "steps" / "exec.csv").exists()
    state = json.loads((out / "state.json").read_text())
    eps = state["episodes"]
    assert len(eps) > first_episodes
    assert [e["episode"] for e in eps] == list(range(len(eps)))  # no episode counted twice
    assert summary["t_acts_h"] == summary["t_acts_h_offline"] + sum(e["human_actions"] for e in eps)
    steps_log = (out / "steps" / "iter_2.csv").read_text().splitlines()
    assert steps_log[0].startswith("iteration,episode,t,mode") and len(steps_log) > 1
    with np.load(out / "data" / "D_h.npz") as z:
        assert len(z["obs"]) == summary["t_acts_h"]  # every human label is in D_h


def test_a_second_process_on_the_same_run_folder_is_refused(tmp_path):
    cfg = ExperimentConfig(algo="bc", online_steps=50, iteration_steps=25, demos=2, eval_episodes=2)
    out = tmp_path / "run"
    first = Experiment(cfg, out, log=lambda m: None)
    first._check_out()
    first._lock()  # as if the first process were mid-run
    try:
        with pytest.raises(ThriftyError, match="another process is running"):
            Experiment(cfg, out, log=lambda m: None).run()
    finally:
        first._unlock()
    assert sorted(p.name for p in out.iterdir()) == [".lock", "config.json"]  # nothing else written


def test_an_interrupted_evaluation_resumes_at_its_first_unsaved_chunk(tmp_path, monkeypatch):
    """Each evaluation episode runs once over the crash and the resume, and the count adds up."""
    import thrifty_core.experiment as experiment
    from thrifty_core.demos import write_demos

    demos = tmp_path / "demos.hdf5"
    write_demos(demos, "peg", 3, mode="continuous")  # BC gets 1.5x the demos
    cfg = ExperimentConfig(
        algo="bc", demos=2, eval_episodes=5, policy_steps=20, demos_file=str(demos), horizon=20
    )
    monkeypatch.setattr(experiment, "EVAL_CHUNK", 2)
    real = Experiment._rollouts
    seen: list[tuple[int, int, int]] = []  # (first seed, episodes, successes) per eval chunk

    def crash_on_second_chunk(self, n, seed0, stage, **kw):
        if stage == "autonomous eval" and len(seen) == 1:
            raise KeyboardInterrupt("power cut")
        trans, succ = real(self, n, seed0, stage, **kw)
        if stage == "autonomous eval":
            seen.append((seed0, n, succ))
        return trans, succ

    monkeypatch.setattr(Experiment, "_rollouts", crash_on_second_chunk)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        Experiment(cfg, out, log=lambda m: None).run()
    state = json.loads((out / "state.json").read_text())
    assert state["phase"] == "eval" and state["eval_done"] == 2 and state["auto_success"] is None
    seen.append((-1, 0, 0))  # past the crash
    logs: list[str] = []
    progress: list[tuple[str, int, int]] = []
    summary = Experiment(cfg, out, log=logs.append, progress=lambda s, d, n: progress.append((s, d, n))).run()
    assert "evaluation resumes at episode 3 of 5" in logs
    chunks = [c for c in seen if c[0] >= 0]
    assert [(s, n) for s, n, _ in chunks] == [(0, 2), (2, 2), (4, 1)]  # seeds 0..4, each once
    assert summary["auto_episodes"] == 5 and summary["auto_success"] == sum(c[2] for c in chunks)
    evals = [(d, n) for s, d, n in progress if s == "autonomous eval"]
    assert evals[0] == (3, 5) and evals[-1] == (5, 5)  # progress counts on from the saved chunk
    # one outcome per episode in seed order, adding up to the count
    outcomes = json.loads((out / "state.json").read_text())["eval_outcomes"]
    assert [o["seed"] for o in outcomes] == [0, 1, 2, 3, 4]
    assert sum(o["success"] for o in outcomes) == summary["auto_success"]
    assert all(1 <= o["steps"] <= 20 for o in outcomes)
    assert all(o["success"] or o["steps"] == 20 for o in outcomes)  # a failure runs to the horizon


def test_episode_outcomes_split_a_rollout_batch_by_its_lengths():
    from thrifty_core.experiment import episode_outcomes

    goal = np.array([0, 0, 1, 0, 0, 0, 0, 1], dtype=bool)  # episodes of 3, 4 and 1 steps
    outs = episode_outcomes({"goal": goal}, [3, 4, 1], 7)
    assert outs == [
        {"seed": 7, "success": True, "steps": 3},
        {"seed": 8, "success": False, "steps": 4},
        {"seed": 9, "success": True, "steps": 1},
    ]
    assert episode_outcomes({}, [], 0) == []
