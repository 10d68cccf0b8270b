"""Scripted supervisors: protocol, geometry facts they rely on, success, key-press output, takeover.

The success tests run real robosuite episodes (about 5 env steps/s here), so they use a few
fixed seeds; the 100-seed rates are in docs/notes/supervisors.md (bench/bench_supervisors.py).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from thrifty_core.errors import ThriftyError, UnknownNameError
from thrifty_core.keys import KEY_MOTIONS, YAW_STEP, KeyboardTeleop
from thrifty_core.supervisors import (
    NUT_HANDLE_OFFSET,
    PEG_TOP_Z,
    PEG_XY,
    STACK_A_HALF,
    STACK_B_HALF,
    STACK_TABLE_Z,
    PegSupervisor,
    StackSupervisor,
    Supervisor,
    SupervisorError,
    default_spec,
    heading,
    make_supervisor,
    quat_xyzw_to_matrix,
    tilt_degrees,
    wrap,
)
from thrifty_core.tasks import make_task


@pytest.fixture(scope="module")
def peg_task():
    task = make_task("peg")
    yield task
    task.close()


@pytest.fixture(scope="module")
def stack_task():
    task = make_task("stack")
    yield task
    task.close()


def run_episode(task, sup, seed, prefix=(), record=False):
    """Reset with ``seed``, execute ``prefix`` actions, then let ``sup`` act until done."""
    obs = task.reset(seed=seed)
    sup.reset()
    done = success = False
    for a in prefix:
        obs, success, done, _ = task.step(a)
        assert not done, "prefix actions must not end the episode"
    steps = []
    info = {"t": task.t}
    while not done:
        gripper_before = 1.0 if sup.gripper_closed(obs) else -1.0
        a = sup.act(obs)
        if record:
            steps.append((obs.copy(), a.copy(), sup.last_key, gripper_before))
        obs, success, done, info = task.step(a)
    return success, info["t"], steps


# --------------------------------------------------------------------------- pure helpers
def test_quaternion_helpers_match_known_rotations():
    # 90 degrees about z, xyzw
    q = np.array([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    m = quat_xyzw_to_matrix(q)
    np.testing.assert_allclose(m @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert heading(q) == pytest.approx(math.pi / 2)
    # 180 about x (gripper pointing down): heading 0, no tilt
    down = np.array([1.0, 0.0, 0.0, 0.0])
    assert heading(down) == pytest.approx(0.0)
    assert tilt_degrees(down) == pytest.approx(0.0, abs=1e-9)
    assert wrap(3.0, math.pi) == pytest.approx(3.0 - math.pi)
    assert wrap(-1.0, math.pi / 2) == pytest.approx(-1.0 + math.pi / 2)
    assert wrap(0.2) == pytest.approx(0.2)


def test_protocol_factory_and_errors(peg_task):
    for name, cls in (("peg", PegSupervisor), ("stack", StackSupervisor)):
        for mode in ("continuous", "keys"):
            sup = make_supervisor(name, mode=mode)
            assert isinstance(sup, cls) and isinstance(sup, Supervisor)
            assert sup.mode == mode
    # spec and task objects work too, and pick up the task's action scale
    assert make_supervisor(peg_task.spec).spec is peg_task.spec
    assert make_supervisor(peg_task).spec is peg_task.spec
    assert make_supervisor(default_spec("peg", action_scale=2.0)).action_scale == 2.0
    assert default_spec("peg").obs_layout == peg_task.spec.obs_layout
    with pytest.raises(UnknownNameError, match="no scripted supervisor for task 'push'"):
        make_supervisor("push")
    with pytest.raises(UnknownNameError, match="unknown supervisor mode 'mouse'"):
        make_supervisor("peg", mode="mouse")
    with pytest.raises(SupervisorError, match="unknown supervisor option"):
        make_supervisor("peg", gain=3)
    with pytest.raises(SupervisorError, match="positive"):
        make_supervisor("peg", action_scale=0.0)
    sup = make_supervisor("peg")
    with pytest.raises(SupervisorError, match=r"shape \(51,\)"):
        sup.act(np.zeros(60))
    with pytest.raises(ThriftyError, match="NaN"):
        sup.act(np.full(51, np.nan))
    # the stack supervisor cannot read a peg observation layout
    with pytest.raises(SupervisorError, match="lacks cubeA_pos"):
        StackSupervisor(peg_task.spec)


def test_deterministic_and_stateless(peg_task):
    obs = peg_task.reset(seed=3)
    a, b = make_supervisor("peg"), make_supervisor("peg")
    first = a.act(obs)
    # an unrelated observation in between must not change the answer (no hidden phase memory)
    a.act(peg_task.reset(seed=4))
    np.testing.assert_array_equal(a.act(obs), first)
    np.testing.assert_array_equal(b.act(obs), first)
    assert first.shape == (5,) and np.all(np.abs(first) <= 1.0)
    assert first[4] < 0  # starts with the gripper open
    assert a.phase == "approach"


# --------------------------------------------------------------------------- geometry facts
def test_peg_geometry_constants_match_the_sim(peg_task):
    env = peg_task.env
    obs = peg_task.reset(seed=0)
    sl = peg_task.spec.obs_slices()
    peg = env.sim.data.body_xpos[env.peg2_body_id]
    np.testing.assert_allclose(peg[:2], PEG_XY, atol=1e-9)
    peg_geom = env.sim.model.body_geomadr[env.peg2_body_id]
    assert peg[2] + env.sim.model.geom_size[peg_geom][1] == pytest.approx(PEG_TOP_Z)
    # the handle site is NUT_HANDLE_OFFSET along the nut's x axis (quat in obs is xyzw)
    nut_pos, nut_quat = obs[sl["RoundNut_pos"]], obs[sl["RoundNut_quat"]]
    handle = env.sim.data.site_xpos[env.sim.model.site_name2id("RoundNut_handle_site")]
    expected = nut_pos + quat_xyzw_to_matrix(nut_quat) @ [NUT_HANDLE_OFFSET, 0, 0]
    np.testing.assert_allclose(handle, expected, atol=1e-6)


def test_gripper_frame_facts(peg_task):
    """Fingers close along the eef y axis; a positive yaw action increases the heading."""
    env = peg_task.env
    m, d = env.sim.model, env.sim.data
    obs = peg_task.reset(seed=0)
    sl = peg_task.spec.obs_slices()
    rot = quat_xyzw_to_matrix(obs[sl["robot0_eef_quat"]])
    left = d.geom_xpos[m.geom_name2id("gripper0_right_left_fingerpad_collision")]
    right = d.geom_xpos[m.geom_name2id("gripper0_right_right_fingerpad_collision")]
    across = (left - right) / np.linalg.norm(left - right)
    assert abs(across @ rot[:, 1]) > 0.99
    assert rot[2, 2] < -0.99  # pointing down
    h0 = heading(obs[sl["robot0_eef_quat"]])
    obs, *_ = peg_task.step(np.array([0, 0, 0, 0.5, -1.0]))
    turned = wrap(heading(obs[sl["robot0_eef_quat"]]) - h0)
    assert 0.03 < turned < 0.12


def test_stack_geometry_constants_match_the_sim(stack_task):
    env = stack_task.env
    obs = stack_task.reset(seed=0)
    sl = stack_task.spec.obs_slices()
    assert env.table_offset[2] == pytest.approx(STACK_TABLE_Z)
    assert obs[sl["cubeA_pos"]][2] == pytest.approx(STACK_TABLE_Z + STACK_A_HALF, abs=2e-3)
    assert obs[sl["cubeB_pos"]][2] == pytest.approx(STACK_TABLE_Z + STACK_B_HALF, abs=2e-3)


# --------------------------------------------------------------------------- success
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_peg_continuous_succeeds(peg_task, seed):
    success, steps, _ = run_episode(peg_task, make_supervisor(peg_task.spec), seed)
    assert success and steps < 120


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stack_continuous_succeeds(stack_task, seed):
    success, steps, _ = run_episode(stack_task, make_supervisor(stack_task.spec), seed)
    assert success and steps < 120


def check_key_steps(steps):
    """Every step is one key press and its action is exactly what the key map gives."""
    assert steps
    for _, a, key, gripper_before in steps:
        assert key is not None, "keys mode must press a key every step"
        expected = KeyboardTeleop(gripper=gripper_before).action(key)
        np.testing.assert_array_equal(a, expected)
        motion = np.flatnonzero(a[:4])
        assert len(motion) <= 1
        if key == "space":
            assert len(motion) == 0 and np.sign(a[4]) == -np.sign(gripper_before)
        else:
            idx, val = KEY_MOTIONS[key]
            assert list(motion) == [idx] and a[idx] == val
        assert set(np.abs(a[:3])) <= {0.0, 1.0} and abs(a[3]) in (0.0, YAW_STEP)
        assert abs(a[4]) == 1.0


def test_peg_keys_succeeds_with_single_key_presses(peg_task):
    sup = make_supervisor(peg_task.spec, mode="keys")
    success, steps, record = run_episode(peg_task, sup, 0, record=True)
    assert success and steps < 150
    check_key_steps(record)
    keys = [k for *_, k, _ in record]
    assert keys.count("space") == 1  # one close; success comes before the release here
    assert {"c", "v"} & set(keys)  # it had to turn the gripper


def test_stack_keys_succeeds_with_single_key_presses(stack_task):
    sup = make_supervisor(stack_task.spec, mode="keys")
    success, steps, record = run_episode(stack_task, sup, 0, record=True)
    assert success and steps < 150
    check_key_steps(record)
    keys = [k for *_, k, _ in record]
    assert keys.count("space") == 2  # close on A, open over B


# --------------------------------------------------------------------------- takeover
def test_peg_keys_takeover_after_random_actions(peg_task):
    """20 random actions (any gripper state), then the key supervisor takes over."""
    rng = np.random.default_rng(11)
    prefix = rng.uniform(-1, 1, size=(20, 5))
    sup = make_supervisor(peg_task.spec, mode="keys")
    sup.act(peg_task.reset(seed=50))  # stale use from another state must not matter
    success, _, record = run_episode(peg_task, sup, seed=7, prefix=prefix, record=True)
    assert success
    check_key_steps(record)


def test_stack_keys_takeover_after_a_dropped_grasp(stack_task):
    """Robot grasps A and lifts it, then opens the gripper mid-air; the key supervisor recovers."""
    obs = stack_task.reset(seed=4)
    helper = make_supervisor(stack_task.spec)
    prefix = []
    for _ in range(60):
        a = helper.act(obs)
        if helper.phase in ("lift", "carry"):
            break
        prefix.append(a)
        obs, *_ = stack_task.step(a)
    assert helper.phase in ("lift", "carry")
    prefix += [np.array([0, 0, 1.0, 0, 1.0])] * 3 + [np.array([0.5, 0.5, 0, 0, -1.0])] * 2
    sup = make_supervisor(stack_task.spec, mode="keys")
    success, _, record = run_episode(stack_task, sup, seed=4, prefix=prefix, record=True)
    assert success
    check_key_steps(record)


def test_act_key_toggles_from_the_observed_gripper_state(peg_task):
    """Fingers closed on nothing (left by a policy): the key supervisor presses space to open."""
    obs = peg_task.reset(seed=2)
    obs, *_ = peg_task.step(np.array([0, 0, 0, 0, 1.0]))
    sup = make_supervisor(peg_task.spec, mode="keys")
    sup.teleop.reset(-1.0)  # stale teleop state: thinks it is open
    assert sup.act_key(obs) == "space"
    assert sup.phase == "open"
    a = sup.act(obs)
    assert a[4] == -1.0 and not np.any(a[:4])


class _InsideDeadband(PegSupervisor):
    """Rules that want only a tiny move (below half a press), or none at all, gripper as is."""

    move: tuple[float, float, float] = (0.0, 0.002, 0.0)

    def decide(self, obs):
        from thrifty_core.supervisors import Decision

        return Decision("hold", self.move, 0.0, -1.0)


def test_keys_mode_never_records_a_no_op_label():
    """The paper pauses the simulation until a key is pressed: no zero-motion labels (issue 13).
    Inside the deadband the old code returned None and a zero-motion action."""
    spec = default_spec("peg")
    obs = np.zeros(spec.obs_dim)  # fingers open (qpos 0), gripper wanted open
    sup = _InsideDeadband(spec, mode="keys")
    assert sup.act_key(obs) == "d"  # +y, the only error, though below half a press
    np.testing.assert_array_equal(sup.act(obs), [0, 1.0, 0, 0, -1.0])
    sup.move = (0.0, 0.0, 0.0)
    assert sup.act_key(obs) == "r" and sup.act(obs)[2] == 1.0  # no error at all: one press up


def test_key_demos_have_no_zero_motion_labels(stack_task):
    """A real key-press demo: every label moves or toggles the gripper. (Stack seed 7 had a no-op
    step in bench/results/supervisors_stack_keys.json; the unit test above is the exact case.)"""
    from thrifty_core.demos import run_supervisor_episode

    ep = run_supervisor_episode(stack_task, make_supervisor(stack_task.spec, mode="keys"), seed=7)
    acts = np.asarray(ep.actions)
    grip_before = np.concatenate([[-1.0], np.sign(acts[:-1, 4])])
    no_op = ~np.any(acts[:, :4] != 0, axis=1) & (np.sign(acts[:, 4]) == grip_before)
    assert ep.success and not no_op.any(), np.flatnonzero(no_op)
