"""The fleet state machine with fake tasks, a fake controller and a fake clock."""

from __future__ import annotations

import numpy as np
import pytest
from fakes import ExpertResponder, FakeTask, NeverAsk, ScriptedController

from thrifty_core import events as E
from thrifty_core.control import Control
from thrifty_core.errors import ThriftyError
from thrifty_core.events import Emitter, FakeClock, ListSink
from thrifty_core.fleet import Fleet, LocalBackend, Mode, Reset, Step, run_headless


def make(n=3, controller=None, steps=350, horizon=20, **kw):
    clock = FakeClock()
    sink = ListSink()
    ctrl = controller or ScriptedController()
    fleet = Fleet(n, ctrl, Emitter(sink, clock), steps=steps, **kw)
    tasks = [FakeTask(horizon=horizon) for _ in range(n)]
    backend = LocalBackend(tasks)
    backend.execute(fleet, fleet.start())
    return fleet, backend, tasks, sink, clock


def test_start_resets_every_robot_with_distinct_seeds():
    fleet, _, tasks, sink, _ = make()
    assert [r.mode for r in fleet.robots] == [Mode.AUTONOMOUS] * 3
    seeds = [t.resets[0] for t in tasks]
    assert len(set(seeds)) == 3
    assert [e.robot for e in sink.of_type("reset")] == [0, 1, 2]


def test_requests_are_served_first_in_first_out_one_at_a_time():
    # robot i starts at a different x so they ask in the order 2, 0, 1
    fleet, backend, tasks, sink, clock = make(controller=ScriptedController(cede_after=2))
    starts = {0: 0.1, 1: 0.0, 2: 0.25}
    for i, t in enumerate(tasks):
        t.start = starts[i]
        fleet.robots[i].obs = t.reset()
    order = []
    for _ in range(8):
        backend.execute(fleet, fleet.tick())
        clock.advance(1.0)
        for e in sink.of_type("help_request"):
            if e.robot not in order:
                order.append(e.robot)
    assert order == [2, 0, 1]
    assert fleet.serving == 2
    assert fleet.queue.robots() == [0, 1]
    assert fleet.queue.position(0) == 1 and fleet.queue.position(1) == 2
    # only the served robot accepts keys
    cmds, why = fleet.human_key(0, "s")
    assert cmds == [] and why == "not under human control"
    refused = sink.of_type("key_press")[-1]
    assert refused.data["accepted"] is False and refused.robot == 0
    # cede after two human steps; then robot 0 is served, then robot 1
    served = []
    for robot in (2, 0, 1):
        assert fleet.serving == robot
        served.append(robot)
        for _ in range(2):
            cmds, why = fleet.human_key(robot, "s")
            assert why == "ok" and len(cmds) == 1 and isinstance(cmds[0], Step)
            backend.execute(fleet, cmds)
        assert fleet.robots[robot].mode is Mode.AUTONOMOUS
    assert served == [2, 0, 1]
    ends = sink.of_type("help_ended")
    assert [e.robot for e in ends] == [2, 0, 1]
    assert all(e.data["how"] == "cede" and e.data["human_actions"] == 2 for e in ends)
    chimes = sink.of_type("chime")
    assert [e.robot for e in chimes] == [2, 0, 1]


def test_waiting_robots_hold_still_and_others_keep_working():
    fleet, backend, tasks, sink, clock = make(controller=ScriptedController(cede_after=99))
    tasks[1].start = 0.3  # robot 1 asks at once
    fleet.robots[1].obs = tasks[1].reset()
    tasks[2].start = 0.3
    fleet.robots[2].obs = tasks[2].reset()
    for _ in range(5):
        backend.execute(fleet, fleet.tick())
    assert fleet.serving == 1 and fleet.queue.robots() == [2]
    assert tasks[1].steps == 0 and tasks[2].steps == 0  # nobody moved them
    assert fleet.robots[2].mode is Mode.WAITING
    assert tasks[0].steps == 5  # robot 0 kept working
    # the served robot only moves on key presses
    backend.execute(fleet, fleet.human_key(1, "s")[0])
    assert tasks[1].steps == 1
    assert tasks[1].x == pytest.approx(0.4)  # 's' is +x


