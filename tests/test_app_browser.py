"""The live app in real headless Chromium: robots, help requests, chime, keys, cede, cards,
human-gated take-over, and the camera keys.

One app (demo mode, real robosuite workers, a small prepared policy) serves every test. The
ThriftyDAgger thresholds are forced so that robots always ask for help and cede after one human
step: the request -> serve -> key -> cede cycle then happens on cue, with the real gate code.
"""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest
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

from app.ui import MODE_COLOR

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
ALWAYS_ASK_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": 1e9, "beta_r": 2.0}


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from app.server import ServeConfig

    cfg = ServeConfig(
        demo=True,
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),  # prepared policies are cached by their settings: reruns start in seconds
        speed=2.0,
        blackout=True,
        prepare=tiny_prepare(),
        threshold_overrides={"thrifty": ALWAYS_ASK_CEDE},
    )
    yield from running_app(cfg)


@pytest.fixture(scope="module")
def page(app):
    for browser in headless_chromium():
        pg = browser.new_page(viewport={"width": 1280, "height": 760})
        pg.goto(f"http://127.0.0.1:{app.cfg.port}")
        pg.wait_for_selector("[data-testid=teleop-banner]", timeout=60_000)
        wait_participant_bridge(app)
        yield pg


def events(app, *types):
    return [e for e in app.controller.sink.events if e.type in types]


def test_page_shows_the_robots_and_the_teleop_view(app, page):
    # robot-gated with a forced "always ask": robot 1 is served, the others wait
    wait_for(
        lambda: page.get_attribute("[data-testid=teleop-banner]", "data-state") == "help", 30, "a request"
    )
    banner = page.inner_text("[data-testid=teleop-banner]")
    assert "needs your help" in banner
    served = app.controller.activity.condition.snapshot().serving
    assert f"Robot {served + 1} needs your help" in banner
    # the teleop view shows the served robot, and only it, with its status label and colour
    wait_for(
        lambda: [r.root_frame.visible for r in app.scene.robots] == [i == served for i in range(3)],
        10,
        "the teleop view of the served robot",
    )
    rs = app.scene.robots[served]
    assert rs.label.text.startswith(f"Robot {served + 1} · human control")
    assert tuple(rs.status_plate.color) == MODE_COLOR["human"]
    # the participant's camera looks at that robot (the canvas shows its table)
    client = app.server.get_clients()[app.participant]
    table = rs.world_table_center
    wait_for(lambda: abs(float(client.camera.look_at[1]) - float(table[1])) < 0.05, 10, "the camera on it")
    assert len(app.scene.robots) == 3 and app.stats["scene_updates"] > 0
    assert page.locator("[data-testid=keymap]").is_visible()
    shot(page, "app_demo_teleop")


def test_a_request_chimes_and_keys_move_the_robot_until_it_cedes(app, page):
    page.get_by_text("Click to enable sound alerts").click()
    wait_for(lambda: app.bridge.page(app.participant).audio_unlocked, 10, "audio unlock")
    cond = app.controller.activity.condition
    served = wait_for(lambda: cond.snapshot().serving is not None and cond.snapshot().serving + 1, 30) - 1
    eef = cond.robots[served].spec.obs_slices()["robot0_eef_pos"]
    before = np.array(cond.fleet.robots[served].obs[eef])
    chimes_before = app.bridge.page(app.participant).chimes_played
    n_human = len(events(app, "human_action"))
    # armed, and the page confirmed it shows the served robot (keys count after its lockout)
    wait_for(
        lambda: (
            page.evaluate("document.body.dataset.thriftyArmed + document.body.dataset.thriftyKeys") == "11"
        ),
        10,
        "the page to arm",
    )
    page.keyboard.press("s")  # +x: toward the viewer
    wait_for(lambda: len(events(app, "human_action")) > n_human, 15, "the key to execute")
    ev = events(app, "human_action")[-1]
    assert ev.robot == served and ev.data["key"] == "s"
    np.testing.assert_array_equal(ev.arrays["action"][:4], [1.0, 0, 0, 0])
    after = np.array(cond.fleet.robots[served].obs[eef])
    assert after[0] - before[0] > 0.005  # moved toward +x
    # forced thresholds: the robot cedes after one step, the next queued robot comes up (chime)
    ended = wait_for(lambda: [e for e in events(app, "help_ended") if e.robot == served], 15, "cede")
    assert ended[-1].data["how"] == "cede"
    wait_for(lambda: app.bridge.page(app.participant).chimes_played > chimes_before, 15, "a chime")
    assert page.evaluate("window.__thriftyChimes.played") >= 1
    keys = [e for e in events(app, "key_press") if e.data.get("key") == "s"]
    assert keys and keys[-1].data["accepted"]


