"""Keys carry the robot the page showed; the teleop view's second viewpoint; observer and
human-gated views (issue 10, items 4 and 6).

Unit part (no browser): ``Fleet.shown_key`` applies a key only to the robot the page showed
while it is the served robot, and records ``key_dropped`` otherwise; ``KeyBridge.key_hold``
holds keys off until the page confirmed the current view, plus the lockout.

Browser part (real Chromium, real viser, real robosuite workers, demo mode with forced
"always ask, cede after one step" ThriftyDAgger thresholds): the bridge's ``view`` messages are
held back in the page's websocket (Playwright ``route_web_socket``) so that the page still shows
robot A after the server switched to robot B, deterministically.
"""

from __future__ import annotations

import json
import shutil
import time
from types import SimpleNamespace

import numpy as np
import pytest
from fakes import FakeTask, ScriptedController
from waiting import (
    free_port,
    headless_chromium,
    policy_cache,
    running_app,
    shot,
    tiny_prepare,
    wait_for,
    wait_participant_bridge,
)

from app.bridge import KeyBridge, KeyEvent
from thrifty_core.events import Emitter, FakeClock, ListSink
from thrifty_core.fleet import Fleet, LocalBackend, Mode

CHROMIUM = shutil.which("chromium")
ALWAYS_ASK_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": 1e9, "beta_r": 2.0}
VIEWPORT = {"width": 1400, "height": 850}


# ----------------------------------------------------------------------------- unit: the fleet
def _fleet_with_two_waiting():
    clock, sink = FakeClock(), ListSink()
    fleet = Fleet(3, ScriptedController(cede_after=1), Emitter(sink, clock), steps=200)
    tasks = [FakeTask(horizon=50) for _ in range(3)]
    backend = LocalBackend(tasks)
    backend.execute(fleet, fleet.start())
    for i in (0, 1):  # robots 0 and 1 ask at once (FIFO: 0 first)
        tasks[i].start = 0.3
        fleet.robots[i].obs = tasks[i].reset()
    for _ in range(3):
        backend.execute(fleet, fleet.tick())
        clock.advance(1.0)
    assert fleet.serving == 0 and fleet.queue.robots() == [1]
    return fleet, backend, sink


def test_the_fleet_applies_a_key_only_to_the_shown_robot_while_it_is_served():
    fleet, backend, sink = _fleet_with_two_waiting()
    # the page shows robot 0, robot 0 is served: applied, and the key_press says what was shown
    cmds, outcome = fleet.shown_key(0, "s")
    assert outcome == "ok" and [c.robot for c in cmds] == [0]
    press = sink.of_type("key_press")[-1]
    assert press.robot == 0 and press.data["accepted"] and press.data["shown"] == 0
    backend.execute(fleet, cmds)  # one step: robot 0 cedes, robot 1 is served
    assert fleet.serving == 1 and fleet.robots[0].mode is Mode.AUTONOMOUS
    n_human = len(sink.of_type("human_action"))
    # the page still shows robot 0: dropped, recorded with shown vs served
    cmds, outcome = fleet.shown_key(0, "r", view=7)
    assert (cmds, outcome) == ([], "dropped")
    drop = sink.of_type("key_dropped")[-1]
    assert drop.robot == 0 and drop.data == {
        "key": "r",
        "shown": 0,
        "served": 1,
        "why": "robot not shown",
        "view": 7,
    }
    # shown robot 1 but the app holds the key (not confirmed / lockout): dropped too
    cmds, outcome = fleet.shown_key(1, "r", hold="lockout")
    assert outcome == "dropped" and sink.of_type("key_dropped")[-1].data["why"] == "lockout"
    assert sink.of_type("key_dropped")[-1].data["served"] == 1
    # nothing shown, something served: dropped; nothing shown, nothing served: refused key_press
    assert fleet.shown_key(None, "r")[1] == "dropped"
    assert len(sink.of_type("human_action")) == n_human  # none of them moved a robot
    cmds, outcome = fleet.shown_key(1, "r")
    assert outcome == "ok" and [c.robot for c in cmds] == [1]
    backend.execute(fleet, cmds)
    assert [e.robot for e in sink.of_type("human_action")][-1] == 1
    # every applied key went to the robot its page showed
    assert all(e.data["shown"] == e.robot for e in sink.of_type("key_press") if e.data.get("accepted"))