def test_queue_wait_and_durations_use_the_injected_clock():
    fleet, backend, tasks, sink, clock = make(n=2, controller=ScriptedController(cede_after=1))
    for t in tasks:
        t.start = 0.3
    for i, t in enumerate(tasks):
        fleet.robots[i].obs = t.reset()
    backend.execute(fleet, fleet.tick())  # both ask; robot 0 served at once, robot 1 waits
    clock.advance(4.0)
    backend.execute(fleet, fleet.human_key(0, "s")[0])  # cede -> robot 1 served after 4 s
    served = sink.of_type("help_served")
    assert [e.robot for e in served] == [0, 1]
    assert served[0].data["wait_s"] == 0.0
    assert served[1].data["wait_s"] == pytest.approx(4.0)
    ended = sink.of_type("help_ended")[0]
    assert ended.data["duration_s"] == pytest.approx(4.0)
    assert ended.data["first_action_delay_s"] == pytest.approx(4.0)
    assert all(e.t_wall - e.t_mono == pytest.approx(clock.wall_offset) for e in sink.events)


def test_condition_ends_after_the_configured_number_of_fleet_steps():
    fleet, backend, tasks, sink, _ = make(controller=NeverAsk(action=0.2), steps=350, horizon=60)
    fleet.human_gated = False
    n = 0
    while not fleet.finished:
        backend.execute(fleet, fleet.tick())
        n += 1
    assert fleet.fleet_step == 350 and n == 351  # the 351st call ends the condition
    # nobody asked for help: every robot stepped once per fleet time step
    assert fleet.counters.robot_actions == 3 * 350
    assert len(sink.of_type("robot_action")) == 3 * 350
    # steps are numbered from 1: step k's events carry fleet_step k (the export's fallback for
    # a run without condition_end, the largest fleet_step, relies on it)
    steps = [e.fleet_step for e in sink.of_type("robot_action")]
    assert min(steps) == 1 and max(steps) == 350
    end = sink.of_type("condition_end")
    assert len(end) == 1 and end[0].data["reason"] == "done" and end[0].data["steps"] == 350
    # x grows 0.02 per step: success after 50 steps, then a reset
    assert fleet.counters.robot_successes == 3 * 7
    assert all(r.mode is Mode.STOPPED for r in fleet.robots)
    assert fleet.tick() == []


def test_episode_end_under_human_control_returns_the_robot_and_resets():
    fleet, backend, tasks, sink, _ = make(
        n=1, controller=ScriptedController(ask_from=0.0, ask_to=2.0, cede_after=99)
    )
    backend.execute(fleet, fleet.tick())
    assert fleet.serving == 0
    for _ in range(10):  # 10 presses of 's' (+1 x each -> 0.1): success at x = 1
        backend.execute(fleet, fleet.human_key(0, "s")[0])
    assert fleet.serving is None
    ended = sink.of_type("help_ended")[-1]
    assert ended.data["how"] == "episode_end" and ended.data["why"] == "success"
    assert fleet.robots[0].successes == 1 and fleet.robots[0].mode is Mode.AUTONOMOUS
    assert tasks[0].resets[-1] != tasks[0].resets[0]  # a new seed for the new episode
    ep = sink.of_type("episode_end")[-1]
    assert ep.data["human_actions"] == 10 and ep.data["robot_actions"] == 0 and ep.data["success"]


def test_teleop_keys_map_to_actions_and_gripper_toggles():
    fleet, backend, tasks, sink, _ = make(
        n=1, controller=ScriptedController(ask_from=0.0, ask_to=2.0, cede_after=99)
    )
    backend.execute(fleet, fleet.tick())
    cmds, _ = fleet.human_key(0, " ")
    np.testing.assert_array_equal(cmds[0].action, [0, 0, 0, 0, 1.0])  # closes
    backend.execute(fleet, cmds)
    cmds, _ = fleet.human_key(0, "W")
    np.testing.assert_array_equal(cmds[0].action, [-1.0, 0, 0, 0, 1.0])  # -x, still closed
    backend.execute(fleet, cmds)
    cmds, why = fleet.human_key(0, "q")
    assert cmds == [] and "unknown" in why
    keys = sink.of_type("key_press")
    assert [k.data["accepted"] for k in keys] == [True, True, False]
    acts = sink.of_type("human_action")
    assert [a.data["key"] for a in acts] == [" ", "W"]
    assert acts[0].arrays["obs"].shape == (3,) and "state" in acts[0].arrays


