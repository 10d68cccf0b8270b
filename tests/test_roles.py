"""Operator seats without a browser (issue 14): the role state machine with M seats
(app.roles.Seats), the view and the page lines for several seats, and the fleet's seat-away
rule (a closed tab's robot waits under FIFO; the seat back is served at once)."""

from __future__ import annotations

import numpy as np
import pytest
from fakes import FakeTask, ScriptedController

from app.roles import MAX_SEATS, Role, Seats, parse_seat
from app.snapshot import ConditionSnapshot, RobotView
from app.ui import operators_md, seat_md
from app.view_policy import ViewKind, view_state
from thrifty_core.events import Emitter, FakeClock, ListSink
from thrifty_core.fleet import Fleet, LocalBackend, Mode


# ----------------------------------------------------------------------------- Seats
def test_one_seat_is_the_one_person_study_as_before():
    s = Seats(needs_token=False)
    assert s.connect(1) is Role.PARTICIPANT and s.participant == 1 and s.seat_of(1) == 0
    assert s.connect(2) is Role.OBSERVER and s.seat_of(2) is None and s.note(2) is None
    assert s.page_ok(1) is None and s.page_ok(2) is None  # no ?seat=: nothing changes
    assert s.disconnect(1) == 0 and s.participant is None
    assert s.role(2) is Role.OBSERVER  # an observer is not promoted
    assert s.connect(3) is Role.PARTICIPANT and s.participant == 3
    assert s.disconnect(2) is None


def test_open_seats_are_given_in_order_and_the_rest_watch():
    s = Seats(needs_token=False, open_seats=2)
    assert [s.connect(c) for c in (10, 11, 12)] == [Role.PARTICIPANT, Role.PARTICIPANT, Role.OBSERVER]
    assert s.holders() == {0: 10, 1: 11} and s.participant == 10
    s.disconnect(10)  # the lowest free seat goes to the next page
    assert s.connect(13) is Role.PARTICIPANT and s.holders() == {0: 13, 1: 11}
    s.set_open(1)  # the part needs one operator now: seat 2 stays with its page
    assert s.holders() == {0: 13, 1: 11} and s.open == 1
    s.set_open(99)
    assert s.open == MAX_SEATS


def test_a_page_asking_for_its_seat_moves_there():
    s = Seats(needs_token=False)
    assert s.connect(1) is Role.PARTICIPANT and s.seat_of(1) == 0  # implicit, before its bridge
    assert s.page_ok(1, "2") is Role.PARTICIPANT  # its ?seat=2 arrives with its bridge socket
    assert s.seat_of(1) == 1 and s.participant is None and s.holder(1) == 1
    assert s.page_ok(1, "2") is None  # the same request again: no change
    assert s.connect(2) is Role.PARTICIPANT and s.participant == 2  # seat 1 was freed


def test_two_tabs_claiming_one_seat_the_second_only_watches():
    s = Seats(needs_token=False, open_seats=2)
    s.connect(1)
    s.connect(2)
    assert s.page_ok(2, "2") is None  # it has seat 2 already
    s.connect(3)
    assert s.page_ok(3, "2") is Role.OBSERVER
    assert s.seat_of(3) is None and s.holder(1) == 2 and s.role(3) is Role.OBSERVER
    assert "seat 2 is taken by another tab" in (s.note(3) or "")
    s.disconnect(3)
    assert s.note(3) is None


@pytest.mark.parametrize("first", ["1", "2"])
def test_tabs_asking_for_seats_get_them_whichever_connects_first(first):
    # ?seat=2's tab connects first (seat 1 on connecting), ?seat=1's second (seat 2): their
    # bridge sockets then ask for the seats, in either order (a race of two loading tabs)
    s = Seats(needs_token=False, open_seats=2)
    s.connect(2)
    s.connect(1)
    assert s.holders() == {0: 2, 1: 1}
    order = [(1, "1"), (2, "2")] if first == "1" else [(2, "2"), (1, "1")]
    for cid, seat in order:
        s.page_ok(cid, seat)
    assert s.holders() == {0: 1, 1: 2} and s.roles() == {1: Role.PARTICIPANT, 2: Role.PARTICIPANT}
    assert s.note(1) is None and s.note(2) is None
    # a seat whose page's socket opened stays with it: a third tab asking for it only watches
    s.connect(3)
    assert s.page_ok(3, "1") is Role.OBSERVER and s.holder(0) == 1
    # a page seated on connecting moves to a free seat, or watches, for a tab asking for it
    s.disconnect(2)
    s.connect(4)  # seat 2 on connecting, its socket not open yet
    assert s.holder(1) == 4
    assert s.page_ok(3, "2") is Role.PARTICIPANT and s.holders() == {0: 1, 1: 3}
    assert s.role(4) is Role.OBSERVER and s.seat_of(4) is None
    assert s.page_ok(4) is None and s.role(4) is Role.OBSERVER