def test_a_key_with_nothing_shown_and_nothing_served_is_a_refused_key_press():
    clock, sink = FakeClock(), ListSink()
    fleet = Fleet(2, ScriptedController(), Emitter(sink, clock), steps=10)
    LocalBackend([FakeTask(), FakeTask()]).execute(fleet, fleet.start())
    assert fleet.shown_key(None, "w") == ([], "no robot under human control")
    assert sink.of_type("key_dropped") == []
    assert sink.of_type("key_press")[-1].data["accepted"] is False
    # a page that still shows robot 1 after it was handed back: dropped (served None)
    assert fleet.shown_key(1, "w")[1] == "dropped"
    assert sink.of_type("key_dropped")[-1].data["served"] is None


# ----------------------------------------------------------------------------- unit: the bridge
def _ev(shown, view) -> KeyEvent:
    return KeyEvent(
        client_id=5,
        key="w",
        down=True,
        repeat=False,
        synthetic=False,
        seq=1,
        client_time_ms=0.0,
        received_time=0.0,
        shown_robot=shown,
        view=view,
    )


def test_the_bridge_holds_keys_until_the_page_confirms_the_view_plus_the_lockout():
    from websockets.sync.client import connect

    bridge = KeyBridge(None, lockout_s=0.3, lock_camera_keys=True)
    try:
        tok = bridge.issue_token(5)
        assert bridge.key_hold(5, _ev(None, None)) == "no teleop view"
        v1 = bridge.show_view(5, 2)  # before the page connects: replayed after hello
        with connect(f"ws://127.0.0.1:{bridge.port}/ws?token={tok}", open_timeout=5) as ws:
            hello = json.loads(ws.recv(timeout=5))
            assert hello["t"] == "hello" and hello["camera_locked"] is True
            assert json.loads(ws.recv(timeout=5)) == {"t": "view", "robot": 2, "v": v1}
            assert bridge.key_hold(5, _ev(2, v1)) == "view not confirmed"
            # a wrong or stale confirmation does not count
            ws.send(json.dumps({"t": "view_ack", "v": v1, "rb": 1, "s": 1, "ts": 0}))
            ws.send(json.dumps({"t": "view_ack", "v": v1 + 5, "rb": 2, "s": 2, "ts": 0}))
            ws.send(json.dumps({"t": "view_ack", "v": v1, "rb": 2, "s": 3, "ts": 0}))
            wait_for(lambda: bridge.page(5).view_acked == v1, 5, "the confirmation")
            assert bridge.stats.view_acks == 1
            acked = bridge.page(5).view_acked_at
            assert bridge.key_hold(5, _ev(2, v1), now=acked + 0.1) == "lockout"
            assert bridge.key_hold(5, _ev(1, v1), now=acked + 1.0) == "robot not shown"
            assert bridge.key_hold(5, _ev(2, v1 - 1), now=acked + 1.0) == "view not confirmed"
            assert bridge.key_hold(5, _ev(2, v1), now=acked + 0.31) is None
            # the page hears "ready" once the lockout is over
            assert json.loads(ws.recv(timeout=5)) == {"t": "ready", "v": v1}
            # the served robot changes: keys of the old view are held again at once
            v2 = bridge.show_view(5, 0)
            assert json.loads(ws.recv(timeout=5)) == {"t": "view", "robot": 0, "v": v2}
            assert bridge.key_hold(5, _ev(2, v1), now=acked + 10) == "view not confirmed"
            bridge.tell_dropped(5, 0, 2)
            assert json.loads(ws.recv(timeout=5)) == {"t": "dropped", "served": 0, "shown": 2}
    finally:
        bridge.close()


# ----------------------------------------------------------------------------- unit: the scene
SMALL_XML = """<mujoco><worldbody>
  <body name="base" pos="0 0 0.8"><geom type="box" size="0.4 0.4 0.02" group="1"/></body>
  <body name="arm" pos="-0.5 0 1.0"><joint type="slide" axis="1 0 0"/>
    <geom type="capsule" fromto="0 0 0 0.3 0 0.2" size="0.03" group="1"/></body>
</worldbody></mujoco>"""


