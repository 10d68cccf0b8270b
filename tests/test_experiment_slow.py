"""A reduced ThriftyDAgger run (2,000 online steps) end to end. Slow: run with -m slow
(.ci/run does)."""

from __future__ import annotations

import pytest

from thrifty_core.experiment import Experiment, ExperimentConfig

pytestmark = pytest.mark.slow


def test_reduced_thriftydagger_run(tmp_path):
    cfg = ExperimentConfig(
        algo="thrifty", online_steps=2000, iteration_steps=1000, demos=10, eval_episodes=10, q_rollouts=2
    )
    s = Experiment(cfg, tmp_path / "run", log=lambda m: None).run()
    assert s["phase"] == "complete" and s["iterations"] == 2
    assert 2000 <= s["online_steps"] < 2000 + 175  # ends at the first episode boundary after the budget
    assert s["train_episodes"] >= 10 and s["t_acts_h_offline"] > 500
    assert s["t_ints"] >= 1 and 0 < s["switch_rate"] < 1
    assert s["auto_episodes"] == 10 and 0 <= s["auto_success"] <= 10
    assert s["t_acts_h"] + s["t_acts_r"] == s["t_acts_h_offline"] + s["online_steps"]
