"""A reduced ThriftyDAgger run (2,000 online steps) end to end. Slow: run with -m slow
(.ci/run does)."""

from __future__ import annotations

import json

import pytest

from thrifty_core.experiment import Experiment, ExperimentConfig
from thrifty_core.learning.checkpoint import load_agent
from thrifty_core.parallel_rollouts import parallel_rollouts

pytestmark = pytest.mark.slow


def test_reduced_thriftydagger_run(tmp_path):
    # evaluation in 2 simulator processes; 6 evaluation and 6 execution-time episodes keep CI's
    # slow suite short
    cfg = ExperimentConfig(
        algo="thrifty",
        online_steps=2000,
        iteration_steps=1000,
        demos=10,
        eval_episodes=6,
        q_rollouts=2,
        exec_episodes=6,
        rollout_workers=2,
    )
    s = Experiment(cfg, tmp_path / "run", log=lambda m: None).run()
    assert s["phase"] == "complete" and s["iterations"] == 2
    assert 2000 <= s["online_steps"] < 2000 + 175  # ends at the first episode boundary after the budget
    assert s["train_episodes"] >= 10 and s["t_acts_h_offline"] > 500
    assert s["t_ints"] >= 1 and 0 < s["switch_rate"] < 1
    assert s["t_acts_h"] + s["t_acts_r"] == s["t_acts_h_offline"] + s["online_steps"]
    # Auto Succ. is the final policy's: the saved checkpoint, run alone on seeds 0..5 in 2
    # workers again (batched calls as in the run: a batch may differ from single calls in the
    # last bits), gives the count
    agent = load_agent(tmp_path / "run" / "checkpoints" / "iter_2")
    _, successes, _ = parallel_rollouts(
        "peg", {"physics": "lite"}, lambda o: agent.evaluate(o).action, range(6), workers=2
    )
    assert s["auto_episodes"] == 6 and s["auto_success"] == successes
    outcomes = json.loads((tmp_path / "run" / "state.json").read_text())["eval_outcomes"]
    assert [o["seed"] for o in outcomes] == list(range(6))  # seed order from the 2 workers too
    assert sum(o["success"] for o in outcomes) == successes
    # execution time: 6 episodes with the gate and the supervisor, on the same scenes
    assert s["exec_episodes"] == 6 and s["exec_t_acts_h"] + s["exec_t_acts_r"] >= 6
    assert 0 <= s["exec_t_ints"] <= s["exec_t_acts_h"]
