"""The participant server's UI loop (20 Hz) and what it applies to the 3D scene.

Each tick: the session's tick, one :class:`~app.snapshot.AppSnapshot`, the robots' poses to
the scene (:class:`PoseReader`), the view (:mod:`app.view_policy`, applied by
:class:`SceneView`), the page's served robot (``KeyBridge.show_view``, one tick after the
scene's messages), every page's GUI (``app.page.ClientUI``), the participant's arming and the
experimenter page. Nothing here waits on the browser.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from app.roles import Role
from app.snapshot import AppSnapshot
from app.view_policy import RobotLabel, ViewState, robot_labels, view_state

if TYPE_CHECKING:
    from app.page import ClientUI
    from app.scene import FleetScene
    from app.server import ThriftyApp

log = logging.getLogger(__name__)

UI_HZ = 20.0
DEFAULT_ASPECT = 16.0 / 9.0
_NONE = object()  # no view told yet


class PoseReader:
    """A worker's shared-memory poses as the (xpos, xquat) the scene reads."""

    def __init__(self, robot: Any) -> None:
        self.robot = robot
        self.xpos: Any = None
        self.xquat: Any = None
        self.seq = -1

    def refresh(self) -> bool:
        xpos, xquat, seq, _ = self.robot.poses.read()
        if seq == self.seq:
            return False
        self.xpos, self.xquat, self.seq = xpos, xquat, seq
        return True


def _aspect(ui: ClientUI | None) -> float | None:
    """The page's 3D canvas width / height, None until it reported a usable one."""
    if ui is None:
        return None
    try:
        aspect = float(ui.client.camera.aspect)
    except Exception:  # noqa: BLE001 - the page has not reported its canvas yet, or went away
        return None
    return aspect if np.isfinite(aspect) and aspect > 0 else None


class SceneView:
    """Applies view states to the scene and the pages' cameras, each change once."""

    def __init__(self, server: Any, scene: FleetScene, *, side_view: bool) -> None:
        self.server = server
        self.scene = scene
        self.side_view = side_view
        self.labels: list[RobotLabel | None] = [None] * len(scene.robots)  # as shown
        self.shown: ViewState | None = None  # None: apply the next view whatever it is
        self.aspect_shown: float | None = None  # the participant canvas the view was framed for
        self.framed: dict[int, float | None] = {}  # client id -> the canvas aspect it was framed for
        self.black: bool | None = None
        self.idle_text = False
        self._idle_label: Any = None
        self.seat_focus: dict[int, int | None] = {}  # seated page -> the robot its camera frames

    def invalidate(self) -> None:
        """Apply the view again on the next tick (a page connected or loaded)."""
        self.shown = None

    def apply(
        self,
        cond: Any,
        uis: list[ClientUI],
        participant: ClientUI | None,
        *,
        blackout: bool,
        seats: dict[int, int | None] | None = None,
    ) -> None:
        """Labels, status plates, which robots show, the black teleop view, the cameras.
        ``seats``: each seated page's client id -> its operator's robot; with several operators
        each seated page's camera frames its own robot (the overview while it holds none)."""
        scene = self.scene
        for i, label in enumerate(robot_labels(cond)):
            if i < len(scene.robots) and self.labels[i] != label:
                self.labels[i] = label
                scene.robots[i].set_label(label.text)
                scene.robots[i].set_status_color(label.color)
        view = view_state(cond, len(scene.robots), blackout=blackout, side_view=self.side_view)
        per_seat = cond is not None and getattr(cond, "operators", 1) > 1 and not cond.human_gated
        seat_focus = dict(seats or {}) if per_seat else {}
        # the cameras and the side view are framed for the participant's canvas: again when its
        # shape changes (the page reports it after it loaded, and on every resize)
        aspect = _aspect(participant) or DEFAULT_ASPECT
        if self.aspect_shown is None or abs(aspect - self.aspect_shown) > 0.02:
            self.aspect_shown = aspect
            self.shown = None
        if view == self.shown:
            self._reframe_resized(uis, view.focus)
            self._frame_seats(uis, seat_focus)
            return
        self.shown = view
        self.seat_focus = {}
        for rs, vis in zip(scene.robots, view.visible):
            rs.root_frame.visible = vis
            rs.label.visible = vis
        self._set_black(view.black, view.idle_text)
        # the teleop view's second viewpoint: a side view of the served robot (app.scene)
        scene.show_side(view.side, aspect=aspect)
        # every page's camera frames what the view shows: observers see what the participant sees
        for ui in uis:
            if ui.role.watches and ui.client.client_id not in seat_focus:
                self.frame(ui, view.focus)
        self._frame_seats(uis, seat_focus)

    def _frame_seats(self, uis: list[ClientUI], seat_focus: dict[int, int | None]) -> None:
        """Several operators: each seated page's camera on its own robot, when that changes."""
        for ui in uis:
            cid = ui.client.client_id
            if cid not in seat_focus:
                continue
            focus = seat_focus[cid]
            if cid in self.seat_focus and self.seat_focus[cid] == focus:
                continue
            self.seat_focus[cid] = focus
            self.frame(ui, focus)

    def frame(self, ui: ClientUI, focus: int | None) -> None:
        self.framed[ui.client.client_id] = _aspect(ui)
        try:
            self.scene.focus_client(ui.client, focus)
        except Exception:  # noqa: BLE001 - the page went away
            pass

    def forget(self, client_id: int) -> None:
        self.framed.pop(client_id, None)
        self.seat_focus.pop(client_id, None)

    def _reframe_resized(self, uis: list[ClientUI], focus: int | None) -> None:
        """An observer's canvas changed shape (it loaded, or was resized): frame it again."""
        for ui in uis:
            if ui.role is not Role.OBSERVER:
                continue
            aspect = _aspect(ui)
            if aspect is None:
                continue
            old = self.framed.get(ui.client.client_id)
            if old is None or abs(aspect - old) > 0.02:
                self.frame(ui, focus)

    def _set_black(self, black: bool, idle_text: bool) -> None:
        if self.black == black and self.idle_text == (black and idle_text):
            return
        self.black = black
        self.idle_text = black and idle_text
        srv = self.server.scene
        if black:
            srv.set_background_image(np.zeros((8, 8, 3), dtype=np.uint8), format="png")
        else:
            srv.set_background_image(None)
        if self.scene.floor is not None:
            self.scene.floor.visible = not black
        if self._idle_label is not None:
            self._idle_label.remove()
            self._idle_label = None
        if self.idle_text:
            self._idle_label = srv.add_label(
                "/idle_message",
                "No robot currently needs help",
                position=(0.0, 0.0, 1.0),
                anchor="center-center",
                font_screen_scale=2.0,
            )


