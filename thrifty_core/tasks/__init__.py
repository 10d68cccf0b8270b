"""Tasks behind one protocol (:class:`~thrifty_core.tasks.base.Task`) and a name registry."""

from __future__ import annotations

from typing import Any

from thrifty_core.errors import UnknownNameError
from thrifty_core.tasks.base import ACTION_DIM, Task, TaskSpec, to_robosuite_action, validate_action

TASK_NAMES = ("peg", "stack")


def make_task(name: str, **options: Any) -> Task:
    """Create a task by name: ``peg`` (Nut Assembly, round nut) or ``stack`` (Stack).

    Options: ``action_scale`` (the user study used 2.0), ``noise_std`` (Gaussian noise added
    to executed motion commands; the user study used std 0.1414, i.e. variance 0.02), ``horizon``, ``settle_steps``, ``seed``, ``physics`` (``lite``, the default, or ``classic``:
    robosuite's ``lite_physics`` True/False), ``fast_control`` (default True: a leaner copy of
    robosuite's controller for the substeps between commands, the same simulation bit for bit;
    thrifty_core/tasks/fast_control.py).
    """
    if name == "peg":
        from thrifty_core.tasks.peg import PegInsertionTask

        return PegInsertionTask(**options)
    if name == "stack":
        from thrifty_core.tasks.stack import BlockStackingTask

        return BlockStackingTask(**options)
    if name == "fake":  # no simulator: tests and fleet benchmarks (thrifty_core/tasks/line.py)
        from thrifty_core.tasks.line import LineTask

        return LineTask(**options)
    raise UnknownNameError(f"unknown task {name!r}; choose one of: {', '.join(TASK_NAMES)}")


__all__ = [
    "ACTION_DIM",
    "TASK_NAMES",
    "Task",
    "TaskSpec",
    "make_task",
    "to_robosuite_action",
    "validate_action",
]
