"""app/scene.py: mesh helpers, MuJoCo geometry extraction, pose streaming, camera presets.

Uses a viser server without browsers (the nodes are only queued) and small MJCF models; one
test builds the real peg task (~2-3 s). Run: ``.venv/bin/pytest tests/test_scene.py -x -q``.
"""

from __future__ import annotations

import socket

import mujoco
import numpy as np
import pytest

from app.scene import (
    PEG_TASK_COLORS,
    CameraPose,
    FleetLayout,
    FleetScene,
    RobotScene,
    SceneError,
    SceneOptions,
    box_mesh,
    capsule_mesh,
    collect_body_meshes,
    cylinder_mesh,
    decimate_vertex_clustering,
    geom_rgba,
    merge_duplicate_vertices,
    quat_to_matrix,
    sphere_mesh,
)


def _volume(v: np.ndarray, f: np.ndarray) -> float:
    """Signed volume (positive for outward-wound closed meshes)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def server():
    import viser

    srv = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    yield srv
    srv.stop()


# ------------------------------------------------------------------------------- primitives


def test_primitives_are_closed_outward_and_have_the_right_volume() -> None:
    v, f = box_mesh((0.1, 0.2, 0.3))
    assert v.shape == (24, 3) and f.shape == (12, 3)
    assert _volume(v, f) == pytest.approx(8 * 0.1 * 0.2 * 0.3, rel=1e-9)
    n = 24
    v, f = cylinder_mesh(0.05, 0.2, n)
    polygon_area = 0.5 * n * np.sin(2 * np.pi / n) * 0.05**2
    assert _volume(v, f) == pytest.approx(polygon_area * 0.4, rel=1e-9)
    v, f = sphere_mesh(0.5, 3)
    assert np.allclose(np.linalg.norm(v, axis=1), 0.5)
    assert _volume(v, f) == pytest.approx(4 / 3 * np.pi * 0.125, rel=0.02)
    v, f = capsule_mesh(0.1, 0.3, 3)
    expected = np.pi * 0.01 * 0.6 + 4 / 3 * np.pi * 0.001
    assert _volume(v, f) == pytest.approx(expected, rel=0.05)
    assert v[:, 2].max() == pytest.approx(0.4) and v[:, 2].min() == pytest.approx(-0.4)


def test_quat_to_matrix_matches_mujoco() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, q)
        assert np.allclose(quat_to_matrix(q), m.reshape(3, 3))


def test_merge_duplicate_vertices_welds_corners() -> None:
    v, f = box_mesh((1, 1, 1))
    soup_v = v[f.reshape(-1)]  # 36 vertices, one per face corner (like MuJoCo's meshes)
    soup_f = np.arange(36).reshape(12, 3)
    mv, mf = merge_duplicate_vertices(soup_v, soup_f)
    assert mv.shape == (8, 3) and mf.shape == (12, 3)
    assert _volume(mv, mf) == pytest.approx(8.0)
    # Degenerate and duplicate faces go, unused vertices go.
    extra_v = np.vstack([soup_v, [[9.0, 9.0, 9.0]]])
    extra_f = np.vstack([soup_f, [[0, 0, 1]], soup_f[:1], soup_f[:1, ::-1]])
    mv, mf = merge_duplicate_vertices(extra_v, extra_f)
    assert mv.shape == (8, 3) and mf.shape == (12, 3)
    with pytest.raises(SceneError, match="faces index"):
        merge_duplicate_vertices(soup_v, soup_f + 100)
    with pytest.raises(SceneError, match="shape"):
        merge_duplicate_vertices(np.zeros((3, 2)), soup_f[:1] * 0)


def test_decimation_hits_the_target_and_keeps_the_shape() -> None:
    v, f = sphere_mesh(0.3, 5)  # 20480 faces
    assert len(f) == 20480
    dv, df = decimate_vertex_clustering(v, f, 2048)
    assert 0.5 * 2048 <= len(df) <= 2048
    assert len(dv) < len(v) / 5
    r = np.linalg.norm(dv, axis=1)
    assert np.all(np.abs(r - 0.3) < 0.03)  # vertices stay near the surface
    assert _volume(dv, df) == pytest.approx(_volume(v, f), rel=0.1)  # winding kept outward
    assert np.allclose(dv.min(axis=0), v.min(axis=0), atol=0.03)
    # Already small enough: returned welded but otherwise unchanged.
    sv, sf = decimate_vertex_clustering(*box_mesh((1, 1, 1)), 100)
    assert len(sf) == 12
    with pytest.raises(SceneError):
        decimate_vertex_clustering(v, f, 0)


# --------------------------------------------------------------------------- model reading

XML = """
<mujoco>
  <asset>
    <material name="red" rgba="0.9 0.1 0.1 1"/>
    <texture name="grid" type="2d" builtin="flat" rgb1="0.2 0.4 0.6" width="8" height="8"/>
    <material name="tex" texture="grid" rgba="1 1 1 1"/>
    <mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 0.1" group="1"/>
    <geom name="wall_left_visual" type="box" size="1 1 0.01" pos="0 3 1" group="1"/>
    <body name="table" pos="0 0 0.5">
      <geom name="top" type="box" size="0.4 0.4 0.02" group="1" material="tex"/>
      <geom name="top_col" type="box" size="0.4 0.4 0.02" group="0"/>
    </body>
    <body name="arm" pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 0 1"/>
      <geom name="link_a" type="box" size="0.1 0.1 0.1" pos="0.5 0 0" group="1" material="red"/>
      <geom name="link_b" type="cylinder" size="0.05 0.1" pos="-0.5 0 0" group="1" material="red"/>
      <geom name="tip" type="sphere" size="0.05" group="1" rgba="0 1 0 1" material="red"/>
      <geom name="tet" type="mesh" mesh="tet" group="1" rgba="0 0 1 1"/>
      <geom name="ghost" type="sphere" size="0.05" group="1" rgba="1 1 1 0"/>
      <geom name="target" type="sphere" size="0.05" group="2"/>
    </body>
    <body name="ball" pos="0.2 0 0.6">
      <freejoint/>
      <geom name="ball_vis" type="capsule" size="0.03 0.05" group="1"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def small() -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = mujoco.MjModel.from_xml_string(XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _geom(m: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def test_geom_colours_follow_mujoco(small) -> None:
    m, _ = small
    assert np.allclose(geom_rgba(m, _geom(m, "link_a")), [0.9, 0.1, 0.1, 1])  # material
    assert np.allclose(geom_rgba(m, _geom(m, "tip")), [0, 1, 0, 1])  # own rgba beats material
    assert np.allclose(geom_rgba(m, _geom(m, "top"))[:3], [0.2, 0.4, 0.6], atol=0.01)  # texture


def test_collect_body_meshes_picks_visual_geoms_and_merges_by_colour(small) -> None:
    m, d = small
    bodies, stats = collect_body_meshes(m, SceneOptions(gamma=1.0, min_brightness=0))
    by_name = {b.name: b for b in bodies}
    assert set(by_name) == {"table", "arm", "ball"}  # floor, wall, world: gone
    assert by_name["table"].static and not by_name["arm"].static and not by_name["ball"].static
    arm = by_name["arm"]
    colours = sorted(p.color for p in arm.parts)
    # red box + red cylinder merged; green tip; blue mesh; the invisible ghost is skipped.
    assert colours == sorted([(229, 26, 26), (0, 255, 0), (0, 0, 255)])
    red = next(p for p in arm.parts if p.color == (229, 26, 26))
    assert len(red.geom_ids) == 2
    # Vertices are in the body frame: the box sits at x = +0.5, the cylinder at x = -0.5.
    assert red.vertices[:, 0].max() == pytest.approx(0.6, abs=1e-6)
    assert red.vertices[:, 0].min() == pytest.approx(-0.55, abs=1e-6)
    assert stats.geoms == 6 and stats.meshes == 5 and stats.bodies == 3
    assert stats.moving_bodies == 2
    # Only the table top (not its group-0 collision twin) is drawn.
    top = by_name["table"].parts[0]
    assert top.geom_ids == (_geom(m, "top"),)
    # Colour overrides by "<body>/<geom>" pattern.
    bodies, _ = collect_body_meshes(m, SceneOptions(color_overrides=((r"^ball/", (1, 2, 3)),)))
    assert next(b for b in bodies if b.name == "ball").parts[0].color == (1, 2, 3)
    with pytest.raises(SceneError, match="pattern"):
        SceneOptions(exclude_patterns=("(",))


def test_robot_scene_streams_poses_and_culls_parked_bodies(server, small) -> None:
    m, _ = small
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    scene = RobotScene(server, m, root="/t/r0", offset=(0, 2, 0), label="Robot X", data=d)
    frames = {b.name: f for b, f in zip(scene.bodies, scene._frames)}
    table_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "table")
    assert np.allclose(frames["table"].position, d.xpos[table_id])
    assert np.allclose(scene.root_frame.position, (0, 2, 0))
    assert scene.label.text == "Robot X"
    # Rotate the arm, move the ball: only the two moving bodies are sent from now on.
    d.qpos[0] = 0.7
    d.qpos[1:4] = (0.3, -0.2, 0.9)
    mujoco.mj_kinematics(m, d)
    assert scene.update(d) == 2
    arm_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "arm")
    assert np.allclose(frames["arm"].wxyz, d.xquat[arm_id])
    assert np.allclose(frames["ball"].position, (0.3, -0.2, 0.9))
    assert scene.update(d) == 0  # nothing moved: nothing sent
    d.qpos[0] = 0.7 + 1e-6  # below POS_TOL / QUAT_TOL
    mujoco.mj_kinematics(m, d)
    assert scene.update(d) == 0
    # Park the ball far away (as robosuite parks the unused nut): hidden, not sent.
    d.qpos[0] = 0.2
    d.qpos[1:4] = (10.0, 10.0, 9.0)
    mujoco.mj_kinematics(m, d)
    assert scene.update(d) == 1  # the arm
    assert frames["ball"].visible is False
    assert np.allclose(frames["ball"].position, (0.3, -0.2, 0.9))  # kept its last shown pose
    d.qpos[1:4] = (0.0, 0.0, 1.0)
    mujoco.mj_kinematics(m, d)
    scene.update(d)
    assert frames["ball"].visible is True
    scene.set_status_color((200, 30, 30))
    assert scene.status_plate.visible and tuple(scene.status_plate.color) == (200, 30, 30)
    scene.set_status_color(None)
    assert not scene.status_plate.visible
    with pytest.raises(SceneError, match="colour"):
        scene.set_status_color((300, 0, 0))
    with pytest.raises(SceneError, match="bodies"):
        other = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        scene.update(mujoco.MjData(other))
    with pytest.raises(SceneError, match="root"):
        RobotScene(server, m, root="no-slash")
    scene.remove()