class UILoop:
    """The 20 Hz loop of the participant server (its own thread)."""

    def __init__(self, app: ThriftyApp, scene: FleetScene, robots: list[Any]) -> None:
        self.app = app
        self.scene = scene
        self.view = SceneView(app.server, scene, side_view=app.cfg.side_view)
        self.poses = [PoseReader(r) for r in robots]
        self._view_sent: dict[int, int | None] = {}  # seated page -> the robot its view was told
        self._view_next: dict[int, int | None] = {}  # ... to tell next tick

    def start(self) -> UILoop:
        threading.Thread(target=self._run, name="thrifty-ui", daemon=True).start()
        return self

    def _run(self) -> None:
        period = 1.0 / UI_HZ
        next_at = time.monotonic()
        while not self.app.stopping.is_set():
            try:
                self.tick()
            except Exception:  # one bad tick must not stop the page's loop
                log.exception("UI loop error")
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_at = time.monotonic()

    def tick(self) -> None:
        app = self.app
        app.stats["ui_ticks"] += 1
        ctrl = app.controller
        if ctrl is not None:
            ctrl.tick()
        activity = app.current_activity()
        app.sync_seats(activity)  # the condition's open seats, and its operators away or not
        snap = app.snapshot(activity)
        cond = snap.condition
        # scene: poses of the robots in use
        n_used = len(cond.robots) if cond is not None else 0
        datas: list[PoseReader | None] = []
        changed = False
        for i, p in enumerate(self.poses):
            if i < n_used and p.refresh():
                datas.append(p)
                changed = True
            else:
                datas.append(None)
        if changed:
            self.scene.update(datas)
            app.stats["scene_updates"] += 1
            app.stats["last_scene_ms"] = 1000 * self.scene.last_update_seconds
        uis = app.pages()
        participant = next((ui for ui in uis if ui.client.client_id == app.participant), None)
        self.view.apply(cond, uis, participant, blackout=app.blackout, seats=self._seat_robots(snap))
        self._sync_page_view(snap)
        for ui in uis:
            try:
                ui.refresh(activity, snap)
            except Exception:  # a client that went away mid-refresh
                log.debug("refresh failed for client %s", ui.client.client_id, exc_info=True)
        bridge = app.bridge
        if bridge is not None:
            for cid, robot in self._seat_robots(snap).items():
                armed = robot is not None
                if bridge.is_armed(cid) != armed:
                    bridge.arm(cid, armed)
        if app.experimenter is not None:
            app.experimenter.refresh(snap)

    def _seat_robots(self, snap: AppSnapshot) -> dict[int, int | None]:
        """Each seated page's client id -> the robot its operator holds now (None: none). With
        one operator: the participant's page and the served robot, as in the one-person study."""
        cond = snap.condition
        out: dict[int, int | None] = {}
        pid = self.app.participant
        if pid is not None:
            out[pid] = snap.serving
        if cond is None or cond.operators <= 1:
            return out
        for seat, cid in self.app.seats.holders().items():
            if seat > 0:
                out[cid] = cond.robot_of(seat) if not cond.finished else None
        return out

    def _sync_page_view(self, snap: AppSnapshot) -> None:
        """Tell each seated page (the participant's; with several operators every seat's) which
        robot its teleop view shows (after the scene messages for that view went out): its keys
        count only for that robot, once the page has confirmed it
        (app.bridge.KeyBridge.show_view / key_hold)."""
        bridge = self.app.bridge
        if bridge is None:
            return
        seats = self._seat_robots(snap)
        for cid in list(self._view_sent):
            if cid not in seats:  # gone, or no longer seated: its next seat starts afresh
                self._view_sent.pop(cid, None)
                self._view_next.pop(cid, None)
        for cid, robot in seats.items():
            if self._view_sent.get(cid, _NONE) == robot:
                self._view_next.pop(cid, None)
                continue
            if self._view_next.get(cid, _NONE) != robot:  # one UI tick later: viser has flushed the scene
                self._view_next[cid] = robot
                continue
            try:
                bridge.show_view(cid, robot)
                self._view_sent[cid] = robot
            except Exception:  # the page is gone or not ready: tried again next tick
                log.debug("show_view failed", exc_info=True)


__all__ = ["PoseReader", "SceneView", "UILoop"]