@pytest.fixture()
def viser_server():
    import viser

    srv = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield srv
    srv.stop()


def test_the_side_view_mirrors_the_served_robot_and_faces_the_camera(viser_server):
    import mujoco

    from app.scene import FleetScene

    m = mujoco.MjModel.from_xml_string(SMALL_XML)
    datas = [mujoco.MjData(m) for _ in range(3)]
    for k, d in enumerate(datas):
        d.qpos[0] = 0.05 * k
        mujoco.mj_forward(m, d)
    fleet = FleetScene(viser_server, [m] * 3, root="/t_side", side_view=True)
    assert fleet.side is not None and not fleet.side.root_frame.visible
    fleet.update(datas)
    for robot in (2, 0):
        fleet.show_side(robot, aspect=0.8)
        assert fleet.side.root_frame.visible and fleet.side_robot == robot
        assert fleet.side.label.text == f"Robot {robot + 1} · side view"
        arm = int(np.flatnonzero([b.body_id == 2 for b in fleet.side.bodies])[0])
        assert fleet.side._last_pos[arm][0] == pytest.approx(-0.5 + 0.05 * robot)  # its robot's pose
        # the copy's +y axis points (level) at the teleop camera: a view from the side
        cam = fleet.robot_pose(robot, aspect=0.8)
        from app.scene import quat_to_matrix

        y_axis = quat_to_matrix(np.asarray(fleet.side.root_frame.wxyz)) @ np.array([0.0, 1.0, 0.0])
        centre = np.asarray(fleet.side.root_frame.position) + fleet.side.table_center
        to_cam = np.asarray(cam.position) - centre
        to_cam[2] = 0.0
        assert y_axis @ to_cam / np.linalg.norm(to_cam) > 0.999
        # ... inside the picture, up and to the right of the served robot, and farther away
        u, v = _project(
            SimpleNamespace(
                position=cam.position, look_at=cam.look_at, up_direction=(0, 0, 1), fov=cam.fov, aspect=0.8
            ),
            centre,
        )
        assert 0.2 < u < 0.8 and 0.2 < v < 0.8
    datas[0].qpos[0] = 0.2
    mujoco.mj_forward(m, datas[0])
    fleet.update([datas[0], None, None])  # the served robot moves: so does its side view
    assert fleet.side._last_pos[arm][0] == pytest.approx(-0.3)
    fleet.show_side(None)
    assert not fleet.side.root_frame.visible and fleet.side_robot is None


@pytest.mark.parametrize("aspect", [0.8, 1.22, 1.78])
def test_the_overview_makes_the_robots_large(viser_server, aspect):
    import mujoco

    from app.scene import FleetScene

    m = mujoco.MjModel.from_xml_string(SMALL_XML)
    fleet = FleetScene(viser_server, [m] * 3, root=f"/t_ov{int(aspect * 100)}")
    pose = fleet.overview_pose(aspect=aspect)
    cam = SimpleNamespace(
        position=pose.position, look_at=pose.look_at, up_direction=(0, 0, 1), fov=pose.fov, aspect=aspect
    )
    pts = [
        r.world_table_center + np.array([dx, dy, dz])
        for r in fleet.robots
        for dx in (-0.4, 0.4)
        for dy in (-0.4, 0.4)
        for dz in (0.0, 0.85)
    ]
    uv = np.array([_project(cam, p) for p in pts])
    assert np.all(np.abs(uv) < 1.0)  # every table and arm in the picture
    width = uv[:, 0].max() - uv[:, 0].min()
    assert width > (1.5 if aspect < 1.5 else 0.9), width  # and large


# ----------------------------------------------------------------------------- browser
@pytest.fixture(scope="module")
def app():
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from app.server import ServeConfig

    cfg = ServeConfig(
        demo=True,
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=2.0,
        blackout=True,
        key_lockout_s=0.3,
        prepare=tiny_prepare(),
        threshold_overrides={"thrifty": ALWAYS_ASK_CEDE},
    )
    yield from running_app(cfg)


