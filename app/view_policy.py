"""What the 3D view shows, as pure functions of the app's snapshot (tested without a browser).

* Robot-gated study parts (``blackout``): the paper's teleop screen shows one robot, the one
  at the head of the help queue (under human control), from the front with a side view of it
  (``side_view``); black with "No robot currently needs help" when nobody is served.
* Human-gated parts: every robot in use, framed by the overview camera.
* The demo (no blackout): every robot in use, the served one framed.
* Outside a condition: black, no text.
* Several operator seats (robot-gated, M > 1): every robot in use (one scene for all the
  seats' pages), each seat's camera on the robot its operator holds; a seat with none reads
  "No robot currently needs help" in its banner.

:class:`ViewState` is what ``app.ui_loop.SceneView`` applies to the scene and the pages'
cameras (again only when it changes, or when the participant's canvas changes shape); the
labels and status plates come from :func:`robot_labels`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from app.snapshot import ConditionSnapshot
from app.ui import MODE_COLOR, robot_label


class ViewKind(enum.StrEnum):
    NONE = "none"  # no condition: nothing to show
    ALL = "all"  # every robot in use
    ONE = "one"  # the served robot only (or black)


@dataclass(frozen=True)
class ViewState:
    kind: ViewKind
    visible: tuple[bool, ...]  # per robot of the scene
    focus: int | None  # the robot the cameras frame; None: the overview
    side: int | None  # the robot mirrored in the side view; None: no side view
    black: bool  # black background, no floor
    idle_text: bool  # "No robot currently needs help" over the black view


@dataclass(frozen=True)
class RobotLabel:
    text: str  # "Robot 2 · needs help (#1 in queue) · ✓3"
    color: tuple[int, int, int] | None  # the status plate's colour (app.ui.MODE_COLOR)


def view_state(
    cond: ConditionSnapshot | None, n_robots: int, *, blackout: bool, side_view: bool
) -> ViewState:
    """The view for condition snapshot ``cond`` on a scene of ``n_robots`` robots."""
    if cond is None:
        return ViewState(ViewKind.NONE, (False,) * n_robots, None, None, black=True, idle_text=False)
    n_used = len(cond.robots)
    if cond.operators > 1 and not cond.human_gated:
        # several operator seats share one scene (viser broadcasts it): every robot in use shows;
        # each seated page's camera frames its own robot (app.ui_loop.SceneView), no side view
        visible = tuple(i < n_used for i in range(n_robots))
        return ViewState(ViewKind.ALL, visible, None, None, black=False, idle_text=False)
    if cond.human_gated or not blackout:
        # watch every robot; the demo frames the served one
        focus = None if cond.human_gated else cond.serving
        visible = tuple(i < n_used for i in range(n_robots))
        return ViewState(ViewKind.ALL, visible, focus, None, black=False, idle_text=False)
    served = cond.serving
    visible = tuple(i == served for i in range(n_robots))
    return ViewState(
        ViewKind.ONE,
        visible,
        served,
        served if side_view else None,
        black=served is None,
        idle_text=served is None,
    )


def robot_labels(cond: ConditionSnapshot | None) -> tuple[RobotLabel, ...]:
    """The label and status-plate colour of each robot in use (none outside a condition)."""
    if cond is None:
        return ()
    return tuple(
        RobotLabel(robot_label(i, rv.mode, rv.successes, rv.queue_position), MODE_COLOR.get(rv.mode))
        for i, rv in enumerate(cond.robots)
    )


__all__ = ["RobotLabel", "ViewKind", "ViewState", "robot_labels", "view_state"]
