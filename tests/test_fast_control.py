"""The fast controller path (thrifty_core/tasks/fast_control.py) is robosuite's simulation bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from thrifty_core.tasks import make_task
from thrifty_core.tasks.fast_control import FastControl, install_fast_control


def _actions(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Random motion with the gripper toggled now and then (both gripper ramps are exercised)."""
    grip = 1.0
    out = []
    for i in range(n):
        if i % 4 == 3:
            grip = -grip
        out.append(np.r_[rng.uniform(-1, 1, 4), grip])
    return out


@pytest.mark.parametrize("task_name", ["peg", "stack"])
def test_fast_control_gives_robosuites_simulation_bit_for_bit(task_name):
    stock = make_task(task_name, fast_control=False)
    fast = make_task(task_name)
    try:
        assert (stock.fast_control, fast.fast_control) == (False, True)
        assert isinstance(fast.env.robots[0].control, FastControl)
        assert not isinstance(stock.env.robots[0].control, FastControl)
        rng = np.random.default_rng(11)
        moved = 0.0
        for episode in range(2):  # robosuite re-creates its controllers on reset
            assert np.array_equal(stock.reset(seed=episode), fast.reset(seed=episode))
            assert np.array_equal(stock.get_state(), fast.get_state())
            start = stock.observation_dict()["robot0_eef_pos"].copy()
            for action in _actions(rng, 12):
                a, b = stock.step(action), fast.step(action)
                assert np.array_equal(a[0], b[0]) and a[1:3] == b[1:3]
                # qpos, qvel, the gripper ramp and MuJoCo's warm start: every number equal
                assert np.array_equal(stock.get_state(), fast.get_state())
                assert np.array_equal(stock.data.ctrl, fast.data.ctrl)
            moved = max(moved, float(np.linalg.norm(stock.observation_dict()["robot0_eef_pos"] - start)))
        control = fast.env.robots[0].control
        # 1 + settle steps control steps per env step (+ reset settling), 25 substeps each: all
        # but the policy substep of each control step took the fast path.
        assert control.stock_calls == fast.control_steps
        assert control.fast_calls == 24 * fast.control_steps
        assert stock.control_steps == fast.control_steps
        arm = stock.env.robots[0].composite_controller.part_controllers["right"]
        arm_fast = fast.env.robots[0].composite_controller.part_controllers["right"]
        # the controller's own state is left as robosuite leaves it (the next policy step reads it)
        for name in ("ref_pos", "ref_ori_mat", "ref_pos_vel", "J_full", "mass_matrix", "torques"):
            assert np.array_equal(getattr(arm, name), getattr(arm_fast, name)), name
        assert moved > 0.02  # the arm went somewhere (metres)
    finally:
        stock.close()
        fast.close()


def test_fast_control_after_set_state_matches_robosuite():
    """Replay restores an earlier state and steps on: the two paths still agree, state and
    observation. (Both tasks get the same history: robosuite caches one float32 observable
    across set_state, so two tasks with different histories differ by 6e-8 on the first step
    after a restore, fast path or not.)"""
    stock = make_task("peg", fast_control=False)
    fast = make_task("peg")
    try:
        actions = _actions(np.random.default_rng(5), 12)
        saved = {}
        for name, task in (("stock", stock), ("fast", fast)):
            task.reset(seed=2)
            for i, action in enumerate(actions[:6]):
                task.step(action)
                if i == 2:
                    saved[name] = task.get_state()
        assert np.array_equal(saved["stock"], saved["fast"])
        for task in (stock, fast):
            task.set_state(saved["stock"], t=3)
        for action in actions[6:]:
            assert np.array_equal(stock.step(action)[0], fast.step(action)[0])
            assert np.array_equal(stock.get_state(), fast.get_state())
    finally:
        stock.close()
        fast.close()


def test_classic_physics_keeps_robosuites_controller_and_says_why():
    task = make_task("peg", physics="classic")
    try:
        assert task.fast_control is False
        assert "classic physics" in task.fast_control_reason
        assert not isinstance(task.env.robots[0].control, FastControl)
        # and installing by hand is refused the same way, changing nothing
        assert install_fast_control(task.env) == (False, task.fast_control_reason)
        assert not isinstance(task.env.robots[0].control, FastControl)
    finally:
        task.close()


def test_an_unsupported_controller_setting_keeps_robosuites_path():
    task = make_task("peg", fast_control=False)
    try:
        arm = task.env.robots[0].composite_controller.part_controllers["right"]
        arm.input_ref_frame = "world"
        installed, reason = install_fast_control(task.env)
        assert installed is False and "input_ref_frame" in reason
        assert not isinstance(task.env.robots[0].control, FastControl)
    finally:
        task.close()


def test_after_a_hard_reset_robosuites_own_control_runs_for_the_new_robots():
    """Our tasks never hard-reset (hard_reset=False); if someone does, the new sim and robots
    must not be driven with the old ones' constants."""
    stock = make_task("peg", fast_control=False)
    fast = make_task("peg")
    try:
        old_control = fast.env.robots[0].control
        for task in (stock, fast):
            task.env.hard_reset = True
            task.reset(seed=4)
        assert fast.env.robots[0].control is not old_control  # new robots, robosuite's control
        for action in _actions(np.random.default_rng(2), 6):
            assert np.array_equal(stock.step(action)[0], fast.step(action)[0])
            assert np.array_equal(stock.get_state(), fast.get_state())
        assert old_control.fast_calls == 0  # nothing ran on the old sim
    finally:
        stock.close()
        fast.close()