def test_fast_pose_path_sends_what_the_viser_setters_send(server, small, monkeypatch) -> None:
    """RobotScene writes poses through viser's internals (skipping the setters' per-call change
    test); the messages it queues are the ones the public setters queue, and the handles read
    back what was sent."""
    m, _ = small
    api = server.scene
    rng = np.random.default_rng(5)
    poses = []
    for _ in range(6):
        d = mujoco.MjData(m)
        d.qpos[0] = rng.uniform(-1, 1)
        d.qpos[1:4] = rng.uniform(-0.5, 0.5, 3)
        mujoco.mj_kinematics(m, d)
        poses.append(d)

    def record(root: str, fast: bool) -> tuple[list[tuple], RobotScene]:
        sent: list[tuple] = []
        scene = RobotScene(server, m, root=root)
        if not fast:
            scene._poses._impls = None  # the public setters
        assert scene._poses.fast is fast
        real = api._websock_interface.queue_message

        def spy(msg):
            name = getattr(msg, "name", "")
            if name.startswith(root + "/") and type(msg).__name__ in (
                "SetPositionMessage",
                "SetOrientationMessage",
            ):
                vals = getattr(msg, "position", None) or msg.wxyz
                sent.append((type(msg).__name__, name.removeprefix(root), tuple(vals), msg.owner))
            return real(msg)

        monkeypatch.setattr(api._websock_interface, "queue_message", spy)
        for d in poses:
            scene.update(d)
        monkeypatch.setattr(api._websock_interface, "queue_message", real)
        return sent, scene

    fast, s_fast = record("/fp/fast", True)
    slow, s_slow = record("/fp/slow", False)
    assert len(fast) > 10 and fast == slow
    assert all(isinstance(v, float) for _, _, vals, _ in fast for v in vals)
    for a, b in zip(s_fast._frames, s_slow._frames):
        assert np.array_equal(a.position, b.position) and np.array_equal(a.wxyz, b.wxyz)
    arm = next(i for i, b in enumerate(s_fast.bodies) if b.name == "arm")
    arm_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "arm")
    assert np.allclose(s_fast._frames[arm].wxyz, poses[-1].xquat[arm_id])
    s_fast.remove()
    s_slow.remove()