class ViewGate:
    """Holds the bridge's "view" messages back on their way to the page while ``on``.

    The route's callback runs in Playwright's (sync API) dispatcher: while a test waits, it
    pumps Playwright (``wait_pg``) so the server's other frames keep flowing to the page."""

    def __init__(self) -> None:
        self.on = False
        self.held: list[tuple[object, str]] = []
        self.routes: list[object] = []

    def handler(self, ws) -> None:
        server = ws.connect_to_server()
        self.routes.append(ws)

        def from_server(msg):
            if self.on and isinstance(msg, str) and json.loads(msg).get("t") == "view":
                self.held.append((ws, msg))
                return
            ws.send(msg)

        server.on_message(from_server)  # page -> server frames go through untouched

    def release(self) -> None:
        self.on = False
        held, self.held = self.held, []
        for ws, msg in held:
            ws.send(msg)


@pytest.fixture(scope="module")
def browser(app):
    yield from headless_chromium()


@pytest.fixture(scope="module")
def page(app, browser):
    gate = ViewGate()
    pg = browser.new_page(viewport=VIEWPORT)
    port = app.bridge.port
    pg.route_web_socket(lambda url: f":{port}/ws?token=" in url, gate.handler)
    pg.goto(f"http://127.0.0.1:{app.cfg.port}")
    pg.wait_for_selector("[data-testid=teleop-banner]", timeout=60_000)
    wait_participant_bridge(app)
    pg.gate = gate
    yield pg
    pg.close()


def wait_pg(page, cond, timeout=30.0, what="condition"):
    """``wait_for`` that keeps Playwright's dispatcher running (the routed bridge socket)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        page.wait_for_timeout(100)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def events(app, *types):
    return [e for e in app.controller.sink.events if e.type in types]


def shown_on_page(page):
    """The robot the page's bridge says it shows, and whether its keys count."""
    return page.evaluate(
        "[window.__thriftyBridge.state.shownRobot, document.body.dataset.thriftyKeys,"
        " document.body.dataset.thriftyArmed]"
    )


def _ready_for(app, page, robot: int) -> None:
    # a fresh page renders its first 3D frames in software: on 2 loaded cores its script may
    # confirm the view only after ~18 s (measured, before and after the app's split), so wait longer
    wait_for(lambda: shown_on_page(page) == [robot, "1", "1"], 60, f"the page to show robot {robot + 1}")


@pytest.mark.browser
def test_the_teleop_view_has_a_side_view_of_the_served_robot(app, page):
    cond = app.controller.activity.condition
    served = wait_for(lambda: cond.snapshot().serving is not None and cond.snapshot().serving + 1, 60) - 1
    _ready_for(app, page, served)
    side = app.scene.side
    assert side is not None
    wait_for(lambda: app.scene.side_robot == served and side.root_frame.visible, 10, "the side view")
    assert side.label.text == f"Robot {served + 1} · side view"
    # the side view mirrors the served robot's bodies (same poses in its own, turned frame)
    rs = app.scene.robots[served]

    def same_poses():
        shown = side._visible[side._moving_idx] & rs._visible[rs._moving_idx]
        a, b = side._last_pos[side._moving_idx][shown], rs._last_pos[rs._moving_idx][shown]
        return len(a) > 5 and np.allclose(a, b, atol=1e-4)

    wait_for(same_poses, 10, "the side view's poses")
    # it stands up and to the right of the served robot, inside the participant's camera picture
    client = app.server.get_clients()[app.participant]
    cam = client.camera
    table = np.asarray(side.root_frame.position) + np.asarray(side.table_center)
    u, v = _project(cam, table)
    assert 0.2 < u < 0.95 and 0.0 < v < 0.95, (u, v)
    main_u, _ = _project(cam, rs.world_table_center)
    assert abs(main_u) < 0.1  # the served robot stays in the middle
    # the page's own badge says which robot the keys go to
    badge = page.locator("[data-testid=thrifty-now]")
    assert badge.inner_text().startswith(f"Now: Robot {served + 1}")
    assert badge.get_attribute("data-robot") == str(served)
    shot(page, "app_teleop_side_view")