def test_a_concentration_pair_is_found_and_counted(app, page):
    game = app.controller.activity.game
    face = game.faces[0]
    a, b = [i for i, f in enumerate(game.faces) if f == face]
    page.click(f"[data-card='{a}']")
    wait_for(lambda: game.first == a, 5, "the first flip")
    page.click(f"[data-card='{b}']")
    wait_for(lambda: events(app, "game_match"), 5, "a match event")
    wait_for(lambda: "total pairs: 1" in page.inner_text("[data-testid=pairs]"), 5, "the counter on the page")
    assert page.get_attribute(f"[data-card='{a}']", "data-state") == "matched"


def test_the_idle_teleop_view_is_black_and_says_so(app, page):
    from app.ui import teleop_banner_html

    html = teleop_banner_html(None, [], human_gated=False)
    assert "No robot currently needs help" in html and "#000000" in html
    # the live page: hand the scene a moment with nobody served by stopping the requests
    cond = app.controller.activity.condition
    cond.controller.agent.set_thresholds(delta_h=1e9, beta_h=2.0)  # nobody asks any more
    for _ in range(60):
        snap = cond.snapshot()
        if snap.serving is None:
            break
        page.keyboard.press("s")  # serve the queue down (each cedes after a step)
        time.sleep(0.5)
    wait_for(
        lambda: page.get_attribute("[data-testid=teleop-banner]", "data-state") == "idle", 30, "idle banner"
    )
    assert "No robot currently needs help" in page.inner_text("[data-testid=teleop-banner]")
    assert app.ui_loop.view.black is True
    assert not any(r.root_frame.visible for r in app.scene.robots)
    shot(page, "app_idle_black")


def test_human_gated_take_over_and_hand_back(app, page):
    page.get_by_role("combobox", name="Algorithm", exact=True).click()
    page.get_by_role("option", name="HG-DAgger (human-gated)").click()
    wait_for(
        lambda: (
            app.controller.algorithm == "hgdagger"
            and app.controller.activity.condition is not None
            and app.controller.activity.condition.fleet.human_gated
        ),
        60,
        "the switch to HG-DAgger",
    )
    cond = app.controller.activity.condition
    wait_for(
        lambda: page.get_attribute("[data-testid=teleop-banner]", "data-state") == "watching", 20, "HG view"
    )
    wait_for(lambda: all(r.mode.value == "autonomous" for r in cond.fleet.robots), 30, "robots running")
    page.keyboard.press("2")
    wait_for(lambda: cond.snapshot().serving == 1, 15, "take-over of robot 2")
    take = [e for e in cond.emitter.sink.events if e.type == "takeover"]
    assert take and take[-1].robot == 1 and take[-1].data["source"] == "key"
    steps_before = cond.fleet.robots[1].t
    wait_for(
        lambda: (
            app.bridge.is_armed(app.participant)
            and page.evaluate("document.body.dataset.thriftyArmed + document.body.dataset.thriftyKeys")
            == "11"
        ),
        10,
        "the page to arm",
    )
    page.keyboard.press("r")
    wait_for(lambda: cond.fleet.robots[1].t > steps_before, 15, "the held robot to step")
    # holding W drives the held robot, not viser's camera
    client = app.server.get_clients()[app.participant]
    time.sleep(1.0)
    pos0, look0 = np.array(client.camera.position), np.array(client.camera.look_at)
    n_w = len([e for e in cond.emitter.sink.events if e.type == "human_action" and e.data["key"] == "w"])
    page.keyboard.down("w")
    time.sleep(1.0)
    page.keyboard.up("w")
    time.sleep(0.5)
    assert np.linalg.norm(np.array(client.camera.position) - pos0) < 1e-6
    assert np.linalg.norm(np.array(client.camera.look_at) - look0) < 1e-6

    def w_steps():
        return [e for e in cond.emitter.sink.events if e.type == "human_action" and e.data["key"] == "w"]

    wait_for(lambda: len(w_steps()) > n_w, 20, "the W step")
    time.sleep(1.0)
    assert len(w_steps()) == n_w + 1  # one press = one step (auto-repeat is not a press)
    page.get_by_role("button", name="Hand back Robot 2").click()
    wait_for(lambda: cond.snapshot().serving is None, 15, "hand-back")
    hb = [e for e in cond.emitter.sink.events if e.type == "handback"]
    assert hb and hb[-1].robot == 1 and hb[-1].data["human_actions"] >= 1
    assert all(r.root_frame.visible for r in app.scene.robots)  # HG: every robot in view
    shot(page, "app_human_gated")