def test_fleet_layout_and_cameras(server, small) -> None:
    m, d = small
    layout = FleetLayout(3, 1.25)
    assert [layout.offset(i)[1] for i in range(3)] == [-1.25, 0.0, 1.25]  # robot 1 on the left
    with pytest.raises(SceneError):
        layout.offset(3)
    fleet = FleetScene(server, [m, m, m], datas=[d, d, d], root="/fleet_test")
    assert [r.label.text for r in fleet.robots] == ["Robot 1", "Robot 2", "Robot 3"]
    assert fleet.update([d, None, d]) >= 0
    assert fleet.stats.bodies == 3 * fleet.robots[0].stats.bodies
    ov = fleet.overview_pose()
    pos, look = np.array(ov.position), np.array(ov.look_at)
    assert pos[0] > look[0] + 1.0 and pos[2] > look[2]  # in front (+x), above
    fwd = (look - pos) / np.linalg.norm(look - pos)
    half_hfov = np.arctan(np.tan(ov.fov / 2) * 16 / 9)
    for r in fleet.robots:  # every table centre inside the horizontal field of view
        to = r.world_table_center - pos
        ang = np.arccos(np.dot(to, fwd) / np.linalg.norm(to))
        assert ang < half_hfov * 0.9
    for i, r in enumerate(fleet.robots):
        p = fleet.robot_pose(i)
        assert p.look_at[1] == pytest.approx(r.world_table_center[1])
        assert p.position[0] > p.look_at[0]  # looks toward -x: 'w' moves away from the viewer
    with pytest.raises(SceneError):
        fleet.robot_pose(5)
    with pytest.raises(SceneError):
        fleet.update([d])
    with pytest.raises(SceneError):
        CameraPose(position=(1, 1, 1), look_at=(1, 1, 1))
    with pytest.raises(SceneError, match="labels"):
        FleetScene(server, [m], labels=["a", "b"])
    fleet.set_initial_camera()
    assert np.allclose(server.initial_camera.position, ov.position)
    for r in fleet.robots:
        r.remove()


