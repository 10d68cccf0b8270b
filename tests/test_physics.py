"""Physics modes: robosuite's lite_physics (the default) and classic stepping, recorded in env_args."""

from __future__ import annotations

import numpy as np
import pytest

from thrifty_core.errors import ThriftyError
from thrifty_core.experiment import ExperimentConfig
from thrifty_core.tasks import make_task


def test_lite_is_the_default_classic_is_one_option_away_and_both_give_the_same_trajectory():
    """With MuJoCo's Euler integrator (our tasks' model), mj_step1 + mj_step2 (lite) computes
    what mj_forward + mj_step (classic) does: the observations agree bit for bit."""
    runs = {}
    for physics in ("lite", "classic"):
        task = make_task("peg", physics=physics) if physics == "classic" else make_task("peg")
        try:
            assert task.env.lite_physics is (physics == "lite")
            assert task.spec.env_kwargs["lite_physics"] is (physics == "lite")
            assert task.model.opt.integrator == 0  # mjINT_EULER
            rng = np.random.default_rng(0)
            obs = [task.reset(seed=3)]
            for _ in range(15):
                obs.append(task.step(rng.uniform(-1, 1, 5))[0])
            runs[physics] = np.array(obs)
        finally:
            task.close()
    assert np.abs(np.diff(runs["lite"], axis=0)).max() > 1e-3  # the robot moved
    assert np.array_equal(runs["lite"], runs["classic"])


def test_a_bad_physics_mode_is_refused():
    with pytest.raises(ThriftyError, match="physics must be lite or classic"):
        make_task("peg", physics="fast")
    with pytest.raises(ThriftyError, match="--physics must be lite or classic"):
        ExperimentConfig(algo="bc", physics="fast").validate()


def test_demos_record_the_physics_mode_in_env_args(tmp_path):
    from thrifty_core.datasets import load_dataset
    from thrifty_core.demos import write_demos

    write_demos(tmp_path / "d.hdf5", "peg", 1, mode="continuous", task_options={"physics": "classic"})
    assert load_dataset(tmp_path / "d.hdf5").env_args["lite_physics"] is False