def test_presses_while_the_robot_moves_are_buffered_then_refused():
    fleet, backend, tasks, sink, _ = make(
        n=1, controller=ScriptedController(ask_from=0.0, ask_to=2.0, cede_after=99)
    )
    backend.execute(fleet, fleet.tick())
    first, why = fleet.human_key(0, "s")
    assert why == "ok"  # not executed yet: the robot is busy
    outcomes = [fleet.human_key(0, "s")[1] for _ in range(5)]
    assert outcomes == ["queued", "queued", "queued", "busy", "busy"]
    backend.execute(fleet, first)  # runs the first and then the three buffered presses
    assert tasks[0].steps == 4
    refused = [k for k in sink.of_type("key_press") if not k.data["accepted"]]
    assert len(refused) == 2 and all("busy" in k.data["why"] for k in refused)


def test_human_gated_take_over_and_hand_back():
    fleet, backend, tasks, sink, _ = make(controller=NeverAsk())
    assert fleet.human_gated
    backend.execute(fleet, fleet.tick())
    backend.execute(fleet, fleet.take_over(1, source="key"))
    assert fleet.serving == 1 and fleet.robots[1].mode is Mode.HUMAN
    before = tasks[1].steps
    for _ in range(3):
        backend.execute(fleet, fleet.tick())
    assert tasks[1].steps == before  # held: waits for keys
    assert tasks[0].steps == 4
    backend.execute(fleet, fleet.human_key(1, "s")[0])
    backend.execute(fleet, fleet.take_over(2))  # switching robots hands robot 1 back
    assert fleet.robots[1].mode is Mode.AUTONOMOUS and fleet.serving == 2
    backend.execute(fleet, fleet.hand_back(2))
    assert fleet.serving is None
    assert [e.robot for e in sink.of_type("takeover")] == [1, 2]
    hb = sink.of_type("handback")
    assert [e.robot for e in hb] == [1, 2] and hb[0].data["human_actions"] == 1
    assert fleet.counters.context_switches == 4
    with pytest.raises(ThriftyError, match="robot-gated|human-gated"):
        make(controller=ScriptedController())[0].take_over(0)


def test_condition_end_closes_open_requests():
    fleet, backend, tasks, sink, _ = make(
        n=2, controller=ScriptedController(ask_from=0.0, ask_to=2.0), steps=2
    )
    backend.execute(fleet, fleet.tick())
    assert fleet.serving == 0 and fleet.queue.robots() == [1]
    backend.execute(fleet, fleet.tick())
    backend.execute(fleet, fleet.tick())
    assert fleet.finished
    ends = sink.of_type("help_ended")
    assert {(e.robot, e.data["how"], e.data["served"]) for e in ends} == {
        (0, "condition_end", True),
        (1, "condition_end", False),
    }
    assert fleet.human_key(0, "s")[1] == "not under human control"


def test_headless_run_is_algorithm_one_with_a_scripted_responder():
    clock = FakeClock()
    sink = ListSink()
    ctrl = ScriptedController(ask_from=0.3, ask_to=0.5, cede_after=2, action=0.5)
    fleet = Fleet(1, ctrl, Emitter(sink, clock), steps=30)
    task = FakeTask(horizon=40)
    labels = []
    fleet.on_label = labels.append
    run_headless(fleet, LocalBackend([task]), ExpertResponder())
    assert fleet.finished
    # each episode: 0.0 -> 0.3 by robot (6 steps of 0.05), ask, 2 expert steps (+0.2), cede,
    # then the robot finishes (0.5 -> 1.0, 10 steps)
    eps = sink.of_type("episode_end")
    assert eps and all(e.data["success"] for e in eps)
    assert eps[0].data["human_actions"] == 2 and eps[0].data["robot_actions"] == 16
    human = [lab for lab in labels if lab.mode is Control.HUMAN]
    assert human and all(lab.action[0] == 1.0 for lab in human)
    assert ctrl.episodes_ended == len(eps)


