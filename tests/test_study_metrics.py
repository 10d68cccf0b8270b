"""Derived metrics from a hand-made event sequence with known answers."""

import dataclasses

import pytest

from study.metrics import condition_metrics, mean_sd, union_length
from thrifty_core import events as ev
from thrifty_core.events import Emitter, FakeClock, ListSink


def _run():
    clock = FakeClock(100.0)
    sink = ListSink()
    em = Emitter(sink, clock)
    at = lambda t: setattr(clock, "now", 100.0 + t)  # noqa: E731 - a one-line local helper
    at(0)
    em(ev.ConditionStart(algorithm="thrifty"))
    at(1)
    em(ev.RobotAction(robot=0, fleet_step=0))
    at(1)
    em(ev.HelpRequest(robot=0, fleet_step=0, reason="novelty", queue_position=1))
    at(2)
    em(ev.HelpRequest(robot=1, fleet_step=1, reason="novelty", queue_position=1))
    at(3)
    em(
        ev.HelpRequest(robot=0, fleet_step=1, reason="novelty", queue_position=1)
    )  # duplicate while waiting: ignored
    at(4)
    em(ev.HelpServed(robot=0, fleet_step=2, wait_s=0.0))  # wait 3
    at(5)
    em(ev.HumanAction(robot=0, fleet_step=2))
    at(6)
    em(ev.HumanAction(robot=0, fleet_step=3))
    at(7)
    em(ev.HelpEnded(robot=0, fleet_step=3, how="cede"))  # teleop 4..7
    at(7)
    em(ev.HelpServed(robot=1, fleet_step=3, wait_s=0.0))  # wait 5
    at(8)
    em(ev.GameMatch(pairs=1, face=0, game=0))
    at(9)
    em(ev.Success(robot=1, fleet_step=4))
    at(9)
    em(ev.EpisodeEnd(robot=1, fleet_step=4, success=True, steps=1, human_actions=0, robot_actions=1))
    at(9)
    em(ev.HelpEnded(robot=1, fleet_step=4, how="episode_end"))  # teleop 7..9
    at(10)
    em(ev.HelpRequest(robot=2, fleet_step=5, reason="novelty", queue_position=1))  # never served
    at(11)
    em(ev.Takeover(robot=2, fleet_step=5, source="button"))  # open until the end: 11..14
    at(12)
    em(ev.GameMatch(pairs=2, face=0, game=0))
    at(12)
    em(ev.RobotAction(robot=1, fleet_step=6))
    at(13)
    em(ev.HelpRequest(robot=1, fleet_step=7, reason="novelty", queue_position=1))
    at(14)
    em(ev.HelpEnded(robot=1, fleet_step=7, how="condition_end", served=False))
    at(14)
    em(ev.ConditionEnd(reason="done", steps=350))
    return sink.events


def test_known_numbers():
    m = condition_metrics(_run())
    assert m.fleet_steps == 350
    assert m.robot_successes == 1 and m.pairs_found == 2 and m.episodes == 1
    assert m.help_requests == 5
    assert m.interventions == 3  # 2 served + 1 takeover
    assert m.human_actions == 2 and m.robot_actions == 2
    assert m.human_teleop_s == pytest.approx(3 + 2 + 3)
    assert m.total_s == pytest.approx(14.0)
    assert m.queue_wait_mean_s == pytest.approx(4.0)
    assert m.queue_wait_max_s == pytest.approx(5.0)
    assert m.context_switches == 5  # 3 robot->human + 2 human->robot (unserved end: none)


def test_without_end_events():
    evs = [e for e in _run() if e.type not in ("condition_end", "condition_start")]
    m = condition_metrics(evs)
    assert m.fleet_steps == 7  # the largest fleet_step (the fleet numbers its steps from 1)
    assert m.total_s == pytest.approx(14.0 - 1.0)
    assert m.human_teleop_s == pytest.approx(3 + 2 + 3)  # takeover closes at the last event
    assert m.context_switches == 5 and m.interventions == 3
    empty = condition_metrics([])
    assert empty.total_s is None and empty.queue_wait_mean_s is None and empty.fleet_steps == 0


def test_union_and_stats():
    assert union_length([(0, 2), (1, 3), (5, 6), (6, 6)]) == pytest.approx(4.0)
    assert mean_sd([]) == (None, None)
    assert mean_sd([3.0]) == (3.0, None)
    m, sd = mean_sd([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5 and sd == pytest.approx(1.2909944)


def test_repeated_takeover_counts_once():
    clock = FakeClock()
    sink = ListSink()
    em = Emitter(sink, clock)
    em(ev.ConditionStart())
    em(ev.Takeover(robot=0, source="button"))
    clock.advance(2)
    em(ev.Takeover(robot=0, source="button"))  # already under control
    clock.advance(1)
    em(ev.Handback(robot=0, how="hand_back"))
    em(ev.Handback(robot=0, how="hand_back"))  # nothing open
    clock.advance(1)
    em(ev.ConditionEnd(reason="done"))
    m = condition_metrics(sink.events)
    assert m.interventions == 1 and m.context_switches == 2
    assert m.human_teleop_s == pytest.approx(3.0) and m.total_s == pytest.approx(4.0)


def test_pairs_found_are_empty_without_a_game_and_zero_with_one():
    """A human-gated condition has no Concentration game: its pairs found are None (empty in
    the export, left out of the report's means and tests), not a 0 that a test would compare."""
    from study.metrics import condition_metrics, operator_metrics
    from thrifty_core import events as E

    def at(e, t):
        return dataclasses.replace(e, t_mono=t, t_wall=t)

    no_game = [at(E.ConditionStart(planned_steps=2), 0.0), at(E.ConditionEnd(reason="done", steps=2), 1.0)]
    m = condition_metrics(no_game)
    assert m.pairs_found is None and m.fleet_steps == 2
    assert operator_metrics(no_game)[0].pairs_found is None
    game = no_game[:1] + [at(E.GameNew(cards=12, game=1), 0.5)] + no_game[1:]
    assert condition_metrics(game).pairs_found == 0 and operator_metrics(game)[0].pairs_found == 0
    found = game[:2] + [at(E.GameMatch(face=1, pairs=1, total_pairs=1, game=1), 0.7)] + game[2:]
    assert condition_metrics(found).pairs_found == 1
    # a seat's own game does not make the participant's game exist
    seat = no_game[:1] + [at(E.GameNew(cards=12, game=1, operator=2), 0.5)] + no_game[1:]
    assert condition_metrics(seat).pairs_found is None
    assert [o.pairs_found for o in operator_metrics(seat, operators=3)] == [None, None, 0]
