"""Two operators in two real headless Chromium tabs serve one 6-robot fleet (issue 14): each
tab is an operator seat (``?seat=1``, ``?seat=2``) with its own robot, keys and chime; a third
tab claiming a taken seat only watches; a seat's tab closing mid-intervention leaves its robot
waiting (FIFO) until the seat is back.

One app (demo mode, ``--operators 2``, real robosuite workers, the tiny prepared policy) serves
every test. The ThriftyDAgger thresholds are forced so that every robot asks for help and cedes
after one human step: each key press hands the operator the next robot in the queue.
"""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest
from waiting import client_of, free_port, headless_chromium, policy_cache, running_app, tiny_prepare, wait_for

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
ALWAYS_ASK_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": 1e9, "beta_r": 2.0}


@pytest.fixture(scope="module")
def app():
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from app.server import ServeConfig

    cfg = ServeConfig(
        demo=True,
        robots=6,
        operators=2,
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=2.0,
        blackout=True,
        side_view=False,
        prepare=tiny_prepare(),
        threshold_overrides={"thrifty": ALWAYS_ASK_CEDE},
    )
    yield from running_app(cfg)


@pytest.fixture(scope="module")
def browser(app):
    from app.bot import CHROMIUM_ARGS  # a tab in the background keeps its timers and socket

    yield from headless_chromium(CHROMIUM_ARGS)


def open_seat(app, browser, seat: int):
    pg = browser.new_page(viewport={"width": 900, "height": 560})  # software 3D: small windows
    pg.goto(f"http://127.0.0.1:{app.cfg.port}/?seat={seat}", timeout=60_000)
    pg.wait_for_selector("[data-testid=teleop-banner]", timeout=60_000)
    return pg


def armed(page) -> bool:
    """Armed, and the page confirmed its robot's view (its keys count now)."""
    return page.evaluate("document.body.dataset.thriftyArmed + document.body.dataset.thriftyKeys") == "11"


@pytest.fixture(scope="module")
def tabs(app, browser):
    a, b = open_seat(app, browser, 1), open_seat(app, browser, 2)
    wait_for(
        lambda: app.seats.holders() == {0: client_of(app, a), 1: client_of(app, b)}, 30, "both seats taken"
    )
    return {"a": a, "b": b}


def events(app, *types):
    return [e for e in app.controller.sink.events if e.type in types]


def cond_of(app):
    return app.controller.activity.condition


def both_held(cond):
    snap = cond.snapshot()
    return snap if None not in snap.holding else None


def keys_ready(app, page, operator: int) -> bool:
    """The page confirmed the view of the robot its operator holds now, and its keys count."""
    robot = cond_of(app).snapshot().robot_of(operator)
    st = app.bridge.page(client_of(app, page))
    return (
        robot is not None
        and st is not None
        and st.view_robot == robot
        and st.view_acked == st.view
        and armed(page)
    )


def press_and_wait(app, page, operator: int) -> object:
    """One key on the seat's page: its operator's robot steps (a human_action of that
    operator), then cedes; returns the action event."""
    n = len(events(app, "human_action"))
    k = len(events(app, "key_press", "key_dropped"))
    wait_for(lambda: keys_ready(app, page, operator), 20, f"seat {operator + 1}'s page to show its robot")
    page.keyboard.press("s")  # +x
    try:
        return wait_for(
            lambda: next((e for e in events(app, "human_action")[n:] if e.operator == operator), None),
            20,
            f"operator {operator}'s key to execute",
        )
    except AssertionError as exc:  # say what became of the key
        keys = [(e.type, e.robot, e.data) for e in events(app, "key_press", "key_dropped")[k:]]
        keys += [
            (e.type, e.robot, e.fleet_step, e.data)
            for e in events(app, "help_served", "help_ended", "constraint_violation", "episode_end")[-8:]
        ]
        raise AssertionError(f"{exc}; holding {cond_of(app).snapshot().holding}; keys {keys}") from None


