"""A leaner robosuite ``robot.control`` for the 24 of 25 substeps that set no new goal.

robosuite 1.5.2 runs its controller stack (composite controller -> OSC arm + simple gripper)
once per MuJoCo substep: 25 times per control step, 275 times per env step of our tasks. The
arithmetic is small (a 6x6 mass matrix, three pseudo-inverses); most of the ~0.4 ms it costs
per substep is Python: name-to-id look-ups, property chains, a re-computed ``action_limits``
(three per substep, for an ``assert`` on the action's length) and a Jacobian computed twice.

:class:`FastControl` replaces ``robot.control`` for the substeps with ``policy_step=False``
and does **the same floating-point operations in the same order** on the same arrays:
robosuite's own numba kernels (``opspace_matrices``, ``orientation_error``,
``nullspace_torques``), the same ``np.dot``/``np.multiply`` calls, the same clip to the
actuators' control range. It writes the same attributes back on the controllers (reference
pose, Jacobians, mass matrix, torques, ``new_update``), so the next policy step - which still
goes through robosuite's ``control`` (goal setting, gripper ramp, proprioceptive buffers) -
starts from the state robosuite would have left. The simulation it produces is bit for bit
robosuite's: tests/test_fast_control.py compares every state number and observation over
random actions, resets and set_state on both tasks, and bench/bench_fast_control.py over whole
scripted-supervisor episodes (820 env steps, grasping and insertion/stacking included);
docs/BENCHMARKS.md, "Fast control", has both and the speed-up.

It installs only where it has been checked to be exact: lite physics (no ``sim.forward`` inside
the controller), one OSC_POSE arm with fixed impedance, delta input in the base frame, no
interpolators, and a simple gripper controller with action scaling. Anything else keeps
robosuite's path (:func:`install_fast_control` returns False and says why in ``reason``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np


@dataclass(frozen=True)
class _ArmConsts:
    """Per-controller constants robosuite looks up by name on every substep."""

    ref_site: int
    center_site: int
    qpos_index: np.ndarray
    qvel_index: np.ndarray
    actuators: np.ndarray
    ctrl_low: np.ndarray
    ctrl_high: np.ndarray


@dataclass(frozen=True)
class _GripperConsts:
    qpos_index: np.ndarray
    qvel_index: np.ndarray
    actuators: np.ndarray
    ctrl_low: np.ndarray
    ctrl_high: np.ndarray
    bias: np.ndarray
    weight: np.ndarray


def _unsupported(robot: Any, env: Any) -> str | None:
    """Why the fast path would not be exact for this robot (None: it would be)."""
    if not getattr(env, "lite_physics", False):
        return "classic physics (the controller calls sim.forward)"
    cc = getattr(robot, "composite_controller", None)
    if cc is None or type(cc).__name__ != "CompositeController":
        return "not robosuite's basic composite controller"
    if list(cc.arms) != ["right"] or set(cc.part_controllers) != {"right", "right_gripper"}:
        return f"parts {sorted(cc.part_controllers)} (expects one right arm and its gripper)"
    arm, grip = cc.part_controllers["right"], cc.part_controllers["right_gripper"]
    if type(arm).__name__ != "OperationalSpaceController":
        return f"arm controller {type(arm).__name__}"
    checks = {
        "input_type": (arm.input_type, "delta"),
        "input_ref_frame": (arm.input_ref_frame, "base"),
        "impedance_mode": (arm.impedance_mode, "fixed"),
        "interpolator_pos": (arm.interpolator_pos, None),
        "interpolator_ori": (arm.interpolator_ori, None),
        "num_ref_sites": (arm.num_ref_sites, 1),
        "lite_physics": (arm.lite_physics, True),
    }
    for name, (got, want) in checks.items():
        if got != want:
            return f"arm {name} is {got!r}, not {want!r}"
    if type(grip).__name__ != "SimpleGripController":
        return f"gripper controller {type(grip).__name__}"
    if grip.interpolator is not None or not grip.use_action_scaling:
        return "gripper with an interpolator or without action scaling"
    return None


class FastControl:
    """Drop-in for one robot's ``control(action, policy_step=False)``; see the module doc."""

    def __init__(self, robot: Any, env: Any) -> None:
        self._robot = robot
        self._env = env
        self._stock = robot.control  # robosuite's bound method: policy steps go through it
        self._stock_pre_action = env._pre_action
        from robosuite.utils import control_utils  # robosuite's numba kernels, as its OSC uses

        self._opspace_matrices = control_utils.opspace_matrices
        self._orientation_error = control_utils.orientation_error
        self._nullspace_torques = control_utils.nullspace_torques
        self._m = env.sim.model._model
        self._d = env.sim.data._data
        self._jacp = np.zeros((3, self._m.nv))
        self._jacr = np.zeros((3, self._m.nv))
        self._full_m = np.zeros((self._m.nv, self._m.nv))
        self._arm_obj: Any = None  # the controller objects the constants were read from
        self._grip_obj: Any = None
        self.fast_calls = 0
        self.stock_calls = 0

    # robosuite re-creates the controllers on every reset: cache per controller object.
    def _arm(self, ctrl: Any) -> _ArmConsts:
        if self._arm_obj is not ctrl:
            sim = self._env.sim
            acts = np.asarray(self._robot._ref_actuators_indexes_dict["right"], dtype=np.intp)
            self._arm_consts = _ArmConsts(
                ref_site=sim.model.site_name2id(ctrl.ref_name),
                center_site=sim.model.site_name2id(f"{ctrl.naming_prefix}{ctrl.part_name}_center"),
                qpos_index=np.asarray(ctrl.qpos_index, dtype=np.intp),
                qvel_index=np.asarray(ctrl.qvel_index, dtype=np.intp),
                actuators=acts,
                ctrl_low=np.array(sim.model.actuator_ctrlrange[acts, 0]),
                ctrl_high=np.array(sim.model.actuator_ctrlrange[acts, 1]),
            )
            self._arm_obj = ctrl
        return self._arm_consts

    def _grip(self, ctrl: Any) -> _GripperConsts:
        if self._grip_obj is not ctrl:
            sim = self._env.sim
            acts = np.asarray(self._robot._ref_actuators_indexes_dict["right_gripper"], dtype=np.intp)
            ctrl_range = np.stack([ctrl.actuator_min, ctrl.actuator_max], axis=-1)
            self._grip_consts = _GripperConsts(
                qpos_index=np.asarray(ctrl.qpos_index, dtype=np.intp),
                qvel_index=np.asarray(ctrl.qvel_index, dtype=np.intp),
                actuators=acts,
                ctrl_low=np.array(sim.model.actuator_ctrlrange[acts, 0]),
                ctrl_high=np.array(sim.model.actuator_ctrlrange[acts, 1]),
                bias=0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0]),
                weight=0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0]),
            )
            self._grip_obj = ctrl
        return self._grip_consts

    def __call__(self, action: Any, policy_step: bool = False) -> None:
        robot = self._robot
        parts = robot.composite_controller.part_controllers
        arm = parts["right"]
        grip = parts["right_gripper"]
        if policy_step or grip.goal_qvel is None or arm.goal_pos is None or arm.goal_ori is None:
            self.stock_calls += 1
            self._stock(action, policy_step=policy_step)
            return
        self.fast_calls += 1
        m, d = self._m, self._d
        a = self._arm(arm)
        qvel = d.qvel
        enabled = robot._enabled_parts

        # CompositeController.update_state -> update_origin (copies of the base site's pose).
        arm.origin_pos = np.array(d.site_xpos[a.center_site])
        arm.origin_ori = np.array(d.site_xmat[a.center_site].reshape([3, 3]))

        if enabled.get("right", False):
            jacp, jacr = self._jacp, self._jacr
            # Controller.update (lite physics: no sim.forward). mj_jacSite sets every entry.
            if arm.new_update:
                mujoco.mj_jacSite(m, d, jacp, jacr, a.ref_site)
                arm.ref_pos[:] = d.site_xpos[a.ref_site]
                arm.ref_ori_mat[:, :] = d.site_xmat[a.ref_site].reshape([3, 3])
                arm.ref_pos_vel[:] = np.dot(jacp, qvel)
                arm.ref_ori_vel[:] = np.dot(jacr, qvel)
                arm.J_pos[:, :] = jacp[:, a.qvel_index]
                arm.J_ori[:, :] = jacr[:, a.qvel_index]
                arm.J_full[:3, :] = arm.J_pos
                arm.J_full[3:, :] = arm.J_ori
                arm.joint_pos = d.qpos[a.qpos_index]  # fancy indexing: a fresh copy
                arm.joint_vel = qvel[a.qvel_index]
                mujoco.mj_fullM(m, self._full_m, d.qM)
                arm.mass_matrix = self._full_m[a.qvel_index, :][:, a.qvel_index]
                arm.new_update = False
            # OperationalSpaceController.run_controller (delta, base frame, no interpolator).
            desired_world_pos = arm.origin_pos + np.dot(arm.origin_ori, arm.goal_pos)
            desired_world_ori = np.dot(arm.origin_ori, arm.goal_ori)
            ori_error = self._orientation_error(desired_world_ori, arm.ref_ori_mat)
            position_error = desired_world_pos - arm.ref_pos
            mujoco.mj_jacSite(m, d, jacp, jacr, a.center_site)
            kp, kd = arm.kp, arm.kd
            vel_pos_error = -(arm.ref_pos_vel - np.dot(jacp, qvel))
            desired_force = np.multiply(position_error, kp[0:3]) + np.multiply(vel_pos_error, kd[0:3])
            vel_ori_error = -(arm.ref_ori_vel - np.dot(jacr, qvel))
            desired_torque = np.multiply(ori_error, kp[3:6]) + np.multiply(vel_ori_error, kd[3:6])
            lambda_full, lambda_pos, lambda_ori, nullspace_matrix = self._opspace_matrices(
                arm.mass_matrix, arm.J_full, arm.J_pos, arm.J_ori
            )
            if arm.uncoupling:
                decoupled_wrench = np.concatenate(
                    [np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)]
                )
            else:
                decoupled_wrench = np.dot(lambda_full, np.concatenate([desired_force, desired_torque]))
            torques = np.dot(arm.J_full.T, decoupled_wrench) + d.qfrc_bias[a.qvel_index]
            torques += self._nullspace_torques(
                arm.mass_matrix, nullspace_matrix, arm.initial_joint, arm.joint_pos, arm.joint_vel
            )
            arm.torques = torques
            arm.new_update = True
            # FixedBaseRobot.control: clip to the actuators' range, write ctrl.
            d.ctrl[a.actuators] = np.clip(torques, a.ctrl_low, a.ctrl_high)

        if enabled.get("right_gripper", False):
            g = self._grip(grip)
            if grip.new_update:  # GripperController.update
                grip.joint_pos = d.qpos[g.qpos_index]
                grip.joint_vel = qvel[g.qvel_index]
                grip.new_update = False
            grip.vels = g.bias + g.weight * grip.goal_qvel
            grip.new_update = True
            d.ctrl[g.actuators] = np.clip(grip.vels, g.ctrl_low, g.ctrl_high)

    def pre_action(self, action: Any, policy_step: bool = False) -> None:
        """``env._pre_action`` for a one-robot env: robosuite's on a policy step, else straight
        to :meth:`__call__` (robosuite's re-computes ``action_dim`` twice to assert a length
        that the policy step already checked)."""
        env = self._env
        if env.sim.data._data is not self._d or env.robots[0] is not self._robot:
            # A hard reset made a new sim and new robots (ours never do: hard_reset=False):
            # robosuite's own _pre_action for them, not our constants for the old ones.
            type(env)._pre_action(env, action, policy_step=policy_step)
        elif policy_step:
            self._stock_pre_action(action, policy_step=True)
        else:
            self(action, policy_step=False)


def install_fast_control(env: Any) -> tuple[bool, str]:
    """Put :class:`FastControl` on every robot of ``env`` where it is exact.

    Returns ``(installed, reason)``; with ``installed`` False nothing was changed and robosuite's
    own ``control`` runs (``reason`` says which precondition failed).
    """
    reasons = [_unsupported(robot, env) for robot in env.robots]
    failed = [r for r in reasons if r is not None]
    if failed:
        return False, failed[0]
    if len(env.robots) != 1:
        return False, f"{len(env.robots)} robots (expects one)"
    robot = env.robots[0]
    if not isinstance(robot.control, FastControl):
        fast = FastControl(robot, env)
        robot.control = fast
        env._pre_action = fast.pre_action
    return True, ""