def test_headless_human_gated_with_a_simulated_gate():
    clock = FakeClock()
    sink = ListSink()
    fleet = Fleet(2, NeverAsk(action=0.5), Emitter(sink, clock), steps=40)
    tasks = [FakeTask(horizon=60), FakeTask(horizon=60)]
    run_headless(fleet, LocalBackend(tasks), ExpertResponder(take_over_at=0.5, hand_back_after=3))
    assert sink.of_type("takeover") and sink.of_type("handback")
    assert fleet.counters.human_actions > 0 and fleet.counters.robot_successes >= 1


def test_bad_robot_index():
    fleet, *_ = make(n=2)
    with pytest.raises(ThriftyError, match="no robot 5"):
        fleet.human_key(5, "w")


def test_reset_commands_carry_seeds_from_the_injected_function():
    clock = FakeClock()
    fleet = Fleet(2, ScriptedController(), Emitter(ListSink(), clock), seeds=lambda r, e: 100 * r + e)
    cmds = fleet.start()
    assert [c.seed for c in cmds if isinstance(c, Reset)] == [0, 100]


def test_deferred_events_keep_order_and_are_written_on_exit():
    sink = ListSink()
    em = Emitter(sink, FakeClock())
    seen = []
    em.add_listener(lambda ev: seen.append(ev.type))
    with em.deferred():
        em(E.Note(text="a"))
        with em.deferred():  # nested: written by the outermost block
            em(E.Note(text="b"))
        assert sink.events == [] and seen == []
    assert [e.data["text"] for e in sink.events] == ["a", "b"] and seen == ["note", "note"]
    em(E.Note(text="c"))  # not deferred: written at once
    assert len(sink.events) == 3


def test_deferred_write_errors_propagate():
    class Broken:
        def emit(self, ev):
            raise OSError("disk full")

    em = Emitter(Broken(), FakeClock())
    with pytest.raises(OSError, match="disk full"):
        with em.deferred():
            em(E.Note(text="x"))


def test_stored_counters_never_lead_the_file():
    # Fleet.counters folds an event when the fleet emits it; Fleet.stored_counters when the
    # emitter has written it. Inside a deferred block (the realtime driver's loop) the first is
    # ahead; what the pages show (stored_counters) is exactly the file's fold at every moment.
    from thrifty_core.counters import Counters

    class FailingAfter:
        def __init__(self, n):
            self.events, self.n = [], n

        def emit(self, ev):
            if len(self.events) >= self.n:
                raise OSError("disk full")
            self.events.append(ev)

    def file_fold(sink):
        c = Counters()
        for ev in sink.events:
            c.apply(ev)
        return c.as_dict()

    clock = FakeClock()
    sink = FailingAfter(10**9)
    fleet = Fleet(2, ScriptedController(cede_after=1), Emitter(sink, clock), steps=60)
    backend = LocalBackend([FakeTask(horizon=8) for _ in range(2)])
    backend.execute(fleet, fleet.start())
    ahead = 0
    for _ in range(40):
        with fleet.emit.deferred():
            cmds = fleet.tick()
            backend.execute(fleet, cmds)
            for r in fleet.robots:
                if r.mode is Mode.HUMAN:
                    backend.execute(fleet, fleet.human_key(r.id, "s")[0])
            ahead += fleet.counters.as_dict() != fleet.stored_counters.as_dict()
            assert fleet.stored_counters.as_dict() == file_fold(sink)
        assert fleet.stored_counters.as_dict() == fleet.counters.as_dict() == file_fold(sink)
        clock.advance(0.05)
    assert ahead > 0  # the live fold did lead inside the blocks
    assert fleet.counters.help_requests > 0 and fleet.counters.human_actions > 0
    # a write that fails is not counted by what the pages show
    sink.n = len(sink.events)
    with pytest.raises(OSError, match="disk full"):
        with fleet.emit.deferred():
            backend.execute(fleet, fleet.tick())
    assert fleet.stored_counters.as_dict() == file_fold(sink)