# ------------------------------------------------------------------------------ peg task


def test_peg_task_scene_is_light_and_complete(server) -> None:
    from thrifty_core.tasks import make_task

    task = make_task("peg", seed=0)
    try:
        task.reset(seed=0)
        opts = SceneOptions(color_overrides=PEG_TASK_COLORS)
        scene = RobotScene(server, task.model, root="/peg_test", options=opts, data=task.data)
        names = {b.name for b in scene.bodies}
        assert {"table", "peg1", "peg2", "RoundNut_main", "robot0_upper_arm_link"} <= names
        assert "gripper0_right_left_inner_finger" in names
        assert "world" not in names  # floor and walls are skipped
        s = scene.stats
        assert s.vertices_raw > 300_000  # ~390k raw in robosuite 1.5.2
        assert s.vertices_sent < 30_000 and s.vertices_sent < s.vertices_raw / 10
        assert s.moving_bodies == 15  # 6 arm links + 7 gripper bodies + the two nuts
        frames = {b.name: f for b, f in zip(scene.bodies, scene._frames)}
        assert frames["SquareNut_main"].visible is False  # parked at (10, 10, 9)
        assert frames["RoundNut_main"].visible is True
        nut = next(b for b in scene.bodies if b.name == "RoundNut_main")
        assert nut.parts[0].color == (222, 120, 40)
        # Stepping the robot moves the gripper frame to the new pose.
        task.step(np.array([0.0, 0.0, 1.0, 0.0, -1.0]))
        scene.update(task.data)
        hand = mujoco.mj_name2id(task.model, mujoco.mjtObj.mjOBJ_BODY, "robot0_wrist_3_link")
        assert np.allclose(frames["robot0_wrist_3_link"].position, task.data.xpos[hand])
        scene.remove()
    finally:
        task.close()
