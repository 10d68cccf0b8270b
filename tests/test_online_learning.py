"""Online learning: new human labels trigger a background retrain whose agent is swapped in."""

from __future__ import annotations

import time

import numpy as np

from app.live import OnlineLearner
from thrifty_core.control import Control
from thrifty_core.fleet import Label
from thrifty_core.learning.agent import Agent, AgentConfig


def label(rng, mode):
    return Label(0, rng.normal(size=51), np.tanh(rng.normal(size=5)), rng.normal(size=51), mode, False, False)


def test_retrain_in_a_background_process_after_enough_new_labels():
    rng = np.random.default_rng(0)
    base_obs, base_act = rng.normal(size=(200, 51)), np.tanh(rng.normal(size=(200, 5)))
    agent = Agent(AgentConfig(algorithm="thrifty", seed=0))
    agent.fit_policy(base_obs, base_act, steps=20)
    learner = OnlineLearner(base_obs, base_act, min_new_labels=5, policy_steps=20)
    try:
        for _ in range(10):
            learner.add(label(rng, Control.ROBOT))  # robot actions are not labels
        assert learner.new_labels == 0 and not learner.maybe_start(agent)
        for _ in range(5):
            learner.add(label(rng, Control.HUMAN))
        assert learner.new_labels == 5
        assert learner.maybe_start(agent)
        assert learner.busy and not learner.maybe_start(agent)  # one retrain at a time
        t0 = time.monotonic()
        new = None
        while new is None and time.monotonic() - t0 < 120:
            new = learner.poll()
            time.sleep(0.2)
        assert new is not None, learner.errors
        assert new is not agent and new.version > agent.version
        probe = rng.normal(size=51)
        assert not np.allclose(new.evaluate(probe).action, agent.evaluate(probe).action)  # new networks
        assert learner.new_labels == 0 and learner.poll() is None
    finally:
        learner.close()
