"""The robosuite tasks behave like the paper's: observation layout, action mapping, settle
steps, horizon, success, seeding and state round trips. Runs the real robosuite."""

from __future__ import annotations

import numpy as np
import pytest

from thrifty_core.errors import InvalidActionError, ThriftyError, UnknownNameError
from thrifty_core.tasks import make_task, to_robosuite_action, validate_action
from thrifty_core.tasks.peg import PEG_XY

PAPER_PEG_KEYS = [
    ("RoundNut_pos", 3),
    ("RoundNut_quat", 4),
    ("RoundNut_to_robot0_eef_pos", 3),
    ("RoundNut_to_robot0_eef_quat", 4),
    ("robot0_joint_pos_cos", 6),
    ("robot0_joint_pos_sin", 6),
    ("robot0_joint_vel", 6),
    ("robot0_eef_pos", 3),
    ("robot0_eef_quat", 4),
    ("robot0_gripper_qpos", 6),
    ("robot0_gripper_qvel", 6),
]


@pytest.fixture(scope="module")
def peg():
    task = make_task("peg")
    yield task
    task.close()


class SpyEnv:
    """Records the 7-D actions a task sends to the real robosuite env."""

    def __init__(self, task):
        self.task = task
        self.actions: list[np.ndarray] = []
        self._orig = task.env.step

    def __enter__(self):
        def spy(a):
            self.actions.append(np.array(a, dtype=float))
            return self._orig(a)

        self.task.env.step = spy
        return self

    def __exit__(self, *exc):
        self.task.env.step = self._orig


def test_observation_is_51d_in_paper_order_built_by_key(peg):
    obs = peg.reset(seed=3)
    assert obs.shape == (51,)
    assert list(peg.spec.obs_layout) == PAPER_PEG_KEYS
    raw = peg.env._get_observations(force_update=True)
    for key, sl in peg.spec.obs_slices().items():
        np.testing.assert_allclose(obs[sl], raw[key], atol=1e-6, err_msg=key)
    # after a step too (the dict cache must follow the sim)
    obs2, *_ = peg.step(np.array([0.5, 0, 0, 0, -1]))
    raw2 = peg.env._get_observations(force_update=True)
    for key, sl in peg.spec.obs_slices().items():
        np.testing.assert_allclose(obs2[sl], raw2[key], atol=1e-6, err_msg=key)
    # the nut really is the nut: its body position
    nut_body = peg.env.sim.model.body_name2id("RoundNut_main")
    np.testing.assert_allclose(obs2[0:3], peg.env.sim.data.body_xpos[nut_body], atol=1e-6)


def test_five_to_seven_mapping():
    a5 = np.array([0.1, -0.2, 0.3, 0.45, -1.0])
    np.testing.assert_array_equal(to_robosuite_action(a5), [0.1, -0.2, 0.3, 0.0, 0.0, 0.45, -1.0])


def test_one_env_step_is_command_then_ten_settle_steps_holding_gripper(peg):
    peg.reset(seed=1)
    with SpyEnv(peg) as spy:
        peg.step(np.array([1.0, -1.0, 0.5, 0.45, 1.0]))
    assert len(spy.actions) == 11
    np.testing.assert_array_equal(spy.actions[0], [1.0, -1.0, 0.5, 0, 0, 0.45, 1.0])
    for a in spy.actions[1:]:
        np.testing.assert_array_equal(a, [0, 0, 0, 0, 0, 0, 1.0])
    assert peg.t == 1


def test_reset_settles_ten_steps_with_gripper_open(peg):
    with SpyEnv(peg) as spy:
        peg.reset(seed=2)
    assert len(spy.actions) == 10
    for a in spy.actions:
        np.testing.assert_array_equal(a, [0, 0, 0, 0, 0, 0, -1.0])
    assert peg.t == 0


def test_translation_moves_the_end_effector_the_right_way(peg):
    obs = peg.reset(seed=4)
    eef = peg.spec.obs_slices()["robot0_eef_pos"]
    start = obs[eef].copy()
    for _ in range(3):
        obs, *_ = peg.step(np.array([0, 0, 1.0, 0, -1]))
    dz = obs[eef][2] - start[2]
    # The delta controller moves toward a 5 cm goal for one 50 ms control step, then holds:
    # about 1.25 cm per unit step, as in the paper's keyboard demos (median 1.3 cm per press).
    assert 0.03 < dz < 0.05, dz
    assert np.linalg.norm(obs[eef][:2] - start[:2]) < 0.02


def test_horizon_ends_episode():
    task = make_task("peg", horizon=3)
    try:
        task.reset(seed=0)
        dones = [task.step(np.zeros(5) - np.array([0, 0, 0, 0, 1]))[2] for _ in range(3)]
        assert dones == [False, False, True]
        assert task.spec.horizon == 3
    finally:
        task.close()


def test_default_horizon_and_step_duration(peg):
    assert peg.spec.horizon == 175
    assert peg.spec.settle_steps == 10
    assert peg.spec.env_step_seconds == pytest.approx(0.55)


