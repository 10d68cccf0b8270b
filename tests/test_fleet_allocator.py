"""The fleet with an allocator: FIFO with one operator is the paper's study event for event
(a golden file recorded before the change), M operators, preemptive policies and constraint
violations, on fake tasks and a fake clock."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fakes import ExpertResponder, FakeTask, NeverAsk, ScriptedController
from fleet_golden import GOLDEN, runs

from thrifty_core.errors import ThriftyError
from thrifty_core.events import Emitter, FakeClock, ListSink, decode_event
from thrifty_core.fleet import Fleet, LocalBackend, Mode, run_headless
from thrifty_core.fleet.allocation import AllocationError

PERSON_EVENTS = {"help_served", "help_ended", "takeover", "handback", "human_action"}


def _without_operator(events):
    out = []
    for e in events:
        data = dict(e["data"])
        if e["type"] in PERSON_EVENTS:
            op = data.pop("operator")
            unserved = e["type"] == "help_ended" and data.get("served") is False
            assert op == (None if unserved else 0), e
        else:
            assert "operator" not in data, e
        out.append(dict(e, data=data))
    return out


def _without_operator_or_none(events):
    return [dict(e, data={k: v for k, v in e["data"].items() if k != "operator"}) for e in events]


@pytest.mark.parametrize("kind", ["robot-gated", "human-gated"])
def test_fifo_with_one_operator_gives_the_events_of_before(kind):
    """The same seeded run as at b16baf9 (tests/data/fleet_golden.json): every event, its
    order, robot, fleet step, times, data and arrays; the only differences are the new
    ``operator`` field, 0 wherever a person acts, and condition_end's ``total_pairs_found``,
    absent since 2026-12-18 for a run without a Concentration game (this one: it was 0)."""
    before = json.loads(GOLDEN.read_text(encoding="utf-8"))[kind]
    for e in before:
        if e["type"] == "condition_end":
            assert e["data"].pop("total_pairs_found") == 0
    now = runs()[kind]
    assert len(now) == len(before)
    assert _without_operator(now) == before
    # the explicit defaults give the same run
    assert runs(operators=1, allocation="fifo")[kind] == now
    if kind == "robot-gated":  # and the comparison can fail: a second operator changes the run
        assert _without_operator_or_none(runs(operators=2)[kind]) != before


def test_old_rows_without_an_operator_read_as_operator_zero():
    e = decode_event("help_served", {"wait_s": 1.0, "reason": "novelty", "queue_left": 0}, robot=1)
    h = decode_event("human_action", {"mode": 1, "key": "w"}, robot=0)
    t = decode_event("takeover", {"source": "key"}, robot=2)
    assert e.data["operator"] == h.data["operator"] == t.data["operator"] == 0


def fleet(n=4, m=2, steps=60, controller=None, **kw):
    clock = FakeClock()
    sink = ListSink()
    f = Fleet(
        n,
        controller or ScriptedController(cede_after=3),
        Emitter(sink, clock),
        steps=steps,
        operators=m,
        **kw,
    )
    tasks = [FakeTask(horizon=30, start=0.05 * i) for i in range(n)]
    return f, LocalBackend(tasks), tasks, sink, clock


def test_two_operators_serve_the_two_oldest_requests_at_once():
    f, backend, tasks, sink, _ = fleet(n=3, m=2, controller=ScriptedController(cede_after=99))
    for t in tasks:
        t.start = 0.3  # everyone asks at the first step
    backend.execute(f, f.start())
    backend.execute(f, f.tick())
    assert f.held() == {0: 0, 1: 1} and f.queue.robots() == [2]
    assert f.serving == 0 and f.robot_of(1) == 1
    served = sink.of_type("help_served")
    assert [(e.robot, e.data["operator"]) for e in served] == [(0, 0), (1, 1)]
    # each operator acts only on its own robot
    assert f.human_action(1, np.ones(5), operator=0)[1] == "held by another operator"
    cmds, why = f.human_key(1, "s", operator=1)
    assert why == "ok"
    backend.execute(f, cmds)
    (act,) = sink.of_type("human_action")
    assert act.robot == 1 and act.data["operator"] == 1
    refused = f.human_key(0, "s", operator=1)
    assert refused[1] == "held by another operator" and not sink.of_type("key_press")[-1].data["accepted"]
    with pytest.raises(ThriftyError, match="no operator 2"):
        f.human_key(0, "s", operator=2)


def test_run_headless_serves_every_operator():
    f, backend, _, sink, _ = fleet(n=4, m=2)
    run_headless(f, backend, ExpertResponder())
    ops = {e.data["operator"] for e in sink.of_type("help_served")}
    assert ops == {0, 1}
    # never two robots for one operator, never two operators for one robot
    open_: dict[int, int] = {}
    for e in sink.events:
        if e.type == "help_served":
            assert e.data["operator"] not in open_.values() and e.robot not in open_
            open_[e.robot] = e.data["operator"]
        elif e.type == "help_ended" and e.data.get("served"):
            assert open_.pop(e.robot) == e.data["operator"]


def test_human_gated_operators_take_different_robots():
    f, backend, *_ = fleet(n=3, m=2, controller=NeverAsk())
    backend.execute(f, f.start())
    backend.execute(f, f.tick())
    backend.execute(f, f.take_over(0, operator=0))
    backend.execute(f, f.take_over(0, operator=1))  # held by operator 0: nothing happens
    assert f.held() == {0: 0}
    backend.execute(f, f.take_over(2, operator=1))
    assert f.held() == {0: 0, 1: 2}
    backend.execute(f, f.take_over(1, operator=0))  # operator 0 switches: robot 0 handed back
    assert f.held() == {0: 1, 1: 2} and f.robots[0].mode is Mode.AUTONOMOUS


def test_a_take_over_another_operator_asked_for_first_leaves_the_own_robot_held():
    f, backend, _, sink, _ = fleet(n=3, m=2, controller=NeverAsk())
    backend.execute(f, f.start())
    backend.execute(f, f.tick())
    backend.execute(f, f.take_over(2, operator=0))
    cmds = f.tick()  # robots 0 and 1 step: busy until their replies
    assert f.robots[0].busy
    f.take_over(0, operator=1)  # pending until robot 0's step ends
    assert f.take_over(0, operator=0) == []  # operator 1 asked first: operator 0 keeps robot 2
    assert f.held() == {0: 2} and f.robots[2].mode is Mode.HUMAN
    backend.execute(f, cmds)
    assert f.held() == {0: 2, 1: 0}
    assert [(e.robot, e.data["operator"]) for e in sink.of_type("takeover")] == [(2, 0), (0, 1)]
    assert sink.of_type("handback") == []


@pytest.mark.parametrize("policy", ["fleet-thrifty", "cur", "random"])
def test_preemptive_policies_keep_the_invariants(policy):
    f, backend, _, sink, _ = fleet(n=5, m=2, steps=80, allocation=policy, min_intervention_steps=2)
    seen_pairs = []
    run_headless(f, backend, ExpertResponder(), on_tick=lambda fl: seen_pairs.append(fl.held()))
    for held in seen_pairs:
        assert len(set(held.values())) == len(held) <= 2
    served = sink.of_type("help_served")
    assert served and f.counters.human_actions > 0
    assert all(e.data["operator"] in (0, 1) for e in served)


def test_cur_gives_an_operator_to_a_robot_that_did_not_ask_and_preempts_it():
    # novelty = x: robot 3 starts furthest; nobody asks (ask range empty)
    ctrl = ScriptedController(ask_from=5.0, ask_to=5.0, cede_after=99)
    f, backend, tasks, sink, _ = fleet(n=4, m=1, steps=10, allocation="cur", controller=ctrl)
    backend.execute(f, f.start())
    backend.execute(f, f.tick())  # values seen only after the first decisions
    assert f.held() == {0: 3}
    assert sink.of_type("help_served")[0].data["reason"] == "cur"


def test_a_violating_robot_waits_for_an_operator_then_a_hard_reset_then_a_new_episode():
    # constraint: x beyond 0.4 (robot 1 starts at 0.35 and steps +0.05)
    def beyond(obs):
        return "out_of_workspace" if obs[0] > 0.4 + 1e-9 else None

    ctrl = ScriptedController(ask_from=0.3, ask_to=0.3, cede_after=99)  # nobody asks
    clock = FakeClock()
    sink = ListSink()
    f = Fleet(2, ctrl, Emitter(sink, clock), steps=30, operators=1, constraints=beyond, hard_reset_steps=3)
    tasks = [FakeTask(horizon=60, start=-2.0), FakeTask(horizon=60, start=0.35)]
    backend = LocalBackend(tasks)
    backend.execute(f, f.start())
    backend.execute(f, f.tick())  # robot 1: 0.35 -> 0.40, fine
    backend.execute(f, f.tick())  # 0.45: violation; robot 0's help comes at once (free operator)
    (v,) = sink.of_type("constraint_violation")
    assert v.robot == 1 and v.data["constraint"] == "out_of_workspace" and v.data["hard_reset_steps"] == 3
    assert f.robots[1].mode is Mode.HARD_RESET and f.held() == {0: 1}
    steps_before = tasks[1].steps
    for _ in range(3):  # t_R = 3 fleet steps standing still with the operator
        backend.execute(f, f.tick())
        assert f.robots[1].mode is Mode.HARD_RESET and tasks[1].steps == steps_before
    backend.execute(f, f.tick())  # the hard reset is over: episode ends, the robot is reset
    assert f.robots[1].mode is Mode.AUTONOMOUS and f.held() == {}
    assert len(tasks[1].resets) == 2 and f.robots[1].episode == 1 and f.robots[1].violations == 1
    ended = sink.of_type("help_ended")[-1]
    assert ended.data["how"] == "hard_reset" and ended.data["why"] == "out_of_workspace"
    ep = sink.of_type("episode_end")[-1]
    assert ep.robot == 1 and ep.data["success"] is False


def test_a_violation_with_every_operator_busy_holds_still_until_one_is_free():
    def beyond(obs):  # robot 1's autonomous steps (+0.05) land in it; robot 0's presses (+0.1) do not
        return "object_off_table" if 0.4 + 1e-9 < obs[0] < 0.45 + 1e-9 else None

    ctrl = ScriptedController(ask_from=0.0, ask_to=0.1, cede_after=99)  # robot 0 asks at once
    clock = FakeClock()
    sink = ListSink()
    f = Fleet(2, ctrl, Emitter(sink, clock), steps=30, operators=1, constraints=beyond, hard_reset_steps=0)
    tasks = [FakeTask(horizon=60, start=0.0), FakeTask(horizon=60, start=0.35)]
    backend = LocalBackend(tasks)
    backend.execute(f, f.start())
    backend.execute(f, f.tick())  # robot 0 served; robot 1 0.40
    backend.execute(f, f.tick())  # robot 1 violates, the operator is busy: it waits in the queue
    assert f.robots[1].mode is Mode.WAITING and f.queue.robots() == [1]
    for _ in range(3):
        backend.execute(f, f.tick())
    assert tasks[1].steps == 2  # held still
    while f.robots[0].mode is Mode.HUMAN:  # push robot 0 to success: the operator is free
        backend.execute(f, f.human_key(0, "s")[0])
    assert f.held() == {0: 1} and f.robots[1].mode is Mode.HARD_RESET
    backend.execute(f, f.tick())  # t_R = 0: reset at the next fleet step
    assert f.robots[1].mode is Mode.AUTONOMOUS and len(tasks[1].resets) == 2


def test_bad_fleets_are_refused():
    with pytest.raises(AllocationError, match="more than robots"):
        fleet(n=2, m=3)
    with pytest.raises(AllocationError, match="unknown allocation"):
        fleet(allocation="lifo")
    with pytest.raises(ThriftyError, match="robot-gated"):
        fleet(controller=NeverAsk(), allocation="cur")
