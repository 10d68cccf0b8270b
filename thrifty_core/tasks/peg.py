"""Peg insertion: robosuite Nut Assembly with one round nut, UR5e (the paper's main task).

Observation (51-D, the paper's order, built by key name because robosuite 1.5 orders its
object sensors differently from 1.2):

====================================  =====  ==============================
robosuite key                         width  meaning
====================================  =====  ==============================
RoundNut_pos                              3  nut position (world)
RoundNut_quat                             4  nut orientation (xyzw)
RoundNut_to_robot0_eef_pos                3  nut position in the gripper frame
RoundNut_to_robot0_eef_quat               4  nut orientation in the gripper frame
robot0_joint_pos_cos / _sin             6+6  joint angles
robot0_joint_vel                          6  joint velocities
robot0_eef_pos / robot0_eef_quat        3+4  end-effector pose
robot0_gripper_qpos / _qvel             6+6  gripper joints
====================================  =====  ==============================

Horizon 175 env steps; success is robosuite's check: the nut's centre within 3 cm of the round
peg in x and y, low on it, and the gripper more than ~4 cm from the nut's centre (holding the
handle, 6 cm out, already counts).
"""

from __future__ import annotations

from thrifty_core.tasks.robosuite_task import RobosuiteTask

PEG_XY = (0.23, -0.10)  # round peg position in robosuite 1.5.2 (world frame)


class PegInsertionTask(RobosuiteTask):
    ENV_NAME = "NutAssemblyRound"
    TASK_NAME = "peg"
    HORIZON = 175
    OBJECT_LAYOUT = (
        ("RoundNut_pos", 3),
        ("RoundNut_quat", 4),
        ("RoundNut_to_robot0_eef_pos", 3),
        ("RoundNut_to_robot0_eef_quat", 4),
    )

    def place_nut(self, pos, quat_wxyz=(1.0, 0.0, 0.0, 0.0)) -> None:
        """Put the nut at a world pose by hand (tests, demos of the success check)."""
        import numpy as np

        env = self.env
        nut = env.nuts[env.nut_id]
        env.sim.data.set_joint_qpos(nut.joints[0], np.concatenate([pos, quat_wxyz]))
        env.sim.forward()
        self._last_obs_dict = env._get_observations(force_update=True)