def test_success_on_a_state_set_by_hand(peg):
    peg.reset(seed=5)
    assert not peg.is_success()
    peg_body = peg.env.sim.model.body_name2id("peg2")
    peg_pos = peg.env.sim.data.body_xpos[peg_body]
    np.testing.assert_allclose(peg_pos[:2], PEG_XY, atol=0.01)
    # the nut around the peg, low on the table, the gripper far away: success
    peg.place_nut(np.array([peg_pos[0], peg_pos[1], peg.env.table_offset[2] + 0.02]))
    assert peg.is_success()
    # beside the peg: not a success
    peg.place_nut(np.array([peg_pos[0] + 0.1, peg_pos[1], peg.env.table_offset[2] + 0.02]))
    assert not peg.is_success()


def test_seeded_reset_is_deterministic_and_seeds_differ(peg):
    a = peg.reset(seed=11)
    b = peg.reset(seed=12)
    c = peg.reset(seed=11)
    np.testing.assert_array_equal(a, c)
    assert np.linalg.norm(a[:3] - b[:3]) > 1e-3  # the nut moved


def test_state_round_trip_replays_exactly(peg):
    peg.reset(seed=7)
    peg.step(np.array([0.3, 0.2, -0.5, 0.1, -1]))
    state = peg.get_state()
    t = peg.t
    o1, *_ = peg.step(np.array([-0.4, 0.4, 0.2, -0.45, 1]))
    peg.step(np.array([1, 1, 1, 0, -1]))
    restored = peg.set_state(state, t=t)
    assert peg.t == t
    o2, *_ = peg.step(np.array([-0.4, 0.4, 0.2, -0.45, 1]))
    np.testing.assert_allclose(o1, o2, atol=1e-6)  # robosuite quats are float32
    assert restored.shape == (51,)


def test_model_is_the_same_object_across_resets(peg):
    m = peg.model
    d = peg.data
    peg.reset(seed=8)
    assert peg.model is m and peg.data is d
    import mujoco

    assert isinstance(m, mujoco.MjModel) and isinstance(d, mujoco.MjData)


@pytest.mark.parametrize(
    "bad, needle",
    [
        (np.zeros(4), "shape"),
        (np.zeros(7), "shape"),
        (np.array([0, 0, np.nan, 0, 0]), "NaN"),
        (np.array([0, 0, 0, np.inf, 0]), "NaN"),
        (np.array([0, 1.5, 0, 0, 0]), "[-1, 1]"),
        ("left", "5 numbers"),
    ],
)
def test_bad_actions_are_refused_with_a_clear_message(peg, bad, needle):
    peg.reset(seed=0)
    state = peg.get_state()
    with pytest.raises(InvalidActionError) as info:
        peg.step(bad)
    assert needle in str(info.value)
    np.testing.assert_array_equal(peg.get_state(), state)  # nothing happened
    assert peg.t == 0


def test_round_off_is_clipped_not_refused():
    a = validate_action([1 + 1e-9, -1 - 1e-9, 0, 0, 0])
    assert a.max() == 1.0 and a.min() == -1.0


def test_unknown_task_name():
    with pytest.raises(UnknownNameError, match="unknown task 'pegs'.*peg, stack"):
        make_task("pegs")


def test_bad_options():
    with pytest.raises(ThriftyError, match="action scale"):
        make_task("peg", action_scale=0)
    with pytest.raises(ThriftyError, match="noise"):
        make_task("peg", noise_std=-1)


def test_action_scale_doubles_motion_and_noise_perturbs():
    fast = make_task("peg", action_scale=2.0)
    noisy = make_task("peg", noise_std=0.02, seed=0)
    plain = make_task("peg")
    try:
        eef = plain.spec.obs_slices()["robot0_eef_pos"]
        moves = []
        for task in (plain, fast):
            o0 = task.reset(seed=9)
            o1, *_ = task.step(np.array([0, 0, 1.0, 0, -1]))
            moves.append(o1[eef][2] - o0[eef][2])
        assert moves[1] / moves[0] == pytest.approx(2.0, rel=0.15)
        noisy.reset(seed=9)
        runs = [noisy.step(np.array([0, 0, 1.0, 0, -1]))[3]["executed_action"] for _ in range(12)]
        executed = np.array(runs)
        # z = 1 + noise, clipped to the box: exactly 1.0 when the noise is positive, below otherwise
        assert np.all(executed[:, 2] <= 1.0)
        assert np.any(executed[:, 2] == 1.0) and np.any(executed[:, 2] < 1.0)
        assert np.all(np.abs(executed[:, :4] - [0, 0, 1.0, 0]).max(axis=1) > 1e-6)
        assert np.all(executed[:, 4] == -1.0)  # gripper command never noised
        assert noisy.spec.env_kwargs["noise_std"] == 0.02
    finally:
        for t in (fast, noisy, plain):
            t.close()


def test_stack_task_interface():
    task = make_task("stack")
    try:
        obs = task.reset(seed=0)
        assert obs.shape == (60,) and task.spec.obs_dim == 60
        raw = task.env._get_observations(force_update=True)
        for key, sl in task.spec.obs_slices().items():
            np.testing.assert_allclose(obs[sl], raw[key], atol=1e-6, err_msg=key)
        assert task.spec.horizon == 175
        assert not task.is_success()
        obs, success, done, info = task.step(np.array([0, 0, 0, 0, -1.0]))
        assert info["t"] == 1 and not done
    finally:
        task.close()