def _project(cam, point):
    """Normalised picture coordinates (-1..1, y up) of a world point in a viser camera."""
    p, t = np.asarray(cam.position, float), np.asarray(cam.look_at, float)
    fwd = (t - p) / np.linalg.norm(t - p)
    right = np.cross(fwd, np.asarray(cam.up_direction, float))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    d = np.asarray(point, float) - p
    z = float(d @ fwd)
    half_h = np.tan(float(cam.fov) / 2.0)
    return float(d @ right) / (z * half_h * float(cam.aspect)), float(d @ up) / (z * half_h)


@pytest.mark.browser
def test_a_key_for_the_robot_still_shown_after_a_switch_is_dropped(app, page):
    cond = app.controller.activity.condition
    a = wait_pg(page, lambda: cond.snapshot().serving is not None and cond.snapshot().serving + 1, 60) - 1
    _ready_for(app, page, a)
    pid = app.participant
    page.gate.on = True  # the page will not hear about the next robot until released
    n_a = cond.fleet.robots[a].human_actions
    page.keyboard.press("s")  # applied to A; A cedes after one step and B is served
    wait_pg(page, lambda: cond.fleet.robots[a].human_actions > n_a, 20, "A's step")
    b = (
        wait_pg(
            page,
            lambda: cond.snapshot().serving not in (None, a) and cond.snapshot().serving + 1,
            30,
            "the next robot",
        )
        - 1
    )
    wait_pg(page, lambda: app.bridge.page(pid).view_robot == b, 10, "the server to switch the view")
    wait_pg(page, lambda: page.gate.held, 10, "the view message to be held")
    assert shown_on_page(page)[0] == a  # the page still shows A
    n_b, n_a = cond.fleet.robots[b].human_actions, cond.fleet.robots[a].human_actions
    drops0 = len(events(app, "key_dropped"))
    page.keyboard.press("r")
    drop = wait_pg(page, lambda: events(app, "key_dropped")[drops0:], 10, "key_dropped")[0]
    assert drop.robot == a and drop.data["shown"] == a and drop.data["served"] == b
    assert drop.data["key"] == "r" and drop.data["why"] in ("view not confirmed", "robot not shown")
    badge = page.locator("[data-testid=thrifty-now]")
    wait_pg(page, lambda: f"Now: Robot {b + 1}" in badge.inner_text(), 10, "'Now: Robot N' on the page")
    shot(page, "app_key_dropped")
    page.wait_for_timeout(500)
    assert cond.fleet.robots[b].human_actions == n_b and cond.fleet.robots[a].human_actions == n_a
    # the page confirms B; after the lockout keys apply to B
    page.gate.release()
    _ready_for(app, page, b)
    assert app.bridge.page(pid).view_acked == app.bridge.page(pid).view
    page.keyboard.press("r")
    wait_pg(page, lambda: cond.fleet.robots[b].human_actions > n_b, 20, "the key on B")
    # the robot's counter moves when the step is dispatched; its event may still be on its way
    step = wait_pg(
        page,
        lambda: [e for e in events(app, "human_action") if e.data.get("key") == "r"],
        10,
        "the human_action event of the key on B",
    )[-1]
    assert step.robot == b
    assert cond.fleet.robots[a].human_actions == n_a
    # no key was ever applied to a robot other than the one its page showed
    accepted = [e for e in events(app, "key_press") if e.data.get("accepted")]
    assert accepted and all(e.data["shown"] == e.robot for e in accepted)


