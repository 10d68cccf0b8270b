"""The participant page's view policy, roles and snapshot, without a browser or a fleet."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest

from app.roles import Role, Seats
from app.snapshot import (
    ActivityView,
    AppSnapshot,
    ConditionSnapshot,
    DriverStats,
    PracticeProgress,
    RobotView,
    TaskInfo,
)
from app.ui import MODE_COLOR
from app.view_policy import ViewKind, ViewState, robot_labels, view_state


def cond(serving=None, human_gated=False, n=3, modes=None, queue=()):
    modes = modes or ["autonomous"] * n
    robots = [
        RobotView(i, modes[i], (list(queue).index(i) + 1) if i in queue else None, i, 0, 7) for i in range(n)
    ]
    return ConditionSnapshot("c", "thrifty", human_gated, 5, 100, False, serving, list(queue), robots, {})


def test_no_condition_is_black_without_text():
    v = view_state(None, 3, blackout=True, side_view=True)
    assert v == ViewState(ViewKind.NONE, (False, False, False), None, None, black=True, idle_text=False)
    assert robot_labels(None) == ()


def test_robot_gated_study_shows_only_the_served_robot_with_its_side_view():
    v = view_state(cond(serving=1), 3, blackout=True, side_view=True)
    assert v.kind is ViewKind.ONE and v.visible == (False, True, False)
    assert (v.focus, v.side, v.black, v.idle_text) == (1, 1, False, False)
    no_side = view_state(cond(serving=1), 3, blackout=True, side_view=False)
    assert no_side.side is None and no_side.visible == v.visible


def test_robot_gated_nobody_served_is_black_and_says_so():
    v = view_state(cond(serving=None), 3, blackout=True, side_view=True)
    assert v.kind is ViewKind.ONE and v.visible == (False,) * 3
    assert (v.focus, v.side, v.black, v.idle_text) == (None, None, True, True)


def test_human_gated_shows_every_robot_in_use_in_the_overview():
    v = view_state(cond(serving=2, human_gated=True, n=2), 3, blackout=True, side_view=True)
    assert v.kind is ViewKind.ALL and v.visible == (True, True, False)  # the third is not in use
    assert (v.focus, v.side, v.black, v.idle_text) == (None, None, False, False)


def test_demo_without_blackout_frames_the_served_robot_among_all():
    v = view_state(cond(serving=0), 3, blackout=False, side_view=True)
    assert v.kind is ViewKind.ALL and v.visible == (True, True, True)
    assert (v.focus, v.side, v.black) == (0, None, False)
    # a new served robot is a new view (the app re-frames only on a change)
    assert view_state(cond(serving=2), 3, blackout=False, side_view=True) != v
    assert view_state(cond(serving=0), 3, blackout=False, side_view=True) == v


def test_labels_follow_mode_queue_and_successes():
    labels = robot_labels(cond(modes=["waiting", "human", "autonomous"], queue=(0,)))
    assert [x.text for x in labels] == [
        "Robot 1 · needs help (#1 in queue) · ✓0",
        "Robot 2 · human control · ✓1",
        "Robot 3 · autonomous · ✓2",
    ]
    assert [x.color for x in labels] == [MODE_COLOR["waiting"], MODE_COLOR["human"], MODE_COLOR["autonomous"]]


def test_seats_first_page_participant_then_observers_and_a_free_seat():
    s = Seats(needs_token=False)
    assert s.connect(1) is Role.PARTICIPANT and s.connect(2) is Role.OBSERVER
    assert s.participant == 1 and s.is_participant(1) and not s.is_participant(2)
    s.disconnect(1)
    assert s.participant is None and s.role(2) is Role.OBSERVER  # an observer is not promoted
    assert s.page_ok(2) is None  # ... not even when its page loads again
    assert s.connect(3) is Role.PARTICIPANT  # the next page to connect takes the seat


def test_seats_with_a_token_pending_until_the_page_shows_it():
    s = Seats(needs_token=True)
    assert s.connect(1) is Role.PENDING and s.participant is None
    assert s.connect(2) is Role.PENDING
    assert s.deny(2) and s.role(2) is Role.DENIED and not s.deny(2)
    assert s.page_ok(1) is Role.PARTICIPANT and s.participant == 1
    assert not s.deny(1)  # a page that passed is never denied afterwards
    assert s.page_ok(1) is None  # already seated
    assert s.connect(3) is Role.PENDING and s.page_ok(3) is Role.OBSERVER
    assert Role.PENDING.gated and Role.DENIED.gated and not Role.OBSERVER.gated
    assert Role.OBSERVER == "observer"  # a StrEnum: the debug JSON and old tests read the string


def test_snapshot_json_round_trip_is_typed_and_finite():
    c = ConditionSnapshot(
        "c",
        "hgdagger",
        True,
        5,
        100,
        False,
        1,
        [],
        [RobotView(0, "human", None, 2, 1, 3, busy=True, pending=1, obs=[0.5, 1.0], policy_action=[0.1])],
        {"interventions": 1},
        realtime_factor=math.nan,
        driver=DriverStats(ticks=4, control_steps=40),
    )
    snap = AppSnapshot(
        pid=7,
        t_mono=1.0,
        t_wall=2.0,
        ready=True,
        task=TaskInfo("peg", 1.0),
        clients={"3": Role.PARTICIPANT},
        activity=ActivityView("condition", "Part 1", version=4, has_game=True, step_kind="condition"),
        condition=c,
        practice=PracticeProgress(1, 1, 3, 5, False),
    )
    wire = json.loads(json.dumps(snap.to_json(), allow_nan=False))
    assert wire["condition"]["realtime_factor"] is None  # NaN -> null
    assert wire["condition"]["robots"][0]["obs"] == [0.5, 1.0] and wire["clients"] == {"3": "participant"}
    back = AppSnapshot.from_json({**wire, "unknown_key": 1})
    assert back.condition is not None and back.condition.robots[0] == c.robots[0]
    assert back.condition.driver == DriverStats(4, 40) and back.activity == snap.activity
    assert back.practice == snap.practice and back.serving == 1
    assert replace(snap, condition=replace(c, finished=True)).serving is None  # a part that is over
    with pytest.raises(AttributeError):
        snap.ready = False  # type: ignore[misc]  # frozen: a reader cannot change what it reads


def test_scene_view_applies_each_view_change_once_on_a_real_scene():
    """SceneView on a real FleetScene (a viser server without browsers, a small MJCF model):
    labels, plates, visibility, the side view and the black background follow the view state;
    an unchanged view sends nothing again."""
    import socket

    import mujoco
    import viser

    from app.scene import FleetScene
    from app.ui_loop import SceneView

    xml = """<mujoco><worldbody><body name="table" pos="0 0 0.5">
      <geom name="top" type="box" size="0.4 0.4 0.02" group="1" rgba="0.5 0.4 0.3 1"/></body>
      <body name="arm" pos="0 0 1"><joint type="hinge" axis="0 0 1"/>
      <geom name="link" type="box" size="0.1 0.1 0.1" group="1" rgba="0.9 0.1 0.1 1"/></body>
      </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        scene = FleetScene(server, [model] * 3, side_view=True)
        view = SceneView(server, scene, side_view=True)
        sides: list = []
        show_side = scene.show_side
        scene.show_side = lambda robot, aspect=16 / 9: (sides.append(robot), show_side(robot, aspect=aspect))
        view.apply(
            cond(serving=1, modes=["waiting", "human", "autonomous"], queue=(0,)), [], None, blackout=True
        )
        assert [r.root_frame.visible for r in scene.robots] == [False, True, False]
        assert scene.side_robot == 1 and view.black is False and sides == [1]
        assert scene.robots[0].label.text.startswith("Robot 1 · needs help (#1 in queue)")
        view.apply(
            cond(serving=1, modes=["waiting", "human", "autonomous"], queue=(0,)), [], None, blackout=True
        )
        assert sides == [1]  # the same view: not applied again
        view.apply(cond(serving=None), [], None, blackout=True)  # nobody waiting: black, with its text
        assert not any(r.root_frame.visible for r in scene.robots)
        assert view.black is True and view.idle_text is True and sides == [1, None]
        view.apply(cond(serving=None, human_gated=True, n=2), [], None, blackout=True)
        assert [r.root_frame.visible for r in scene.robots] == [True, True, False] and view.black is False
        view.invalidate()  # a page connected: the same view is applied again
        view.apply(cond(serving=None, human_gated=True, n=2), [], None, blackout=True)
        assert sides == [1, None, None, None]
    finally:
        server.stop()
