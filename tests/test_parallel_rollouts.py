"""Autonomous rollouts in worker processes with batched policy calls = the serial path."""

from __future__ import annotations

import numpy as np
import pytest

from thrifty_core.errors import ThriftyError
from thrifty_core.parallel_rollouts import parallel_rollouts
from thrifty_core.rollouts import TRANSITION_KEYS, autonomous_rollouts
from thrifty_core.tasks import make_task


def toward_nut(obs: np.ndarray) -> np.ndarray:
    """A row-wise policy, (D,) or (B, D): move toward the nut (its position in the gripper frame)."""
    rel = obs[..., 7:10]
    yaw = np.zeros(rel.shape[:-1] + (1,))
    grip = -np.ones(rel.shape[:-1] + (1,))
    return np.concatenate([np.tanh(8 * rel), yaw, grip], axis=-1)


def test_parallel_rollouts_give_the_serial_episodes_in_seed_order():
    opts = {"horizon": 6}
    seeds = [11, 5, 23]  # three episodes on two workers: one worker runs two
    task = make_task("peg", **opts)
    try:
        serial, s_succ, s_len = autonomous_rollouts(task, toward_nut, seeds)
    finally:
        task.close()
    done = []
    par, p_succ, p_len = parallel_rollouts("peg", opts, toward_nut, seeds, workers=2, progress=done.append)
    assert (p_succ, p_len) == (s_succ, s_len) and s_len == [6, 6, 6]
    for k in TRANSITION_KEYS:
        assert np.array_equal(par[k], serial[k]), k
    assert np.abs(np.diff(serial["obs"][:6, :3], axis=0)).max() > 0  # the episodes differ from a no-op
    assert not np.array_equal(serial["obs"][0], serial["obs"][6])  # seeds give different starts
    assert done == [1, 2, 3]


def test_bad_worker_counts_and_no_seeds():
    with pytest.raises(ThriftyError, match="rollout workers must be >= 1"):
        parallel_rollouts("peg", {}, toward_nut, [1], workers=0)
    assert parallel_rollouts("peg", {}, toward_nut, [], workers=2) == ({}, 0, [])


@pytest.mark.slow
def test_an_experiment_with_rollout_workers_matches_the_serial_run(tmp_path):
    """ThriftyDAgger's initial Q rollouts (D_r) and a tiny BC evaluation, in 2 worker processes
    (batched ensemble calls) and in-process: the same seeds, the same outcomes."""
    from thrifty_core.demos import write_demos
    from thrifty_core.experiment import Experiment, ExperimentConfig

    demos = tmp_path / "demos.hdf5"
    write_demos(demos, "peg", 3, mode="continuous")
    d_r, summaries = {}, {}
    for workers in (1, 2):
        cfg = ExperimentConfig(
            algo="thrifty",
            demos=2,
            q_rollouts=3,
            policy_steps=5,
            q_steps=5,
            demos_file=str(demos),
            horizon=10,
            rollout_workers=workers,
        )
        run = Experiment(cfg, tmp_path / f"thrifty{workers}", log=lambda m: None)
        run._check_out()
        run.task = make_task("peg", **run._task_options())
        try:
            run._setup(run._demos())  # Algorithm 1 lines 1-5: BC, then Q rollouts into D_r
        finally:
            run.task.close()
        d_r[workers] = run.dr
        cfg = ExperimentConfig(
            algo="bc",
            demos=2,
            eval_episodes=3,
            policy_steps=5,
            demos_file=str(demos),
            horizon=10,
            rollout_workers=workers,
        )
        summaries[workers] = Experiment(cfg, tmp_path / f"bc{workers}", log=lambda m: None).run()
    assert len(d_r[1]["obs"]) == len(d_r[2]["obs"]) == 30
    assert np.array_equal(d_r[1]["done"], d_r[2]["done"]) and np.array_equal(d_r[1]["goal"], d_r[2]["goal"])
    starts = [0, 10, 20]  # the same seeds: the same first observation of every episode
    assert np.array_equal(d_r[1]["obs"][starts], d_r[2]["obs"][starts])
    # (later states may differ: a batched ensemble call differs from a single one in the last
    # bits, ~1e-8, which contact dynamics amplify; the outcomes are the same)
    assert summaries[2]["auto_episodes"] == summaries[1]["auto_episodes"] == 3
    assert summaries[2]["auto_success"] == summaries[1]["auto_success"]
