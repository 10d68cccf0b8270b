"""Block stacking: robosuite Stack, UR5e (the appendix's second simulation task).

Observation (60-D, built by key name):

======================  =====  ==========================================
robosuite key           width  meaning
======================  =====  ==========================================
cubeA_pos / cubeA_quat    3+4  the cube to pick (red), world pose
cubeB_pos / cubeB_quat    3+4  the cube to stack on (green), world pose
cubeA_to_cubeB              3  vector from cube A to cube B
gripper_to_cubeA            3  vector from the gripper to cube A
gripper_to_cubeB            3  vector from the gripper to cube B
proprio (as peg)           37  joint cos/sin/vel, eef pose, gripper qpos/qvel
======================  =====  ==========================================

Horizon 175 env steps (the paper gives none for stacking; its demos average 56 steps, so 175
leaves the same slack as peg insertion). Success is robosuite's check: cube A resting on cube B
and not grasped.
"""

from __future__ import annotations

from thrifty_core.tasks.robosuite_task import RobosuiteTask


class BlockStackingTask(RobosuiteTask):
    ENV_NAME = "Stack"
    TASK_NAME = "stack"
    HORIZON = 175
    OBJECT_LAYOUT = (
        ("cubeA_pos", 3),
        ("cubeA_quat", 4),
        ("cubeB_pos", 3),
        ("cubeB_quat", 4),
        ("cubeA_to_cubeB", 3),
        ("gripper_to_cubeA", 3),
        ("gripper_to_cubeB", 3),
    )
