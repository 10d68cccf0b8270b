"""Two operator seats in a human-gated part (HG-DAgger, issue 14), through two real headless
Chromium tabs (``?seat=1``, ``?seat=2``): each seat takes over a robot with its number key and
drives it with its own keys; a robot one seat holds cannot be taken by the other, while the
other seat holds a second robot at the same time; "Hand back Robot K" returns it, and the other
seat may then take it. The fleet's takeover, handback and human_action events say which
operator acted. Seat 2's tab loads first, so each page is given the other's seat on connecting
until its bridge socket asks for its own (app.roles: the seat asked for wins).

One app (demo mode, 4 robots, ``--operators 2``, switched to HG-DAgger, real robosuite workers,
the tiny prepared policy) serves the test.
"""

from __future__ import annotations

import shutil

import pytest
from waiting import app_running, client_of, free_port, headless_chromium, policy_cache, tiny_prepare, wait_for

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
ROBOTS = 4


@pytest.fixture(scope="module")
def app():
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from app.server import ServeConfig

    cfg = ServeConfig(
        demo=True,
        robots=ROBOTS,
        operators=2,
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=2.0,
        side_view=False,
        prepare=tiny_prepare(),
    )
    with app_running(cfg) as a:
        # no constraint checks (hard resets) here: the tiny policy's robots leave the workspace
        # now and then, and a hard reset hands a robot back whoever holds it, which is not what
        # this test is about (tests/test_fleet_allocator.py covers hard resets)
        a.controller._constraints = lambda: None
        a.controller.switch("hgdagger")  # the demo's human-gated part, still two seats
        yield a


@pytest.fixture(scope="module")
def browser(app):
    from app.bot import CHROMIUM_ARGS  # a tab in the background keeps its timers and socket

    yield from headless_chromium(CHROMIUM_ARGS)


@pytest.fixture(scope="module")
def tabs(app, browser):
    # seat 2's tab first: on connecting it gets seat 1, seat 1's tab seat 2, until their bridge
    # sockets ask for their own (app.roles: the seats asked for win)
    b, a = open_seats(app, browser, 2, 1)
    wait_for(
        lambda: app.seats.holders() == {0: client_of(app, a), 1: client_of(app, b)}, 30, "both seats taken"
    )
    return a, b


def open_seats(app, browser, *seats: int):
    """A page for each seat, loading side by side."""
    pages = [browser.new_page(viewport={"width": 640, "height": 420}) for _ in seats]  # software 3D
    for pg, seat in zip(pages, seats):
        pg.goto(f"http://127.0.0.1:{app.cfg.port}/?seat={seat}", wait_until="commit", timeout=60_000)
    for pg in pages:
        pg.wait_for_selector("[data-testid=teleop-banner]", timeout=120_000)  # two 3D pages, software
    return pages


def events(app, *types):
    return [e for e in app.controller.sink.events if e.type in types]


def takes(app):
    """(robot, operator, source) of every take-over so far."""
    return [(e.robot, e.operator, e.source) for e in events(app, "takeover")]


def state(page) -> str | None:
    return page.get_attribute("[data-testid=teleop-banner]", "data-state")


def keys_ready(app, page, operator: int, robot: int) -> bool:
    """The seat's page shows the robot its operator holds, armed, and its keys count now."""
    st = app.bridge.page(client_of(app, page))
    return (
        app.controller.activity.condition.snapshot().robot_of(operator) == robot
        and st is not None
        and st.view_robot == robot
        and st.view_acked == st.view
        and page.evaluate("document.body.dataset.thriftyArmed + document.body.dataset.thriftyKeys") == "11"
    )


def drive(app, page, operator: int, robot: int):
    """One "s" on the seat's page once its keys count: a human_action of ``operator`` on ``robot``."""
    n = len(events(app, "human_action"))
    wait_for(
        lambda: keys_ready(app, page, operator, robot),
        60,
        f"seat {operator + 1}'s keys for robot {robot + 1}",
    )
    page.keyboard.press("s")
    return wait_for(
        lambda: next((e for e in events(app, "human_action")[n:] if e.robot == robot), None),
        20,
        f"the step of robot {robot + 1}",
    )


def test_two_seats_take_over_and_hand_back_their_own_robots(app, tabs):
    a, b = tabs
    cond = app.controller.activity.condition
    assert cond.fleet.human_gated and cond.operators == 2 and len(cond.robots) == ROBOTS
    wait_for(lambda: state(a) == state(b) == "watching", 30, "both seats watching")
    assert takes(app) == []
    k, other = 1, 2  # Robot 2 for seat 2; Robot 3 for seat 1

    # 1. seat 2 takes Robot 2 with its number key and drives it: operator 1's events
    b.keyboard.press("2")
    wait_for(lambda: cond.snapshot().holding == [None, k], 20, "seat 2's take-over of robot 2")
    assert takes(app) == [(k, 1, "key")]
    b.get_by_role("button", name=f"Hand back Robot {k + 1}").wait_for(timeout=30_000)
    assert state(b) == "control" and "You control Robot 2" in b.inner_text("[data-testid=teleop-banner]")
    act = drive(app, b, 1, k)
    assert (act.operator, act.data["key"]) == (1, "s")

    # 2. seat 1's "2" leaves Robot 2 with seat 2; seat 1's "3" (after it, in order) takes Robot 3
    keys0 = app.bridge.stats.key_events
    a.keyboard.press("2")
    a.keyboard.press("3")
    wait_for(lambda: cond.snapshot().holding == [other, k], 20, "seat 1's take-over of robot 3")
    assert app.bridge.stats.key_events >= keys0 + 2  # both digits reached the app
    assert takes(app) == [(k, 1, "key"), (other, 0, "key")]  # none of operator 0 on Robot 2
    assert events(app, "handback") == []
    assert cond.fleet.operator_of(k) == 1 and cond.fleet.robots[k].mode.value == "human"
    # both held at once, each seat's key drives its own robot; seat 1's "2" again, while it holds
    # Robot 3, changes nothing (its "s" after it steps Robot 3)
    a.keyboard.press("2")
    act = drive(app, a, 0, other)
    assert act.operator == 0
    assert takes(app) == [(k, 1, "key"), (other, 0, "key")] and events(app, "handback") == []
    act = drive(app, b, 1, k)
    assert act.operator == 1
    assert cond.snapshot().holding == [other, k]
    acts = {(e.robot, e.operator) for e in events(app, "human_action")}
    assert acts == {(k, 1), (other, 0)}
    assert state(a) == state(b) == "control"

    # 3. seat 2's "Hand back Robot 2" returns it; seat 1 then takes it (handing back Robot 3)
    b.get_by_role("button", name=f"Hand back Robot {k + 1}").click(force=True)  # shown since step 1
    snap = wait_for(lambda: (s := cond.snapshot()).holding == [other, None] and s, 20, "seat 2's hand-back")
    assert snap.robots[k].mode in ("autonomous", "resetting")  # the robot's own (an episode may end)
    hb = events(app, "handback")
    assert [(e.robot, e.operator, e.how) for e in hb] == [(k, 1, "hand_back")]
    assert hb[0].human_actions == 2
    wait_for(lambda: state(b) == "watching", 20, "seat 2 watching again")
    a.keyboard.press("2")
    wait_for(lambda: cond.snapshot().holding == [k, None], 20, "seat 1's take-over of robot 2")
    assert takes(app)[2:] == [(k, 0, "key")]
    assert [(e.robot, e.operator) for e in events(app, "handback")[1:]] == [(other, 0)]
    act = drive(app, a, 0, k)
    assert act.operator == 0
    assert not events(app, "error")
