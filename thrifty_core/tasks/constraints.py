"""Constraint violations: states a robot cannot recover from by itself (Fleet-DAgger's hard
resets). A pure function of the flat observation, so the allocator, the fleet benchmark and the
tests can call it without a simulator.

A violation is one of:

``object_off_table``
    the task's object (peg: the round nut; stack: either cube) has left the table: its centre
    is more than ``drop_m`` below the table top, or outside the table's x/y extent.
``out_of_workspace``
    the end effector has left the box above the table in which the tasks are done.

Table geometry is robosuite 1.5.2's (``table_full_size`` 0.8 × 0.8 m; top at z = 0.82 m for Nut
Assembly, 0.80 m for Stack); the workspace box is the table's footprint widened by 0.1 m and
from the table top to 0.5 m above it. At reset the end effector is at (−0.23, −0.02, 0.98).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Constraints:
    table_top_z: float
    objects: tuple[str, ...]  # observation keys of object positions
    table_half_xy: float = 0.4
    drop_m: float = 0.05
    workspace_margin_m: float = 0.1
    workspace_height_m: float = 0.5

    def violation(self, obs: np.ndarray, slices: Mapping[str, slice]) -> str | None:
        """The first violated constraint's name, or None."""
        for key in self.objects:
            x, y, z = (float(v) for v in obs[slices[key]][:3])
            if (
                z < self.table_top_z - self.drop_m
                or abs(x) > self.table_half_xy
                or abs(y) > self.table_half_xy
            ):
                return "object_off_table"
        ex, ey, ez = (float(v) for v in obs[slices["robot0_eef_pos"]][:3])
        half = self.table_half_xy + self.workspace_margin_m
        if (
            abs(ex) > half
            or abs(ey) > half
            or not (self.table_top_z - 0.02 <= ez <= self.table_top_z + self.workspace_height_m)
        ):
            return "out_of_workspace"
        return None


CONSTRAINTS: dict[str, Constraints] = {
    "peg": Constraints(table_top_z=0.82, objects=("RoundNut_pos",)),
    "stack": Constraints(table_top_z=0.80, objects=("cubeA_pos", "cubeB_pos")),
}