def test_two_tabs_serve_two_robots_each_with_its_keys_and_chime(app, tabs):
    a, b = tabs["a"], tabs["b"]
    cond = cond_of(app)
    assert cond.operators == 2 and len(cond.robots) == 6 and cond.allocation == "fifo"
    snap = wait_for(lambda: both_held(cond), 60, "a robot for each operator")
    r0, r1 = snap.holding
    assert r0 != r1
    # each page says which seat it is and which robot needs it
    assert "Operator seat 1 of 2" in a.inner_text("body") and "Operator seat 2 of 2" in b.inner_text("body")
    for pg, robot in ((a, r0), (b, r1)):
        wait_for(
            lambda pg=pg, robot=robot: (
                f"Robot {robot + 1} needs your help" in pg.inner_text("[data-testid=teleop-banner]")
            ),
            20,
            "the seat's banner",
        )
    ia, ib = client_of(app, a), client_of(app, b)
    chimes = (app.bridge.page(ia).chimes_sent, app.bridge.page(ib).chimes_sent)
    eef = cond.robots[r0].spec.obs_slices()["robot0_eef_pos"]
    before = np.array(cond.fleet.robots[r0].obs[eef])
    # seat 1's key moves operator 0's robot; it cedes and operator 0 gets the next robot: the
    # chime rings on seat 1's page only
    act = press_and_wait(app, a, 0)
    assert act.robot == r0 and act.data["key"] == "s"
    assert np.array(cond.fleet.robots[r0].obs[eef])[0] - before[0] > 0.005
    wait_for(lambda: app.bridge.page(ia).chimes_sent > chimes[0], 20, "seat 1's chime")
    assert app.bridge.page(ib).chimes_sent == chimes[1]
    # seat 2's key moves operator 1's robot, never operator 0's
    act = press_and_wait(app, b, 1)
    assert act.robot == r1
    wait_for(lambda: app.bridge.page(ib).chimes_sent > chimes[1], 20, "seat 2's chime")
    served = [(e.robot, e.operator) for e in events(app, "help_served")]
    assert {op for _, op in served} == {0, 1}
    ops_of = {}
    for robot, op in served:
        ops_of.setdefault(op, set()).add(robot)
    assert r0 in ops_of[0] and r1 in ops_of[1]
    # the events say who acted: operator 0 and operator 1, on different robots
    acts = {(e.robot, e.operator) for e in events(app, "human_action")}
    assert (r0, 0) in acts and (r1, 1) in acts
    # each seat plays its own Concentration game: a card clicked on seat 2 turns there only
    game_a = app.controller.activity.game
    game_b = app.seat_game(1, app.controller.activity)
    assert game_b is not None and game_b is not game_a
    flips_a = game_a.stats.total_flips
    b.click("[data-card='0']")
    wait_for(lambda: game_b.stats.total_flips >= 1, 10, "seat 2's flip")
    assert game_a.stats.total_flips == flips_a
    # ... and is stored: its deal and its flip carry operator 1, the participant's none
    wait_for(lambda: [e for e in events(app, "game_flip") if e.operator == 1], 10, "seat 2's flip event")
    assert [e.data["cards"] for e in events(app, "game_new") if e.operator == 1] == [game_b.n_cards]
    assert [e for e in events(app, "game_new") if e.operator is None]  # the participant's: no operator
    assert not [e for e in events(app, "game_flip") if e.operator is None][flips_a:]  # not seat 2's
    assert not events(app, "error")


def test_a_second_tab_on_a_taken_seat_only_watches(app, browser, tabs):
    b = tabs["b"]
    dup = open_seat(app, browser, 2)
    try:
        dup_id = client_of(app, dup)
        wait_for(lambda: app.seats.role(client_of(app, dup)) == "observer", 30, "the observer role")
        dup_id = client_of(app, dup)
        assert app.seats.holder(1) == client_of(app, b)  # the first tab keeps seat 2
        assert "seat 2 is taken by another tab" in (app.seats.note(dup_id) or "")
        dup.get_by_text("seat 2 is taken by another tab", exact=False).wait_for(timeout=30_000)
        keys0, acts0 = app.bridge.stats.key_events, len(events(app, "human_action"))
        keypress0 = len(events(app, "key_press"))
        dup.keyboard.press("1")  # a digit reaches the bridge from any page; the app ignores it
        dup.keyboard.press("s")
        wait_for(lambda: app.bridge.stats.key_events > keys0, 10, "the observer's key at the bridge")
        time.sleep(1.5)
        assert len(events(app, "human_action")) == acts0  # nothing counted
        assert len(events(app, "key_press")) == keypress0
        assert not app.bridge.is_armed(dup_id)
    finally:
        dup.close()
    wait_for(lambda: app.seats.role(dup_id) is None, 20, "the observer gone")
    assert app.seats.holder(1) == client_of(app, b)


def test_a_tab_closing_mid_intervention_leaves_its_robot_waiting_for_the_seat(app, browser, tabs):
    a, b = tabs["a"], tabs["b"]
    cond = cond_of(app)
    snap = wait_for(lambda: both_held(cond), 60, "a robot for each operator")
    r1 = snap.holding[1]
    robot = cond.fleet.robots[r1]
    wait_for(lambda: not robot.busy, 20, "operator 1's robot idle")
    t0, acts0 = robot.t, robot.human_actions
    ended0 = len([e for e in events(app, "help_ended") if e.robot == r1])
    b.close()  # seat 2's tab goes away while its robot waits for it
    wait_for(lambda: app.seats.holder(1) is None and cond.snapshot().away == [1], 20, "seat 2 away")
    # operator 0 goes on serving; FIFO never gives them the robot seat 2 holds
    for _ in range(2):
        press_and_wait(app, a, 0)
        wait_for(lambda: cond.snapshot().holding[0] is not None, 20, "operator 0's next robot")
        assert cond.snapshot().holding[0] != r1
    samples = []
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        s = cond.snapshot()
        samples.append((s.holding[1], robot.mode.value, robot.t))
        time.sleep(0.1)
    assert set(samples) == {(r1, "human", t0)}
    assert robot.human_actions == acts0
    assert len([e for e in events(app, "help_ended") if e.robot == r1]) == ended0
    # the seat comes back (a new tab on ?seat=2): the same robot, its keys count again
    b2 = open_seat(app, browser, 2)
    tabs["b"] = b2
    wait_for(lambda: app.seats.holder(1) == client_of(app, b2), 30, "seat 2 back")
    wait_for(lambda: cond.snapshot().away == [], 20, "seat 2 present")
    b2.locator("[data-testid=teleop-banner][data-state=help]").wait_for(timeout=30_000)
    assert f"Robot {r1 + 1} needs your help" in b2.inner_text("[data-testid=teleop-banner]")
    act = press_and_wait(app, b2, 1)
    assert act.robot == r1 and robot.human_actions == acts0 + 1
    assert not events(app, "error")