@pytest.mark.browser
def test_the_observer_frames_the_served_robot_and_its_w_does_not_move_its_camera(app, page, browser):
    cond = app.controller.activity.condition
    obs = browser.new_page(viewport={"width": 1000, "height": 650})
    try:
        before = set(app.clients)
        obs.goto(f"http://127.0.0.1:{app.cfg.port}")
        obs.get_by_text("Observer view", exact=False).wait_for(timeout=60_000)
        oid = wait_for(
            lambda: next((c for c in set(app.clients) - before if app.clients[c].role == "observer"), None),
            30,
            "the observer",
        )
        wait_for(lambda: app.bridge.page(oid) and app.bridge.page(oid).connected, 30, "its bridge")
        client = app.server.get_clients()[oid]
        served = wait_for(lambda: cond.snapshot().serving is not None and cond.snapshot().serving + 1, 60) - 1
        table = app.scene.robots[served].world_table_center
        wait_for(
            lambda: abs(float(client.camera.look_at[1]) - float(table[1])) < 0.05,
            15,
            "the observer's camera on the served robot",
        )
        u, v = _project(client.camera, table)
        assert abs(u) < 0.2 and abs(v) < 0.6
        # W (held) and A/S/D never reach viser's camera on an observer's page
        time.sleep(1.0)
        pos0, look0 = np.array(client.camera.position), np.array(client.camera.look_at)
        keys0 = app.bridge.stats.key_events
        obs.bring_to_front()
        obs.mouse.click(500, 300)
        obs.keyboard.down("w")
        time.sleep(1.0)
        obs.keyboard.up("w")
        for k in "asd":
            obs.keyboard.press(k)
        time.sleep(0.8)
        st = obs.evaluate("window.__thriftyBridge.state")
        assert st["cameraLocked"] and st["stopped"] >= 4, {
            k: st[k]
            for k in (
                "closed",
                "stopped",
                "sent",
                "received",
                "audioUnlocked",
                "seq",
                "notSent",
                "ignoredTyping",
            )
        }
        if cond.snapshot().serving == served:  # (a switch would re-frame it on purpose)
            moved = (client.camera.position, pos0, client.camera.look_at, look0, client.camera.aspect)
            if np.linalg.norm(np.array(client.camera.position) - pos0) > 1e-6:
                # the only allowed move: the server's own framing, redone for a canvas that changed
                # shape (bring_to_front can re-layout the page); never a camera moved by W
                want = app.scene.robot_pose(served, aspect=float(client.camera.aspect))
                assert np.allclose(client.camera.position, want.position, atol=1e-3), moved
            assert np.linalg.norm(np.array(client.camera.look_at) - look0) < 1e-6, moved
        assert app.bridge.stats.key_events == keys0  # and they are not sent either
    finally:
        obs.close()
        page.bring_to_front()


