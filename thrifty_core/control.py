"""Who controls a robot: the one representation (:class:`Control`).

Gates decide it (``thrifty_core.learning.gating``), fleet commands and labels carry it
(``thrifty_core.fleet.core``). On disk, datasets and action events keep the integer
``action_mode`` / ``mode`` (``thrifty_core.datasets``: 0 robot, 1 human, -1 offline); convert at
that seam with :attr:`Control.action_mode` and :meth:`Control.from_action_mode`.
"""

from __future__ import annotations

from enum import StrEnum

from thrifty_core.datasets import MODE_HUMAN, MODE_ROBOT


class Control(StrEnum):
    ROBOT = "robot"
    HUMAN = "human"

    @property
    def action_mode(self) -> int:
        """The stored integer (``datasets.MODE_ROBOT`` / ``MODE_HUMAN``)."""
        return MODE_HUMAN if self is Control.HUMAN else MODE_ROBOT

    @classmethod
    def from_action_mode(cls, mode: int) -> Control:
        if mode == MODE_HUMAN:
            return cls.HUMAN
        if mode == MODE_ROBOT:
            return cls.ROBOT
        raise ValueError(f"action mode {mode!r} is neither robot ({MODE_ROBOT}) nor human ({MODE_HUMAN})")
