"""The fleet scene: :class:`RobotScene` (one model's meshes under a root frame, its label and
status plate, pose streaming) and :class:`FleetScene` (N robots side by side, lights, the
side view, camera presets per robot and for the overview).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from app.scene.cameras import CameraPose, apply_camera, fit_distance
from app.scene.geometry import SceneOptions, SceneStats, collect_body_meshes
from app.scene.meshes import Rgb, SceneError, box_mesh, quat_to_matrix


def _vec3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


class _PoseWriter:
    """Sends frame poses the way viser's ``position``/``wxyz`` setters do, minus their per-call
    cast and ``np.allclose`` change test (~60 % of an update's cost for 10 robots; the caller has
    already decided, vectorised, what changed). It keeps each handle's stored pose in step, so
    ``frame.position`` reads what was sent. It needs viser's internals (``_impl``, the scene's
    owner-stamping ``_queue_scene_message``; viser is pinned exactly): where they are missing
    it falls back to the public setters (tests/test_scene.py checks both paths send the same).
    """

    def __init__(self, frames: Sequence[Any]) -> None:
        self._frames = list(frames)
        self._impls: list[Any] | None
        self._queue: Any = None
        try:
            from viser import _messages

            self._impls = [f._impl for f in self._frames]
            if self._impls:
                self._queue = self._impls[0].api._queue_scene_message
            self._pos_msg = _messages.SetPositionMessage
            self._quat_msg = _messages.SetOrientationMessage
            for impl in self._impls:
                if (
                    impl.position.shape != (3,)
                    or impl.wxyz.shape != (4,)
                    or impl.api is not self._impls[0].api
                ):
                    raise AttributeError("unexpected handle layout")
        except (AttributeError, ImportError):
            self._impls = None

    @property
    def fast(self) -> bool:
        return self._impls is not None

    def position(self, k: int, p: np.ndarray, public: bool = False) -> None:
        if public or self._impls is None:
            self._frames[k].position = p
            return
        impl = self._impls[k]
        v = (float(p[0]), float(p[1]), float(p[2]))
        impl.position[:] = v
        self._queue(self._pos_msg(impl.name, v))

    def wxyz(self, k: int, q: np.ndarray, public: bool = False) -> None:
        if public or self._impls is None:
            self._frames[k].wxyz = q
            return
        impl = self._impls[k]
        v = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        impl.wxyz[:] = v
        self._queue(self._quat_msg(impl.name, v))


class RobotScene:
    """The meshes of one MuJoCo model under one root frame.

    ``server`` is a ``viser.ViserServer`` (or anything with ``.scene``); the nodes go to every
    client. ``offset`` places the model's world origin in the viser world.
    """

    # Table top centre in robosuite's arena (world frame of the model), for labels and cameras.
    TABLE_CENTER = (0.0, 0.0, 0.8)
    # Pose changes smaller than this are not sent (metres; quaternion components).
    POS_TOL = 2e-5
    QUAT_TOL = 2e-5

    def __init__(
        self,
        server: Any,
        model: Any,
        *,
        root: str = "/robots/r0",
        offset: Sequence[float] = (0.0, 0.0, 0.0),
        label: str | None = None,
        options: SceneOptions | None = None,
        data: Any = None,
        table_center: Sequence[float] | None = None,
        wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
        visible: bool = True,
    ) -> None:
        t0 = time.perf_counter()
        if not root.startswith("/") or root.endswith("/") or len(root) < 2:
            raise SceneError(f"scene root must look like '/name', got {root!r}")
        off = np.asarray(offset, dtype=np.float64)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise SceneError(f"offset must be 3 finite numbers, got {offset!r}")
        self.options = options or SceneOptions()
        self.model = model
        self.root = root
        self.offset = off
        self.table_center = np.asarray(table_center or self.TABLE_CENTER, dtype=np.float64)
        scene = server.scene
        self._scene = scene
        self.bodies, self.stats = collect_body_meshes(model, self.options)
        self.root_frame = scene.add_frame(
            root,
            show_axes=False,
            position=tuple(off),
            wxyz=tuple(float(v) for v in wxyz),
            visible=bool(visible),
        )
        self._body_ids = np.array([b.body_id for b in self.bodies], dtype=np.int64)
        self._frames = []
        self._meshes = []
        for b in self.bodies:
            frame = scene.add_frame(f"{root}/b{b.body_id}", show_axes=False)
            self._frames.append(frame)
            for k, part in enumerate(b.parts):
                self._meshes.append(
                    scene.add_mesh_simple(
                        f"{root}/b{b.body_id}/m{k}",
                        part.vertices,
                        part.faces,
                        color=part.color,
                        opacity=part.opacity,
                        flat_shading=False,
                        side="double" if part.double_sided else "front",
                        cast_shadow=False,
                        receive_shadow=False,
                    )
                )
        self._poses = _PoseWriter(self._frames)
        self._static = np.array([b.static for b in self.bodies], dtype=bool)
        self._moving_idx = np.flatnonzero(~self._static)
        self._visible = np.ones(len(self.bodies), dtype=bool)
        self._last_pos = np.full((len(self.bodies), 3), np.nan)
        self._last_quat = np.full((len(self.bodies), 4), np.nan)
        self._sent_static = False
        top = self.table_center
        self.label = scene.add_label(
            f"{root}/label",
            label if label is not None else root.rsplit("/", 1)[-1],
            position=(float(top[0]), float(top[1]), float(top[2]) + 0.85),
            anchor="bottom-center",
            font_screen_scale=1.3,
        )
        # Status plate along the table's front (+x) edge: the app colours it (e.g. "needs help").
        plate_v, plate_f = box_mesh((0.012, 0.40, 0.03))
        self.status_plate = scene.add_mesh_simple(
            f"{root}/status",
            plate_v.astype(np.float32),
            plate_f.astype(np.uint32),
            color=(120, 120, 120),
            position=(float(top[0]) + 0.412, float(top[1]), float(top[2]) - 0.03),
            cast_shadow=False,
            receive_shadow=False,
            visible=False,
        )
        if data is not None:
            self.update(data)
        self.stats.build_seconds = time.perf_counter() - t0

    # -------------------------------------------------------------- status hooks
    def set_label(self, text: str) -> None:
        """Replace the text above the robot (e.g. "Robot 2 - needs help")."""
        self.label.text = str(text)

    def set_status_color(self, color: Rgb | None) -> None:
        """Show the status plate in ``color`` (RGB 0..255), or hide it with None."""
        if color is None:
            self.status_plate.visible = False
            return
        rgb = tuple(int(c) for c in color)
        if len(rgb) != 3 or any(c < 0 or c > 255 for c in rgb):
            raise SceneError(f"status colour must be three integers 0..255, got {color!r}")
        self.status_plate.color = rgb
        self.status_plate.visible = True

    @property
    def world_table_center(self) -> np.ndarray:
        """The table-top centre in viser's world frame."""
        return self.table_center + self.offset

    # -------------------------------------------------------------- streaming
    def update(self, data: Any) -> int:
        """Copy body poses from ``data`` (a ``mujoco.MjData`` of this model). Returns frames sent.

        Only bodies that moved by more than ``POS_TOL`` / ``QUAT_TOL`` since the last message are
        sent; bodies welded to the world only on the first call. Call inside ``server.atomic()``
        to group the messages (``FleetScene.update`` does).
        """
        xpos = np.asarray(data.xpos)
        xquat = np.asarray(data.xquat)
        if xpos.shape[0] != int(self.model.nbody):
            raise SceneError(f"data has {xpos.shape[0]} bodies but the scene's model has {self.model.nbody}")
        first = not self._sent_static
        idx = np.arange(len(self.bodies)) if first else self._moving_idx
        self._sent_static = True
        # the first call goes through the public setters: they skip poses a handle already
        # holds (a default identity quaternion); later calls send what the test below found moved
        if len(idx) == 0:
            return 0
        ids = self._body_ids[idx]
        pos = xpos[ids]
        quat = xquat[ids]
        visible = np.linalg.norm(pos, axis=1) <= self.options.cull_radius
        # Vectorised change test first: viser's per-setter check (np.allclose) costs ~40 us, and
        # resting bodies (idle robots, the nut on the table) need no message at all.
        last_p, last_q = self._last_pos[idx], self._last_quat[idx]
        dq = np.minimum(np.abs(quat - last_q).max(axis=1), np.abs(quat + last_q).max(axis=1))
        pos_changed = ~(np.abs(pos - last_p).max(axis=1) <= self.POS_TOL)
        quat_changed = ~(dq <= self.QUAT_TOL)
        sent = 0
        for j in np.flatnonzero(pos_changed | quat_changed | (visible != self._visible[idx])):
            k = int(idx[j])
            frame = self._frames[k]
            if visible[j] != self._visible[k]:
                frame.visible = bool(visible[j])
                self._visible[k] = visible[j]
            if not visible[j]:
                continue
            if pos_changed[j]:
                self._poses.position(k, pos[j], public=first)
                self._last_pos[k] = pos[j]
            if quat_changed[j]:
                self._poses.wxyz(k, quat[j], public=first)
                self._last_quat[k] = quat[j]
            sent += 1
        return sent

    def remove(self) -> None:
        """Remove every node of this robot from the scene."""
        self.root_frame.remove()