@pytest.mark.browser
def test_human_gated_digits_hand_back_and_a_large_view_of_the_robots(app, page):
    page.get_by_role("combobox", name="Algorithm", exact=True).click()
    page.get_by_role("option", name="HG-DAgger (human-gated)").click()
    wait_pg(
        page,
        lambda: (
            app.controller.algorithm == "hgdagger"
            and app.controller.activity.condition is not None
            and app.controller.activity.condition.fleet.human_gated
        ),
        60,
        "the switch to HG-DAgger",
    )
    cond = app.controller.activity.condition
    wait_pg(
        page,
        lambda: page.get_attribute("[data-testid=teleop-banner]", "data-state") == "watching",
        20,
        "HG view",
    )
    wait_pg(page, lambda: all(r.mode.value == "autonomous" for r in cond.fleet.robots), 30, "robots running")
    assert not app.scene.side.root_frame.visible  # HG: every robot in view, no side view
    # the three robots fill the picture: their tables span most of the canvas width
    client = app.server.get_clients()[app.participant]

    def framed():  # the page has reported its new canvas and the camera the overview for it
        want = app.scene.overview_pose(aspect=float(client.camera.aspect))
        return (
            np.allclose(client.camera.position, want.position, atol=1e-3)
            and np.allclose(client.camera.look_at, want.look_at, atol=1e-3)
            and abs(float(client.camera.fov) - want.fov) < 1e-3
        )

    def table_xs() -> list[float]:  # the tables' corners in normalised screen x
        xs = []
        for rs in app.scene.robots:
            c = rs.world_table_center
            for dx in (-0.4, 0.4):
                for dy in (-0.4, 0.4):
                    xs.append(_project(client.camera, c + np.array([dx, dy, 0.0]))[0])
        return xs

    # (under load the page may report its final canvas size after a first framing: wait for
    # the overview of the settled canvas, then measure)
    wait_pg(page, lambda: framed() and max(table_xs()) - min(table_xs()) > 1.5, 30, "the overview camera")
    xs = table_xs()
    assert min(xs) > -1.0 and max(xs) < 1.0, xs  # all in the picture
    assert max(xs) - min(xs) > 1.5, xs  # and large: over 75 % of its width
    # digits take over (never held by the view lockout); teleop keys then wait for the view
    page.keyboard.press("2")
    wait_pg(page, lambda: cond.snapshot().serving == 1, 15, "take-over of robot 2")
    _ready_for(app, page, 1)
    n1 = cond.fleet.robots[1].human_actions
    page.keyboard.press("r")
    wait_pg(page, lambda: cond.fleet.robots[1].human_actions > n1, 20, "robot 2's step")
    wait_pg(page, lambda: not cond.fleet.robots[1].busy, 20, "robot 2 idle")
    n1 = cond.fleet.robots[1].human_actions
    n2 = cond.fleet.robots[2].human_actions
    drops0 = len(events(app, "key_dropped"))
    presses0 = len(events(app, "key_press"))
    unarmed0 = int(page.evaluate("window.__thriftyBridge.state.unarmedKeys"))
    page.keyboard.press("3")  # take robot 3 (robot 2 is handed back) ...
    page.keyboard.press("r")  # ... and press at once: the page still shows robot 2
    wait_pg(page, lambda: cond.snapshot().serving == 2, 15, "take-over of robot 3")

    def settled() -> bool:
        # the key was dropped, refused (nothing served yet), applied to robot 3, or never sent:
        # robot 3 busy with a step, the take-over waits for it and robot 2 is already handed
        # back, so the page can be disarmed for that moment (on a loaded machine, often)
        refused = [e for e in events(app, "key_press")[presses0:] if e.data.get("key") == "r"]
        unarmed = int(page.evaluate("window.__thriftyBridge.state.unarmedKeys")) > unarmed0
        return bool(
            events(app, "key_dropped")[drops0:]
            or refused
            or unarmed
            or cond.fleet.robots[2].human_actions > n2
        )

    wait_pg(page, settled, 30, "the key to be dropped, refused, applied to robot 3 or not sent")
    page.wait_for_timeout(1000 * 0.5)
    assert cond.fleet.robots[1].human_actions == n1  # never applied to the robot handed back
    for d in events(app, "key_dropped")[drops0:]:
        # dropped because robot 3 was not served yet (its take-over still pending), or the page did
        # not show it yet, or the lockout ran: never as a key for robot 2
        assert d.data["served"] in (2, None)
        assert d.data["served"] is None or d.data["shown"] != 2 or d.data["why"] == "lockout"
    _ready_for(app, page, 2)
    shot(page, "app_human_gated_large")
    # a key-down the bridge dropped because it had disarmed the page before the page heard of
    # it (the moment between the hand-back of robot 2 and the take-over of robot 3 above): the
    # app records it as not applied and tells the page; it never moves a robot
    cid = int(page.evaluate("window.__thriftyBridge.state.clientId"))
    n2, drops0 = cond.fleet.robots[2].human_actions, len(events(app, "key_dropped"))
    flashed0 = int(page.evaluate("window.__thriftyBridge.state.dropped"))
    now = time.time()
    late = KeyEvent(cid, "r", True, False, False, 999, now * 1000, now, shown_robot=2, view=None)
    app._on_unarmed_key(cid, late)
    wait_pg(page, lambda: len(events(app, "key_dropped")) > drops0, 15, "the unarmed key's key_dropped")
    d = events(app, "key_dropped")[-1].data
    assert (d["key"], d["why"], d["shown"], d["served"]) == ("r", "not armed", 2, 2), d
    wait_pg(
        page, lambda: page.evaluate("window.__thriftyBridge.state.dropped") > flashed0, 15, "the page told"
    )
    page.wait_for_timeout(300)
    assert cond.fleet.robots[2].human_actions == n2
    page.get_by_role("button", name="Hand back Robot 3").click()
    wait_pg(page, lambda: cond.snapshot().serving is None, 15, "hand-back")
    hb = [e for e in cond.emitter.sink.events if e.type == "handback"]
    assert hb and hb[-1].robot == 2
    wait_pg(page, lambda: shown_on_page(page)[0] is None, 10, "the page to show no robot")
    assert not page.locator("[data-testid=thrifty-now]").is_visible()
