"""Allocation policies and the M-operator allocator (thrifty_core/fleet/allocation.py): pure,
no simulator; hand-computed rankings and generated fleets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from thrifty_core.fleet.allocation import (
    POLICIES,
    AllocationError,
    Allocator,
    Candidate,
    CurPolicy,
    FifoPolicy,
    FleetThriftyPolicy,
    RandomPolicy,
    make_policy,
)


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def idle(n: int) -> list[Candidate]:
    return [Candidate(robot=i) for i in range(n)]


def test_fifo_ranks_requests_in_the_order_they_were_made():
    cands = [
        Candidate(0, requested_seq=7),
        Candidate(1),
        Candidate(2, requested_seq=3),
        Candidate(3, violated=True),  # a violation without a request: behind every request
        Candidate(4, requested_seq=5),
    ]
    assert FifoPolicy().rank(cands, operators=1, rng=rng()) == [2, 4, 0, 3]


def test_fifo_one_operator_holds_a_robot_until_it_is_released():
    alloc = Allocator(FifoPolicy(), robots=3, operators=1, rng=rng())
    a = alloc.step(0, [Candidate(0), Candidate(1, requested_seq=0), Candidate(2, requested_seq=1)])
    assert [(x.operator, x.robot) for x in a.assignments] == [(0, 1)]
    assert [x.robot for x in a.started] == [1]
    # robot 2 asks too and robot 1's request is gone from the ranking: FIFO does not preempt
    for t in range(1, 5):
        a = alloc.step(t, [Candidate(0), Candidate(1), Candidate(2, requested_seq=1)])
        assert a.operator_of(1) == 0 and a.operator_of(2) is None and not a.ended
    ended = alloc.release(1, 5)
    assert ended is not None and ended.since_step == 0
    a = alloc.step(5, [Candidate(0), Candidate(1), Candidate(2, requested_seq=1)])
    assert a.operator_of(2) == 0 and a.started[0].since_step == 5


def test_two_operators_serve_the_two_oldest_requests():
    alloc = Allocator(FifoPolicy(), robots=4, operators=2, rng=rng())
    c = [
        Candidate(0, requested_seq=2),
        Candidate(1, requested_seq=0),
        Candidate(2, requested_seq=1),
        Candidate(3),
    ]
    a = alloc.step(0, c)
    assert {(x.operator, x.robot) for x in a.assignments} == {(0, 1), (1, 2)}
    alloc.release(2, 1)  # robot 2's help ended: it asks no more
    c[2] = Candidate(2)
    a = alloc.step(1, c)
    assert {(x.operator, x.robot) for x in a.assignments} == {(0, 1), (1, 0)}


def test_fleet_thrifty_ranks_by_the_z_score_mix():
    p = FleetThriftyPolicy(alpha=0.5)
    cands = [
        Candidate(0, risk=0.1, novelty=0.1),
        Candidate(1, risk=0.9, novelty=0.2),
        Candidate(2, risk=0.2, novelty=0.8),
        Candidate(3, risk=0.5, novelty=0.5),
    ]
    # by hand: risk mean .425 sd .2947; novelty mean .4 sd .2739
    zr = [(r - 0.425) / math.sqrt(np.var([0.1, 0.9, 0.2, 0.5])) for r in (0.1, 0.9, 0.2, 0.5)]
    zn = [(n - 0.4) / math.sqrt(np.var([0.1, 0.2, 0.8, 0.5])) for n in (0.1, 0.2, 0.8, 0.5)]
    mix = [0.5 * a + 0.5 * b for a, b in zip(zr, zn)]
    expect = [i for i in sorted(range(4), key=lambda i: -mix[i]) if mix[i] > 0]
    assert p.rank(cands, operators=2, rng=rng()) == expect == [1, 2, 3]
    # alpha = 1: risk only
    assert FleetThriftyPolicy(alpha=1.0).rank(cands, operators=2, rng=rng()) == [1, 3]


def test_fleet_thrifty_keeps_running_statistics_across_steps():
    p = FleetThriftyPolicy(alpha=1.0)
    p.rank([Candidate(0, risk=10.0), Candidate(1, risk=10.0)], operators=1, rng=rng())
    # after two large values, 1.0 is below the running mean: not ranked
    assert p.rank([Candidate(0, risk=1.0), Candidate(1, risk=0.0)], operators=1, rng=rng()) == []


def test_cur_is_lexicographic_constraint_uncertainty_risk():
    cands = [
        Candidate(0, risk=0.9, novelty=0.1),
        Candidate(1, risk=0.1, novelty=0.5),
        Candidate(2, risk=0.0, novelty=0.0, violated=True),
        Candidate(3, risk=0.0, novelty=0.0),
        Candidate(4, risk=0.95, novelty=0.1),
    ]
    assert CurPolicy().rank(cands, operators=2, rng=rng()) == [2, 1, 4, 0]
    # thresholds zero values out; robot 0 and 4 fall below the risk threshold 0.99 and novelty 0.2
    assert CurPolicy(risk_threshold=0.99, novelty_threshold=0.2).rank(cands, operators=2, rng=rng()) == [2, 1]


def test_random_is_seeded_and_bounded_by_the_operators():
    a = [RandomPolicy(busy_mean=2, busy_sd=1).rank(idle(8), operators=3, rng=rng(5)) for _ in range(2)]
    assert a[0] == a[1]
    r = rng(1)
    for _ in range(200):
        ranked = RandomPolicy(busy_mean=2, busy_sd=2).rank(idle(8), operators=3, rng=r)
        assert len(ranked) <= 3 and len(set(ranked)) == len(ranked)


def test_min_intervention_time_keeps_an_operator_on_a_robot():
    alloc = Allocator(CurPolicy(), robots=2, operators=1, min_intervention_steps=3, rng=rng())
    a = alloc.step(0, [Candidate(0, novelty=0.9), Candidate(1)])
    assert a.operator_of(0) == 0
    # robot 1 becomes more urgent at once; the operator stays for t_T = 3 steps
    for t in (1, 2):
        a = alloc.step(t, [Candidate(0, novelty=0.1), Candidate(1, novelty=0.9)])
        assert a.operator_of(0) == 0
    a = alloc.step(3, [Candidate(0, novelty=0.1), Candidate(1, novelty=0.9)])
    assert a.operator_of(1) == 0 and [x.robot for x in a.ended] == [0]


def test_a_violation_needs_a_hard_reset_of_t_R_steps():
    alloc = Allocator(CurPolicy(), robots=2, operators=1, hard_reset_steps=2, rng=rng())
    a = alloc.step(0, [Candidate(0, violated=True), Candidate(1, novelty=5.0)])
    assert a.operator_of(0) == 0 and a.resetting == (0,)
    assert not alloc.reset_done(0)
    a = alloc.step(1, [Candidate(0, violated=True), Candidate(1, novelty=5.0)])
    assert a.operator_of(0) == 0 and not alloc.reset_done(0)  # operator locked while resetting
    a = alloc.step(2, [Candidate(0, violated=True), Candidate(1, novelty=5.0)])
    assert alloc.reset_done(0) and alloc.resetting == ()
    a = alloc.step(3, [Candidate(0), Candidate(1, novelty=5.0)])
    assert a.operator_of(1) == 0


def test_an_away_operator_keeps_a_fifo_robot_and_gets_no_new_one():
    alloc = Allocator(FifoPolicy(), robots=3, operators=2, rng=rng())
    c = [Candidate(0, requested_seq=0), Candidate(1, requested_seq=1), Candidate(2, requested_seq=2)]
    alloc.step(0, c)
    alloc.set_away(0, True)
    a = alloc.step(1, c)
    assert a.operator_of(0) == 0  # the robot waits with its (absent) operator under FIFO
    alloc.release(1, 2)
    c[1] = Candidate(1)
    a = alloc.step(2, c)
    assert a.operator_of(2) == 1 and a.robot_of(0) == 0
    alloc.release(0, 3)
    c[0] = Candidate(0, requested_seq=3)  # robot 0 asks again
    a = alloc.step(3, c)
    assert a.operator_of(0) is None  # nobody at seat 0, seat 1 busy: robot 0 waits


def test_an_away_operator_loses_the_robot_under_a_preemptive_policy():
    alloc = Allocator(CurPolicy(), robots=3, operators=2, rng=rng())
    c = [Candidate(0, novelty=0.9), Candidate(1, novelty=0.5), Candidate(2)]
    alloc.step(0, c)
    alloc.set_away(0, True)
    a = alloc.step(1, c)
    assert a.robot_of(0) is None and a.operator_of(0) == 1


@pytest.mark.parametrize(
    ("robots", "operators", "match"),
    [
        (3, 4, "more than robots"),
        (3, 0, "operators must be >= 1"),
        (100, 2, "configured maximum"),
        (0, 1, "robots"),
    ],
)
def test_impossible_fleets_are_refused_in_one_line(robots, operators, match):
    with pytest.raises(AllocationError, match=match) as e:
        Allocator(FifoPolicy(), robots=robots, operators=operators, rng=rng(), max_robots=64)
    assert "\n" not in str(e.value)


def test_unknown_policies_and_parameters_are_refused():
    with pytest.raises(AllocationError, match="unknown allocation 'lifo'; choose from fifo"):
        make_policy("lifo")
    with pytest.raises(AllocationError, match="fleet-thrifty"):
        make_policy("fleet-thrifty", beta=1.0)
    with pytest.raises(AllocationError, match="alpha"):
        make_policy("fleet-thrifty", alpha=2.0)
    assert set(POLICIES) == {"fifo", "fleet-thrifty", "cur", "random"}


candidate = st.builds(
    lambda robot, seq, risk, nov, v: Candidate(robot, seq, risk, nov, v),
    st.just(0),
    st.one_of(st.none(), st.integers(0, 50)),
    st.floats(0, 1),
    st.floats(0, 1),
    st.booleans(),
)


@settings(max_examples=60, deadline=None)
@given(
    policy=st.sampled_from(sorted(POLICIES)),
    robots=st.integers(1, 7),
    data=st.data(),
)
def test_invariants_hold_for_every_policy_on_generated_fleets(policy, robots, data):
    operators = data.draw(st.integers(1, robots))
    t_T = data.draw(st.integers(0, 3))
    alloc = Allocator(
        make_policy(policy),
        robots=robots,
        operators=operators,
        min_intervention_steps=t_T,
        hard_reset_steps=2,
        rng=rng(1),
    )
    since: dict[int, int] = {}
    for t in range(12):
        cands = [
            Candidate(i, c.requested_seq, c.risk, c.novelty, c.violated)
            for i, c in enumerate(data.draw(st.lists(candidate, min_size=robots, max_size=robots)))
        ]
        if data.draw(st.booleans()):
            alloc.release(data.draw(st.integers(0, robots - 1)), t)
        a = alloc.step(t, cands)
        ops = [x.operator for x in a.assignments]
        bots = [x.robot for x in a.assignments]
        assert len(set(ops)) == len(ops) <= operators  # an operator holds at most one robot
        assert len(set(bots)) == len(bots)  # a robot has at most one operator
        assert all(0 <= o < operators and 0 <= r < robots for o, r in zip(ops, bots))
        for x in a.ended:  # no pair ends before t_T unless released
            assert t - x.since_step >= t_T or not POLICIES[policy].preemptive
        for x in a.assignments:
            if x.operator in since and since[x.operator] != x.since_step:
                assert x in a.started
        since = {x.operator: x.since_step for x in a.assignments}


def test_fleet_metrics_by_hand():
    from thrifty_core.fleet.fleet_metrics import FleetStepRecord, rohe, summarize

    recs = [
        FleetStepRecord(0, pairs=2, human_actions=2, idle=1),
        FleetStepRecord(1, pairs=1, human_actions=0, idle=2, violations=1),
        FleetStepRecord(2, pairs=0, successes=2),
        FleetStepRecord(3, pairs=1, human_actions=1, successes=1),
    ]
    m = summarize(recs, robots=6, operators=2, step_s=0.5)
    assert (m.steps, m.successes, m.violations, m.human_actions) == (4, 3, 1, 3)
    assert m.idle_s == 1.5
    assert m.operator_busy == 4 / 8
    assert m.rohe == (2 / 6) * 3 / (1 + 4) == rohe(3, 4, robots=6, operators=2)
    assert m.row()["rohe"] == 0.2


def test_the_fleets_helpers_assign_pin_and_serve_requests():
    alloc = Allocator(CurPolicy(), robots=3, operators=2, rng=rng(), serve_requests=True)
    assert alloc.free_operators() == [0, 1]
    alloc.assign(1, 2, step=0)
    assert alloc.robot_of(1) == 2 and alloc.free_operators() == [0]
    with pytest.raises(AllocationError, match="already holds"):
        alloc.assign(1, 0, step=0)
    with pytest.raises(AllocationError, match="already has operator"):
        alloc.assign(0, 2, step=0)
    # robot 0 asked but cur does not rank it (all zero): serve_requests puts it after the ranking
    a = alloc.step(1, [Candidate(0, requested_seq=4), Candidate(1), Candidate(2, novelty=0.5)])
    assert a.operator_of(0) == 0 and a.operator_of(2) == 1
    # a pinned robot keeps its operator although the policy no longer wants it
    alloc.pin(2, True)
    a = alloc.step(2, [Candidate(0, requested_seq=4), Candidate(1, novelty=0.9), Candidate(2)])
    assert a.operator_of(2) == 1 and not a.ended
    alloc.pin(2, False)
    a = alloc.step(3, [Candidate(0, requested_seq=4), Candidate(1, novelty=0.9), Candidate(2)])
    assert a.operator_of(2) is None and a.operator_of(1) == 1
    # without serve_requests the unranked request is not served
    plain = Allocator(CurPolicy(), robots=2, operators=1, rng=rng())
    assert plain.step(0, [Candidate(0, requested_seq=0), Candidate(1)]).assignments == ()
