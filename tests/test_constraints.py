"""Constraint violations (thrifty_core/tasks/constraints.py) on real robosuite observations."""

from __future__ import annotations

import numpy as np
import pytest

from thrifty_core.tasks import make_task
from thrifty_core.tasks.constraints import CONSTRAINTS


@pytest.fixture(scope="module")
def peg():
    t = make_task("peg")
    yield t
    t.close()


def test_a_fresh_episode_violates_nothing(peg):
    for seed in range(3):
        obs = peg.reset(seed=seed)
        assert CONSTRAINTS["peg"].violation(obs, peg.spec.obs_slices()) is None


def test_a_nut_on_the_floor_is_off_the_table(peg):
    peg.reset(seed=0)
    peg.place_nut([0.0, 0.0, 0.3])
    obs, *_ = peg.step(np.zeros(5))
    assert CONSTRAINTS["peg"].violation(obs, peg.spec.obs_slices()) == "object_off_table"
    peg.reset(seed=0)
    peg.place_nut([0.0, 0.55, 0.83])  # beyond the table's edge (0.4 m), at table height
    obs, *_ = peg.step(np.zeros(5))
    nut = obs[peg.spec.obs_slices()["RoundNut_pos"]]
    assert abs(nut[1]) > 0.4
    assert CONSTRAINTS["peg"].violation(obs, peg.spec.obs_slices()) == "object_off_table"


@pytest.mark.parametrize("axis,value", [(0, 0.6), (1, -0.6), (2, 1.5), (2, 0.7)])
def test_an_end_effector_outside_the_box_is_out_of_workspace(peg, axis, value):
    obs = peg.reset(seed=1).copy()
    sl = peg.spec.obs_slices()
    obs[sl["robot0_eef_pos"].start + axis] = value
    assert CONSTRAINTS["peg"].violation(obs, sl) == "out_of_workspace"


def test_stack_checks_both_cubes():
    t = make_task("stack")
    try:
        obs = t.reset(seed=0).copy()
        sl = t.spec.obs_slices()
        assert CONSTRAINTS["stack"].violation(obs, sl) is None
        obs[sl["cubeB_pos"].start + 2] = 0.5
        assert CONSTRAINTS["stack"].violation(obs, sl) == "object_off_table"
    finally:
        t.close()
