"""Validity guards (issue 10): a condition cut short is stored as ``ended_early`` and kept out of
Table 7; the live counters are the export's (one fold, thrifty_core.counters); each condition
records its real-time factor; the robot-gated practice has a rule.

The last test runs real conditions (robosuite workers, the realtime driver, the study store,
speed 0) and compares the live snapshot at each condition's end with its exported row."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import sqlite3
import tempfile
import time
from pathlib import Path

import pytest
from fake_session import small_config
from fakes import ExpertResponder, FakeTask, NeverAsk, ScriptedController

from study.config import config_from_dict
from study.export import export_study
from study.metrics import condition_metrics
from study.protocol import Study
from study.report import write_report
from study.store import SCHEMA_VERSION, StudyStore, apply_migrations
from thrifty_core import events as ev
from thrifty_core.counters import COUNTER_NAMES, Counters, realtime_factor
from thrifty_core.events import Emitter, FakeClock, ListSink
from thrifty_core.fleet import Fleet, LocalBackend, run_headless


def rows_of(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------------------ the counters
def _fleet_run(controller, responder, steps=120, robots=3):
    sink = ListSink()
    clock = FakeClock()
    fleet = Fleet(robots, controller, Emitter(sink, clock), steps=steps)
    run_headless(fleet, LocalBackend([FakeTask(horizon=40) for _ in range(robots)]), responder)
    return fleet, sink


@pytest.mark.parametrize("gated", ["robot", "human"])
def test_live_counters_are_the_export_fold(gated):
    ctrl = ScriptedController(cede_after=3) if gated == "robot" else NeverAsk()
    resp = ExpertResponder() if gated == "robot" else ExpertResponder(take_over_at=0.4, hand_back_after=2)
    fleet, sink = _fleet_run(ctrl, resp)
    live = fleet.counters.as_dict()
    m = condition_metrics(sink.events).as_dict()
    assert set(live) == set(COUNTER_NAMES)
    assert {k: m[k] for k in COUNTER_NAMES} == live
    end = sink.of_type("condition_end")[-1].data
    assert {k: end.get(f"total_{k}") for k in COUNTER_NAMES} == live  # the end event says the same
    assert live["pairs_found"] is None  # these fleets run no Concentration game
    n = lambda t: len(sink.of_type(t))  # noqa: E731 - a one-line local helper
    if gated == "robot":
        assert live["help_requests"] == n("help_request") > 0
        assert live["interventions"] == n("help_served")
    else:  # take-overs are interventions, never help requests (as in conditions.csv)
        assert live["help_requests"] == 0 and live["interventions"] == n("takeover") > 0
    assert live["human_actions"] == n("human_action") > 0 and live["robot_actions"] == n("robot_action")


def test_queued_and_open_requests_at_the_end_are_not_switches():
    """The old live counter added a context switch per *request* (queued or not) and none for a
    period cut at the end, the export the opposite: now both fold the same events."""
    clock = FakeClock()
    sink = ListSink()
    em = Emitter(sink, clock)
    c = Counters()
    ask = {"reason": "novelty", "queue_position": 1}
    for event in [
        ev.ConditionStart(planned_steps=10, speed=1.0, nominal_step_s=0.55),
        ev.HelpRequest(robot=0, **ask),
        ev.HelpRequest(robot=1, **ask),  # robot 1 is never served
        ev.HelpServed(robot=0, wait_s=0.5),
        ev.HumanAction(robot=0),
        ev.HelpEnded(robot=0, how="cede"),
        ev.HelpServed(robot=1, wait_s=1.0),
        ev.HelpEnded(robot=1, how="condition_end"),  # cut off by the end: not a switch
        ev.HelpRequest(robot=2, **ask),
        ev.HelpEnded(robot=2, how="condition_end", served=False),
        ev.GameMatch(face=0, pairs=1, game=0),
        ev.ConditionEnd(reason="done", steps=10),
    ]:
        clock.advance(0.5)
        c.apply(em(event))
    assert c.as_dict() == {
        "help_requests": 3,
        "interventions": 2,
        "context_switches": 3,
        "human_actions": 1,
        "robot_actions": 0,
        "robot_successes": 0,
        "episodes": 0,
        "pairs_found": 1,
    }
    assert c.handed_back == 1
    assert Counters.fold(sink.events).as_dict() == c.as_dict()
    # pace: 10 steps of 0.55 s nominal in 5.5 s -> 1.0x
    assert c.total_s == pytest.approx(5.5) and c.realtime_factor() == pytest.approx(1.0)
    assert realtime_factor(10, None, 5.0) is None  # unpaced
    assert realtime_factor(10, 0.55, 11.0) == pytest.approx(0.5)


# ------------------------------------------------------------------------------ statuses
@pytest.fixture
def study(tmp_path):
    s = Study.create(tmp_path / "s.sqlite", small_config(20), clock=FakeClock(10.0))
    yield s
    s.close()


def _to_condition(s: Study, pid: str):
    step = s.start(pid)
    while step.kind != "condition":  # practice: nothing to record here
        s.complete(pid)
        step = s.next(pid)
    return step


def _run_condition(s: Study, pid: str, planned: int, ran: int, speed=1.0, secs_per_step=0.55):
    em = s.emitter(pid)
    em(ev.ConditionStart(planned_steps=planned, speed=speed, nominal_step_s=0.55 / speed if speed else None))
    for t in range(ran):
        s.clock.advance(secs_per_step)
        em(ev.RobotAction(robot=0, fleet_step=t + 1))
    em(ev.ConditionEnd(reason="done" if ran == planned else "ended by the experimenter", steps=ran))


def test_ended_early_status_and_the_session_goes_on(study):
    pid = study.add_participant("P1")
    step = _to_condition(study, pid)
    _run_condition(study, pid, 20, 7)
    done = study.complete(pid, note="fire alarm", by="experimenter")
    assert done.status == "ended_early" and "ended_early" in done.flags
    assert (done.steps_planned, done.steps_run, done.ended_by, done.reason) == (
        20,
        7,
        "experimenter",
        "fire alarm",
    )
    prog = study.progress(pid)
    assert prog.done == step.index + 1  # counts as done
    assert "ran 7 of 20 fleet steps, ended by the experimenter" in prog.format()
    nxt = study.next(pid)  # the session goes on
    assert nxt is not None and nxt.kind == "condition" and nxt.index == step.index + 1
    _run_condition(study, pid, 20, 20)
    full = study.complete(pid)
    assert full.status == "completed" and (full.steps_planned, full.steps_run) == (20, 20)


def test_conditions_csv_flags_and_report_leaves_out(tmp_path):
    db = tmp_path / "s.sqlite"
    with Study.create(db, small_config(20), clock=FakeClock(10.0)) as s:
        for pid in ("P1", "P2"):
            s.add_participant(pid)
            step = _to_condition(s, pid)
            while step is not None and step.kind == "condition":
                early = pid == "P2" and step.position == 1
                # P2's first part is cut short, and runs slow: 0.5x real time
                _run_condition(s, pid, 20, 5 if early else 20, secs_per_step=1.1 if early else 0.55)
                s.complete(pid, note="participant felt unwell" if early else "", by="experimenter")
                step = s.next(pid)
        first = s.participant("P2").order[0]
    out = export_study(db, tmp_path / "export")
    rows = {(r["participant_id"], r["condition"]): r for r in rows_of(out / "conditions.csv")}
    r = rows[("P2", first)]
    assert (
        r["status"],
        r["steps_planned"],
        r["steps_run"],
        r["fleet_steps"],
        r["ended_by"],
        r["end_reason"],
    ) == ("ended_early", "20", "5", "5", "experimenter", "participant felt unwell")
    assert "ended_early" in r["flags"]
    assert float(r["realtime_factor"]) == pytest.approx(0.5, abs=0.01) and r["pace"] == "slow"
    ok = rows[("P1", first)]
    assert ok["status"] == "completed" and ok["end_reason"] == "" and ok["pace"] == "realtime"
    assert float(ok["realtime_factor"]) == pytest.approx(1.0, abs=0.01) and ok["speed"] == "1.0"

    text = (write_report(db, tmp_path / "report") / "report.md").read_text()
    assert (
        "## Ended early" in text
        and "| P2 | " + first + " | 5 of 20 | experimenter | participant felt unwell |" in text
    )
    table7 = text.split("appendix Table 7)")[1].split("![")[0]
    p1_total = float(ok["total_s"])
    assert f"| {first} (" in table7 and f"{p1_total:.1f} ± n/a" in table7  # P1 only: n = 1
    assert "†" not in table7 and "below 0.9x real time" in text
    summ = [
        x
        for x in rows_of(tmp_path / "report" / "summary.csv")
        if x["condition"] == first and x["metric"] == "total_s"
    ][0]
    assert summ["n"] == "1"
    text2 = (write_report(db, tmp_path / "report2", include_ended_early=True) / "report.md").read_text()
    table7b = text2.split("appendix Table 7)")[1].split("![")[0]
    assert f"{first} (" in table7b and "†" in table7b and "(counted)" in text2
    summ2 = [
        x
        for x in rows_of(tmp_path / "report2" / "summary.csv")
        if x["condition"] == first and x["metric"] == "total_s"
    ][0]
    assert summ2["n"] == "2"


def test_unpaced_conditions_say_so(study):
    pid = study.add_participant("P1")
    _to_condition(study, pid)
    _run_condition(study, pid, 20, 20, speed=0.0)
    run = study.complete(pid)
    m = condition_metrics(list(study.store.iter_events(run.run_id)))
    assert m.speed == 0.0 and m.realtime_factor is None and m.pace == "unpaced"


def test_migration_to_v3_keeps_runs_events_and_references(tmp_path):
    p = tmp_path / "v2.sqlite"
    c = sqlite3.connect(p, isolation_level=None)
    c.execute("PRAGMA foreign_keys=ON")
    assert apply_migrations(c, target=2) == 2
    c.execute(
        "INSERT INTO study VALUES (1, 'old', 0, ?, 'x', 'v0')", (json.dumps(small_config(5).to_dict()),)
    )
    c.execute(
        "INSERT INTO participant (participant_id, idx, id_source, condition_order, created_wall) "
        "VALUES ('P1', 0, 'typed', '[]', 0)"
    )
    c.execute(
        "INSERT INTO condition_run (participant, step_index, kind, status, reason) "
        "VALUES (1, 0, 'condition', 'completed', 'kept')"
    )
    c.execute(
        "INSERT INTO events (participant, condition_run, type, t_mono, t_wall, data) "
        "VALUES (1, 1, 'note', 1.0, 2.0, '{}')"
    )
    c.execute(
        "INSERT INTO tlx (participant, condition, condition_run, tlx_run, mode, scale, value, t_wall) "
        "VALUES (1, 'A', 1, 1, 'paper', 'frustration', 4, 0)"
    )
    c.close()
    with StudyStore.open(p) as st:
        assert st.schema_version() == SCHEMA_VERSION >= 3
        assert st.query("SELECT id, status, reason, steps_run FROM condition_run") == [
            {"id": 1, "status": "completed", "reason": "kept", "steps_run": None}
        ]
        assert [e.run for e in st.iter_events()] == [1]
        assert st.query("PRAGMA foreign_key_check") == []
        assert st.query("PRAGMA foreign_keys")[0]["foreign_keys"] == 1  # switched back on
        with st.transaction("t") as conn:
            conn.execute("UPDATE condition_run SET status = 'ended_early' WHERE id = 1")
        with pytest.raises(Exception, match="CHECK"):
            with st.transaction("t") as conn:
                conn.execute("UPDATE condition_run SET status = 'bogus' WHERE id = 1")
        with pytest.raises(Exception, match="FOREIGN KEY"):  # references are still enforced
            st.record(Emitter(ListSink())("note"), participant=1, run=99)
    assert (tmp_path / "v2.sqlite.schema-v2.bak").is_file()


# ------------------------------------------------------------------------------ practice rule
def test_practice_rule_config_default_and_plan():
    from study.config import PracticeConfig
    from study.protocol import build_plan

    cfg = config_from_dict(
        {
            "study": {"name": "x"},
            "practice": {"robot_gated_min_human_actions": 4},
            "conditions": [{"name": "T", "algorithm": "thrifty"}],
        }
    )
    assert cfg.practice.robot_gated_min_human_actions == 4
    assert (
        small_config(5).practice.robot_gated_min_human_actions
        == PracticeConfig.robot_gated_min_human_actions
        == 1
    )
    step = next(s for s in build_plan(cfg, [0]) if s["kind"] == "practice_robot_gated")
    assert step["params"]["min_interventions"] == 1 and step["params"]["min_human_actions"] == 4
    with pytest.raises(Exception, match="robot_gated_min_human_actions"):
        config_from_dict(
            {
                "study": {"name": "x"},
                "practice": {"robot_gated_min_human_actions": -1},
                "conditions": [{"name": "T", "algorithm": "thrifty"}],
            }
        )


# ------------------------------------------------------------------------------ a real condition
CACHE = Path(os.environ.get("THRIFTY_TEST_CACHE", Path(tempfile.gettempdir()) / "thrifty-test-cache"))
ALWAYS_ASK_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": 1e9, "beta_r": 2.0}


def test_live_snapshot_at_the_end_equals_the_exported_row(tmp_path):
    """Real robosuite workers, the realtime driver at speed 0, the study store, a simulated
    person: at each condition's end the live snapshot's counters are its conditions.csv row."""
    from app.prepare import PrepareConfig, prepare
    from app.session import SessionController
    from study.person import PersonParams, SimulatedPerson
    from thrifty_core.fleet.workers import start_robots

    raw = {
        "study": {"name": "live-vs-export"},
        "defaults": {"fleet_steps": 10, "robots": 2},
        "practice": {
            "concentration": False,
            "operator_demo": False,
            "robot_gated_episode": False,
            "human_gated_exploration": False,
            "robots": 2,
        },
        "concentration": {"study_cards": 12},
        "tlx": {"mode": "paper"},
        "conditions": [
            {"name": "ThriftyDAgger", "algorithm": "thrifty"},
            {"name": "HG-DAgger", "algorithm": "hgdagger", "fleet_steps": 16},
        ],
    }
    db = tmp_path / "study.db"
    study = Study.create(db, config_from_dict(raw))
    pid = study.add_participant("L1")
    cfg = study.config
    pcfg = PrepareConfig(
        demos=2,
        q_rollouts=1,
        policy_steps=60,
        q_steps=60,
        workers=1,
        task=cfg.task.name,
        action_scale=float(cfg.task.action_scale),
        noise_std=float(cfg.task.noise_std),
        horizon=cfg.task.horizon,
        algorithms=("hgdagger", "thrifty"),
    )
    prepared = prepare(pcfg, CACHE, lambda *a: None)
    workers = start_robots(pcfg.task, 2, pcfg.task_options())
    snaps = {}
    try:
        ctrl = SessionController(
            study, pid, prepared, workers, speed=0.0, threshold_overrides={"thrifty": ALWAYS_ASK_CEDE}
        )
        person = SimulatedPerson(
            lambda: ctrl,
            params=PersonParams(
                chime_reaction_s=0.0,
                first_key_s=0.0,
                key_interval_s=0.0,
                return_to_game_s=0.0,
                flip_interval_s=0.05,
                glance_s=0.0,
                trial_sigma=0.0,
                seed=1,
            ),
        ).start()
        try:
            end = time.monotonic() + 240
            while ctrl.activity.kind != "done" and time.monotonic() < end:
                cond = ctrl.activity.condition
                ctrl.tick()
                if cond is not None and cond.finished and cond.name not in snaps:
                    snaps[cond.name] = cond.snapshot()
                if ctrl.activity.kind == "waiting":
                    ctrl.next()
                time.sleep(0.02)
        finally:
            person.stop()
            ctrl.close()
    finally:
        for w in workers:
            w.close()
        study.close()
    assert set(snaps) == {"ThriftyDAgger", "HG-DAgger"}, snaps
    out = export_study(db, tmp_path / "export")
    rows = {r["condition"]: r for r in rows_of(out / "conditions.csv")}
    for name, snap in snaps.items():
        row = rows[name]
        assert row["status"] == "completed"
        for k in COUNTER_NAMES:  # field by field
            got = None if row[k] == "" else int(row[k])  # pairs found: empty without a game
            assert got == snap.counters[k], (name, k, row[k], snap.counters)
        assert int(row["fleet_steps"]) == snap.fleet_step == snap.steps
        assert row["speed"] == "0.0" and row["realtime_factor"] == "" and row["pace"] == "unpaced"
        assert snap.realtime_factor is None
    assert snaps["ThriftyDAgger"].counters["help_requests"] > 0
    assert snaps["ThriftyDAgger"].counters["interventions"] > 0
    hg = snaps["HG-DAgger"].counters
    assert hg["help_requests"] == 0  # take-overs are interventions, as the export says
    assert (
        hg["pairs_found"] is None
    )  # no Concentration game in a human-gated condition: "—" live, empty exported


def test_practice_rule_needs_a_served_and_handed_back_request():
    """The old rule ended the practice after one episode, even one the robot finished alone."""
    from types import SimpleNamespace

    from app.session import practice_progress

    clock = FakeClock()
    em = Emitter(ListSink(), clock)
    c = Counters()
    cond = SimpleNamespace(fleet=SimpleNamespace(counters=c))
    params = {"min_interventions": 1, "min_human_actions": 2}
    for _ in range(3):  # episodes the robot finished alone
        c.apply(em(ev.Success(robot=0, fleet_step=1)))
        c.apply(
            em(ev.EpisodeEnd(robot=0, fleet_step=1, success=True, steps=1, human_actions=0, robot_actions=1))
        )
    assert practice_progress(cond, params) == {
        "interventions": 0,
        "min_interventions": 1,
        "human_actions": 0,
        "min_human_actions": 2,
        "met": False,
    }
    c.apply(em(ev.HelpRequest(robot=1, fleet_step=2, reason="novelty", queue_position=1)))
    c.apply(em(ev.HelpServed(robot=1, fleet_step=2, wait_s=0.0)))
    c.apply(em(ev.HumanAction(robot=1, fleet_step=2)))
    assert not practice_progress(cond, params)["met"]  # served, not handed back
    c.apply(em(ev.HelpEnded(robot=1, fleet_step=3, how="cede")))
    assert not practice_progress(cond, params)["met"]  # handed back, one human step of two
    c.apply(em(ev.HelpRequest(robot=0, fleet_step=4, reason="novelty", queue_position=1)))
    c.apply(em(ev.HelpServed(robot=0, fleet_step=4, wait_s=0.0)))
    c.apply(em(ev.HumanAction(robot=0, fleet_step=4)))
    p = practice_progress(cond, params)
    assert p["met"] and p["interventions"] == 1 and p["human_actions"] == 2
    # cut off by the end of the practice: not a finished intervention
    c2 = Counters()
    for event in (ev.HelpServed(wait_s=0.0), ev.HumanAction(), ev.HelpEnded(how="condition_end")):
        c2.apply(em(dataclasses.replace(event, robot=0, fleet_step=1)))
    assert not practice_progress(SimpleNamespace(fleet=SimpleNamespace(counters=c2)), {})["met"]


def test_a_condition_without_events_never_ran(study):
    """Once stored as `completed` with zero counts that entered Table 7 and the tests: a
    condition without any event (it failed to start, say) ran 0 fleet steps: ended early."""
    pid = study.add_participant("P1")
    _to_condition(study, pid)
    s = study.complete(pid)
    assert s.status == "ended_early" and s.steps_run == 0 and s.steps_planned == 20


def test_the_live_pace_warning_looks_at_the_latest_fleet_steps():
    from collections import deque
    from types import SimpleNamespace

    from app.live import LiveCondition, Snapshot

    me = SimpleNamespace(nominal_step_s=0.5, _ticks=deque())
    pace = lambda step, t: LiveCondition._recent_pace(me, step, t)  # noqa: E731 - a one-line local helper
    assert pace(1, 2.0) is None  # the first step started 2 s late (resets): no verdict yet
    for k in range(2, 7):  # then on time: 0.5 s per step
        assert pace(k, 2.0 + 0.5 * (k - 1)) is None  # under 3 s of steps: nothing said
    assert pace(7, 5.0) == pytest.approx(1.0)
    for k in range(8, 40):  # the machine slows down: 1 s per step
        f = pace(k, 5.0 + (k - 7))
    assert f == pytest.approx(0.5)  # only the last ~10 s count
    snap = Snapshot(
        "c",
        "thrifty",
        False,
        39,
        350,
        False,
        None,
        [],
        [],
        {},
        nominal_step_s=0.5,
        realtime_factor=0.95,
        recent_realtime_factor=f,
    )
    assert snap.slow
    from app.experimenter import pace_md

    assert "Running at 0.50x real time" in pace_md(snap)
    done = Snapshot(
        "c",
        "thrifty",
        False,
        350,
        350,
        True,
        None,
        [],
        [],
        {},
        nominal_step_s=0.5,
        realtime_factor=0.95,
        recent_realtime_factor=0.5,
    )
    assert not done.slow and "0.95x" in pace_md(done)  # finished: the condition's own factor
    unpaced = Snapshot("c", "thrifty", False, 5, 350, False, None, [], [], {}, speed=0.0)
    assert "unpaced" in pace_md(unpaced) and not unpaced.slow