@pytest.mark.parametrize("bad", ["0", "13", "x", "-1", "1.5"])
def test_a_seat_that_does_not_exist_is_refused_with_a_reason(bad):
    s = Seats(needs_token=False)
    s.connect(1)
    assert s.page_ok(1, bad) is Role.OBSERVER and s.seat_of(1) is None
    assert f"seats are 1..{MAX_SEATS}" in (s.note(1) or "")
    assert isinstance(parse_seat(bad), str)


def test_parse_seat():
    assert parse_seat(None) is None and parse_seat("") is None and parse_seat(" ") is None
    assert parse_seat("1") == 0 and parse_seat(str(MAX_SEATS)) == MAX_SEATS - 1


def test_with_an_access_token_the_seat_is_taken_once_the_bridge_shows_it():
    s = Seats(needs_token=True, open_seats=2)
    assert s.connect(1) is Role.PENDING and s.connect(2) is Role.PENDING and s.holders() == {}
    assert s.page_ok(2, "2") is Role.PARTICIPANT and s.seat_of(2) == 1
    assert s.page_ok(1) is Role.PARTICIPANT and s.seat_of(1) == 0
    s.connect(3)
    assert s.deny(3) and s.role(3) is Role.DENIED and s.seat_of(3) is None


# ----------------------------------------------------------------------------- view and lines
def _snap(operators: int, holding: list[int | None], human_gated: bool = False) -> ConditionSnapshot:
    robots = [RobotView(i, "autonomous", None, 0, 0, 0) for i in range(4)]
    return ConditionSnapshot(
        name="c",
        algorithm="thrifty",
        human_gated=human_gated,
        fleet_step=1,
        steps=10,
        finished=False,
        serving=holding[0],
        queue=[],
        robots=robots,
        counters={},
        operators=operators,
        holding=holding,
    )


def test_several_seats_see_every_robot_and_no_black_screen():
    v = view_state(_snap(2, [None, 3]), 6, blackout=True, side_view=True)
    assert v.kind is ViewKind.ALL and v.visible == (True,) * 4 + (False,) * 2
    assert not v.black and v.side is None and v.focus is None
    # one operator: the paper's teleop screen, black while nobody is served
    one = view_state(_snap(1, [None]), 6, blackout=True, side_view=True)
    assert one.kind is ViewKind.ONE and one.black and one.idle_text
    assert _snap(2, [None, 3]).robot_of(1) == 3 and _snap(2, [None, 3]).robot_of(5) is None


def test_the_experimenter_line_and_the_seat_line():
    line = operators_md([2, None], [1], "fifo")
    assert line == "**Operators (2, fifo)** · Seat 1: Robot 3 · Seat 2: no robot (away: no tab)"
    assert seat_md(0, 1) == "" and seat_md(None, 2) == ""
    assert seat_md(1, 2) == "**Operator seat 2 of 2**"
    assert "needs 1 operator" in seat_md(1, 1)
    assert seat_md(None, 2, "seat 2 is taken") == "*seat 2 is taken*"


# ----------------------------------------------------------------------------- away seats
def _fleet(n: int = 3, m: int = 2, cede_after: int = 99):
    clock = FakeClock()
    sink = ListSink()
    f = Fleet(n, ScriptedController(cede_after=cede_after), Emitter(sink, clock), steps=50, operators=m)
    tasks = [FakeTask(horizon=30, start=0.3) for _ in range(n)]  # everyone asks at once
    return f, LocalBackend(tasks), sink