@dataclass(frozen=True)
class FleetLayout:
    """Where robot i stands: ``y = (i - (n - 1) / 2) * spacing`` (robot 1 on the viewer's left)."""

    n: int
    spacing: float = 1.25

    def offset(self, i: int) -> tuple[float, float, float]:
        if not 0 <= i < self.n:
            raise SceneError(f"robot index must be in 0..{self.n - 1}, got {i}")
        return (0.0, (i - (self.n - 1) / 2.0) * self.spacing, 0.0)


class FleetScene:
    """N robots side by side, a floor grid, lights, labels, and camera presets.

    ``models`` are the tasks' ``mujoco.MjModel`` objects (``task.model``); pass the matching
    ``task.data`` objects to :meth:`update`.
    """

    def __init__(
        self,
        server: Any,
        models: Sequence[Any],
        *,
        spacing: float = 1.25,
        labels: Sequence[str] | None = None,
        options: SceneOptions | None = None,
        datas: Sequence[Any] | None = None,
        root: str = "/robots",
        lights: bool = True,
        floor: bool = True,
        side_view: bool = False,
    ) -> None:
        if len(models) == 0:
            raise SceneError("a fleet scene needs at least one model")
        if not spacing > 0:
            raise SceneError(f"spacing must be positive, got {spacing}")
        if labels is not None and len(labels) != len(models):
            raise SceneError(f"got {len(labels)} labels for {len(models)} robots")
        if datas is not None and len(datas) != len(models):
            raise SceneError(f"got {len(datas)} data objects for {len(models)} robots")
        self.server = server
        self.layout = FleetLayout(len(models), float(spacing))
        self._lock = threading.Lock()
        if lights:
            self._add_lights()
        self.floor = None
        if floor:
            width = self.layout.n * spacing + 2.0
            self.floor = server.scene.add_grid(
                f"{root}_floor",
                width=width,
                height=3.0,
                cell_size=0.25,
                section_size=1.0,
                cell_color=(205, 205, 210),
                section_color=(170, 170, 180),
                plane_color=(232, 232, 236),
                plane_opacity=1.0,
                shadow_opacity=0.0,
                position=(-0.2, 0.0, 0.0),
            )
        self.robots: list[RobotScene] = []
        for i, model in enumerate(models):
            self.robots.append(
                RobotScene(
                    server,
                    model,
                    root=f"{root}/r{i}",
                    offset=self.layout.offset(i),
                    label=labels[i] if labels is not None else f"Robot {i + 1}",
                    options=options,
                    data=None if datas is None else datas[i],
                )
            )
        self.last_update_seconds = 0.0
        self._last_data: list[Any | None] = [None] * len(models) if datas is None else list(datas)
        # The teleop view's second viewpoint: one more copy of the model, turned so the camera
        # sees the served robot's right (+y) side, mirroring that robot's poses (show_side).
        self.side: RobotScene | None = None
        self.side_robot: int | None = None
        if side_view:
            opts = options or SceneOptions()
            # the arm, gripper, table top, pegs and nut; not the pedestal nor the table legs
            opts = replace(opts, exclude_patterns=opts.exclude_patterns + self.SIDE_EXCLUDE)
            self.side = RobotScene(
                server, models[0], root=f"{root}_side", label="Side view", options=opts, visible=False
            )
            # a pale backdrop behind it (its -y side) frames it like a picture-in-picture
            cx, cz = self.SIDE_ANCHOR[0], self.SIDE_ANCHOR[2]
            bv, bf = box_mesh((0.66, 0.01, 0.56))
            self.side_backdrop = server.scene.add_mesh_simple(
                f"{root}_side/backdrop",
                bv.astype(np.float32),
                bf.astype(np.uint32),
                color=(206, 216, 228),
                position=(cx, -0.55, cz),
                cast_shadow=False,
                receive_shadow=False,
            )

    # Where the side view sits in the teleop camera's picture: its table centre at these
    # fractions of the half width / half height right of / above the centre, this many times
    # farther than the served robot (so it looks smaller, like a picture-in-picture). It is
    # turned about z so that its right (+y) side faces the camera: depth in the front view
    # (x: W/S) is left/right in the side view (W moves the gripper to the right).
    SIDE_SCREEN = (0.55, 0.47)
    SIDE_DEPTH = 2.55
    SIDE_ANCHOR = (-0.12, 0.0, 1.2)  # the side view's centre in its model frame (table to arm)
    SIDE_EXCLUDE = (r"^fixed_mount", r"^mount", r"^table/.*leg")

    def _add_lights(self) -> None:
        scene = self.server.scene
        scene.configure_default_lights(enabled=False, cast_shadow=False)
        scene.add_light_hemisphere(
            "/lights/sky", sky_color=(255, 255, 255), ground_color=(120, 115, 110), intensity=1.6
        )
        # Key light from the front-left-top, fill from the front-right, rim from behind.
        for name, direction, intensity in (
            ("key", (1.0, -0.6, 1.6), 1.8),
            ("fill", (1.0, 0.9, 0.6), 0.8),
            ("rim", (-1.0, 0.2, 1.0), 0.6),
        ):
            d = np.asarray(direction, dtype=np.float64)
            scene.add_light_directional(
                f"/lights/{name}",
                intensity=intensity,
                position=tuple(3.0 * d / np.linalg.norm(d)),
                cast_shadow=False,
            )

    # -------------------------------------------------------------- streaming
    def update(self, datas: Sequence[Any | None]) -> float:
        """Send body poses of every robot whose data is not None, atomically. Returns seconds."""
        if len(datas) != len(self.robots):
            raise SceneError(f"got {len(datas)} data objects for {len(self.robots)} robots")
        t0 = time.perf_counter()
        with self._lock, self.server.atomic():
            for i, (robot, data) in enumerate(zip(self.robots, datas)):
                if data is not None:
                    robot.update(data)
                    self._last_data[i] = data
            side = self.side_robot
            if self.side is not None and side is not None and datas[side] is not None:
                self.side.update(datas[side])
        self.last_update_seconds = time.perf_counter() - t0
        return self.last_update_seconds

    @property
    def stats(self) -> SceneStats:
        """Totals over all robots."""
        total = SceneStats()
        for r in self.robots:
            for name in total.__dataclass_fields__:
                setattr(total, name, getattr(total, name) + getattr(r.stats, name))
        return total

    # -------------------------------------------------------------- cameras
    def overview_pose(self, fov: float = 0.9, aspect: float = 16.0 / 9.0) -> CameraPose:
        """In front of the fleet (+x), a little above the tables, every robot in view and as
        large as the canvas allows (for a canvas of the given width/height ``aspect``): the
        closest camera, on a fixed viewing direction, that has every robot's table, base and
        arm inside the picture."""
        n = self.layout.n
        half_y = (n - 1) / 2.0 * self.layout.spacing + 0.45  # outer tables' edges
        aspect = float(min(max(aspect, 0.4), 3.0)) if np.isfinite(aspect) else 16.0 / 9.0
        target = np.array([-0.15, 0.0, 1.05])
        el = 0.38  # radians above the horizon
        back = np.array([np.cos(el), 0.0, np.sin(el)])
        corners = np.array(
            [[x, y, z] for x in (-0.75, 0.45) for y in (-half_y, half_y) for z in (0.55, 1.75)]
        )
        dist = fit_distance(target, back, fov, aspect, corners, margin=0.94)
        return CameraPose(position=_vec3(target + dist * back), look_at=_vec3(target), fov=fov)

    def robot_pose(self, i: int, fov: float = 0.8, aspect: float = 16.0 / 9.0) -> CameraPose:
        """Close behind-the-table view of robot ``i`` (for the teleoperated robot); farther
        back on narrow canvases so the whole table stays in view."""
        c = self.robots[i].world_table_center if 0 <= i < len(self.robots) else None
        if c is None:
            raise SceneError(f"robot index must be in 0..{len(self.robots) - 1}, got {i}")
        # Close to robosuite's "frontview" camera (pos (1.6, 0, 1.45), looking at the table).
        target = (float(c[0]) - 0.1, float(c[1]), float(c[2]) + 0.15)
        aspect = float(min(max(aspect, 0.4), 3.0))
        dist = max(1.45, 0.7 / (np.tan(fov / 2.0) * aspect))
        return CameraPose(
            position=(target[0] + dist, target[1], target[2] + 0.6 * dist / 1.45), look_at=target, fov=fov
        )

    def side_pose(
        self, i: int, aspect: float = 16.0 / 9.0
    ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """Position and orientation (wxyz) of the side view's root when robot ``i`` is in the
        teleop view: up and to the right of it in the teleop camera's picture
        (:attr:`SIDE_SCREEN`), farther away, its +y side facing the camera."""
        pose = self.robot_pose(i, aspect=aspect)
        p, t = np.asarray(pose.position, float), np.asarray(pose.look_at, float)
        fwd = (t - p) / np.linalg.norm(t - p)
        right = np.cross(fwd, (0.0, 0.0, 1.0))
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        aspect = float(min(max(aspect, 0.4), 3.0)) if np.isfinite(aspect) else 16.0 / 9.0
        half_h = np.tan((pose.fov or 0.8) / 2.0)
        d = self.SIDE_DEPTH * float(np.linalg.norm(t - p))
        su, sv = self.SIDE_SCREEN
        centre = p + d * (fwd + su * half_h * aspect * right + sv * half_h * up)
        # yaw: the model's +y axis points at the camera (seen level, from the side)
        to_cam = p - centre
        yaw = float(np.arctan2(to_cam[1], to_cam[0])) - np.pi / 2.0
        wxyz = (float(np.cos(yaw / 2.0)), 0.0, 0.0, float(np.sin(yaw / 2.0)))
        anchor = quat_to_matrix(np.asarray(wxyz)) @ np.asarray(self.SIDE_ANCHOR, float)
        return _vec3(centre - anchor), wxyz

    def show_side(self, robot: int | None, aspect: float = 16.0 / 9.0) -> None:
        """Show the side view of robot ``robot`` (0-based) beside the teleop view, or hide it."""
        if self.side is None:
            return
        if robot is not None and not 0 <= robot < len(self.robots):
            raise SceneError(f"robot index must be in 0..{len(self.robots) - 1}, got {robot}")
        with self._lock, self.server.atomic():
            self.side_robot = robot
            if robot is None:
                self.side.root_frame.visible = False
                return
            self.side.root_frame.position, self.side.root_frame.wxyz = self.side_pose(robot, aspect)
            self.side.set_label(f"Robot {robot + 1} · side view")
            last = self._last_data[robot]
            if last is not None and getattr(last, "xpos", None) is not None:
                self.side.update(last)
            self.side.root_frame.visible = True

    def set_initial_camera(self) -> None:
        """Make the overview the camera of new clients and of the page's "Reset View"."""
        apply_camera(self.server.initial_camera, self.overview_pose())

    def focus_client(self, client: Any, robot: int | None) -> None:
        """Point one client's camera at robot ``robot`` (0-based), or back at the overview."""
        try:
            aspect = float(client.camera.aspect)
        except Exception:  # noqa: BLE001 - the page has not reported its canvas yet
            aspect = 16.0 / 9.0
        pose = self.overview_pose(aspect=aspect) if robot is None else self.robot_pose(robot, aspect=aspect)
        with client.atomic():
            apply_camera(client.camera, pose)


__all__ = ["FleetLayout", "FleetScene", "RobotScene"]