def test_a_closed_tab_keeps_its_robot_waiting_under_fifo_and_gets_it_back():
    f, backend, sink = _fleet(cede_after=2)
    backend.execute(f, f.start())
    backend.execute(f, f.tick())
    assert f.held() == {0: 0, 1: 1} and f.queue.robots() == [2]
    f.set_away(1, True)  # operator 1's tab closed mid-intervention
    f.set_away(1, True)  # said twice (the UI loop re-syncs): recorded once
    assert [(e.data["operator"], e.data["away"]) for e in sink.of_type("operator_away")] == [(1, True)]
    for _ in range(3):
        backend.execute(f, f.tick())
    r1 = f.robots[1]
    assert r1.mode is Mode.HUMAN and f.robot_of(1) == 1 and f.queue.robots() == [2]
    # operator 0 helps robot 0 until it cedes: the queue's head goes to operator 0, and the
    # away seat keeps its robot (FIFO does not move it)
    for _ in range(2):
        backend.execute(f, f.human_key(0, "s", operator=0)[0])
    assert [e.data["how"] for e in sink.of_type("help_ended") if e.robot == 0] == ["cede"]
    assert f.robot_of(0) == 2 and f.robot_of(1) == 1 and r1.t == 0
    assert not [e for e in sink.of_type("help_ended") if e.robot == 1]
    # the seat comes back: its robot is still there, and its keys count
    f.set_away(1, False)
    assert [e.data["away"] for e in sink.of_type("operator_away")] == [True, False]
    cmds, why = f.human_key(1, "s", operator=1)
    assert why == "ok"
    backend.execute(f, cmds)
    last = sink.of_type("human_action")[-1]
    assert last.robot == 1 and last.data["operator"] == 1 and r1.t == 1


def test_an_away_seat_is_not_served_and_is_served_when_back():
    f, backend, sink = _fleet(n=3, m=2)
    f.set_away(1, True)  # nobody in seat 2 when the part starts
    backend.execute(f, f.start())
    backend.execute(f, f.tick())
    assert f.held() == {0: 0} and f.queue.robots() == [1, 2]
    f.set_away(1, False)  # the tab opens: the head of the queue is served to it at once
    assert f.held() == {0: 0, 1: 1} and f.queue.robots() == [2]
    served = sink.of_type("help_served")
    assert [(e.robot, e.data["operator"]) for e in served] == [(0, 0), (1, 1)]
    assert np.isfinite(served[-1].data["wait_s"])


# ----------------------------------------------------------------------------- serve options
@pytest.mark.parametrize(
    "kw,needle",
    [
        ({"demo": True, "robots": 3, "operators": 4}, "--operators must be 1..3"),
        ({"demo": True, "robots": 3, "operators": 0}, "--operators must be 1..3"),
        ({"demo": True, "robots": 3, "allocation": "lifo"}, "unknown --allocation 'lifo'"),
        ({"robots": 3, "operators": 2}, "--operators and --allocation are for --demo"),
    ],
)
def test_bad_serve_seats_are_refused_in_one_line(tmp_path, kw, needle):
    from app.server import ServeConfig
    from thrifty_core.errors import ThriftyError

    cfg = ServeConfig(cache=tmp_path / "cache", study=None if kw.get("demo") else tmp_path / "s.db", **kw)
    with pytest.raises(ThriftyError, match=needle) as err:
        cfg.validate()
    assert "\n" not in str(err.value)
    assert not (tmp_path / "s.db").exists()


def test_the_robots_limit_is_the_study_config_s(tmp_path):
    from app.server import ServeConfig
    from study.config import MAX_ROBOTS
    from thrifty_core.errors import ThriftyError

    with pytest.raises(ThriftyError, match=f"--robots must be 1..{MAX_ROBOTS}, got {MAX_ROBOTS + 1}"):
        ServeConfig(demo=True, robots=MAX_ROBOTS + 1, cache=tmp_path / "c").validate()
    ServeConfig(demo=True, robots=MAX_ROBOTS, cache=tmp_path / "c").validate()


def test_a_demo_with_two_seats_is_accepted(tmp_path):
    from app.server import ServeConfig

    ServeConfig(demo=True, robots=3, operators=2, allocation="cur", cache=tmp_path / "c").validate()


def test_the_server_starts_the_simulators_the_study_s_largest_fleet_needs(tmp_path):
    import tomllib

    from waiting import new_study

    from app.server import ServeConfig
    from app.startup import robots_needed
    from study.config import DEFAULT_CONFIG_PATH

    raw = tomllib.loads(DEFAULT_CONFIG_PATH.read_text(encoding="utf-8"))
    assert robots_needed(ServeConfig(study=new_study(tmp_path / "a.db", raw), robots=3)) == 3
    raw["conditions"][2].update(robots=6, operators=2)
    db = new_study(tmp_path / "b.db", raw)
    assert robots_needed(ServeConfig(study=db, robots=3)) == 6
    assert robots_needed(ServeConfig(study=db, robots=3, demo=True)) == 3
