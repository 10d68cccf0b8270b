"""Protocol state machine: order of steps, no skipping, abort, resume, IDs, TLX, progress."""

import json
import os
import subprocess
import sys

import pytest
from fake_session import drive_session, small_config

from study.errors import ProtocolError, StoreError, TLXError
from study.latin import latin_order
from study.protocol import PARTICIPANT_ID_RE, Study, random_participant_id
from thrifty_core import events as ev
from thrifty_core.events import FakeClock


@pytest.fixture
def study(tmp_path):
    s = Study.create(tmp_path / "s.sqlite", small_config(5), FakeClock())
    yield s
    s.close()


KINDS = [
    "practice_concentration",
    "practice_operator_demo",
    "practice_robot_gated",
    "practice_human_gated",
    "condition",
    "condition",
    "condition",
    "condition",
    "tlx",
]


def test_session_plan_and_latin_orders(study):
    names = [c.name for c in study.config.conditions]
    pids = [study.add_participant(f"P{i}") for i in range(4)]
    for i, pid in enumerate(pids):
        steps = study.steps(pid)
        assert [s.kind for s in steps] == KINDS
        assert all(s.status == "pending" for s in steps)
        conds = [s.condition for s in steps if s.kind == "condition"]
        assert conds == [names[k] for k in latin_order(i, 4)]
        assert [s.position for s in steps if s.kind == "condition"] == [1, 2, 3, 4]
        assert study.participant(pid).order == tuple(conds)
        tlx = steps[-1]
        assert tlx.params["rates"] == conds and tlx.params["mode"] == "paper"
    assert steps[0].params["cards"] == 12
    assert steps[4].params["fleet_steps"] == 5 and steps[4].params["robots"] == 3
    hg = next(s for s in steps if s.algorithm == "hgdagger" and s.kind == "condition")
    assert hg.gating == "human" and "cards" not in hg.params


def test_per_condition_and_practice_switches(tmp_path):
    cfg = small_config(
        5, tlx_mode="full", pairwise=True, operator_demo=False, concentration=False, pairwise_when="each_part"
    )
    with Study.create(tmp_path / "s.sqlite", cfg, FakeClock()) as s:
        pid = s.add_participant("A")
        kinds = [x.kind for x in s.steps(pid)]
        assert kinds == ["practice_robot_gated", "practice_human_gated"] + ["condition", "tlx"] * 4
        tlx = s.steps(pid)[3]
        assert tlx.params["rates"] == [s.steps(pid)[2].condition]
        assert tlx.params["scales"][3] == "performance" and tlx.params["pairwise"]
        assert (tlx.params["low"], tlx.params["high"], tlx.params["step"]) == (0, 100, 5)


def test_ids(study):
    assert study.add_participant("P01") == "P01"
    with pytest.raises(ProtocolError, match="already used"):
        study.add_participant("P01")
    with pytest.raises(ProtocolError, match="already used"):
        study.add_participant("p01")  # case-insensitive
    for bad in ("", "a b", "x" * 33, "é", "../x", 5):
        with pytest.raises(ProtocolError, match="invalid"):
            study.add_participant(bad)
    rid = study.add_participant()
    assert PARTICIPANT_ID_RE.match(rid) and rid != "P01"
    assert [p.id_source for p in study.participants()] == ["typed", "random"]
    assert [p.index for p in study.participants()] == [0, 1]
    assert all(PARTICIPANT_ID_RE.match(random_participant_id()) for _ in range(50))
    with pytest.raises(ProtocolError, match="no participant 'nobody'"):
        study.progress("nobody")


def test_cannot_skip(study):
    pid = study.add_participant("A")
    assert study.current_step(pid) is None
    with pytest.raises(ProtocolError, match="no active step"):
        study.complete(pid)
    first = study.start(pid)
    assert first.kind == "practice_concentration" and first.status == "active"
    with pytest.raises(ProtocolError, match="already started"):
        study.start(pid)
    with pytest.raises(ProtocolError, match="still active"):
        study.next(pid)
    assert study.current_step(pid).run_id == first.run_id
    study.complete(pid)
    assert study.current_step(pid) is None
    second = study.next(pid)
    assert second.index == 1 and study.steps(pid)[0].status == "completed"


def test_abort_flags_and_moves_on(study):
    pid = study.add_participant("A")
    study.start(pid)
    a = study.abort(pid, "participant felt unwell")
    assert a.status == "aborted" and a.flags == ("aborted",)
    # nothing active: abort marks the next step aborted without running it
    b = study.abort(pid, "no time")
    assert b.index == 1 and set(b.flags) == {"aborted", "not_run"}
    c = study.next(pid)
    assert c.index == 2
    st = study.steps(pid)
    assert [s.status for s in st[:3]] == ["aborted", "aborted", "active"]
    assert st[0].reason == "participant felt unwell"
    n = study.withdraw(pid, "withdrew")
    assert n == 7
    p = study.progress(pid)
    assert p.state == "finished" and p.done == 9
    assert all("withdrawn" in s.flags for s in p.steps[2:])
    with pytest.raises(ProtocolError, match="nothing to abort"):
        study.abort(pid)
    assert study.next(pid) is None


def test_resume_restarts_interrupted_condition(tmp_path):
    clock = FakeClock()
    path = tmp_path / "s.sqlite"
    s = Study.create(path, small_config(5), clock)
    pid = s.add_participant("A")
    drive_session(s, pid, clock, max_steps=4)  # the practice steps
    cond = s.next(pid)
    assert cond.kind == "condition"
    em = s.emitter(pid)
    em(ev.ConditionStart(algorithm=cond.algorithm))
    em(ev.RobotAction(robot=0, fleet_step=0))
    s.close()  # "crash": the step stays active in the file
    s2 = Study.open(path, clock)
    assert s2.current_step(pid).run_id == cond.run_id
    assert s2.progress(pid).stale  # its owner (a Study object of this process) is gone
    step = s2.resume(pid)
    assert step.kind == "condition" and step.attempt == 2 and step.status == "active"
    assert step.index == cond.index and step.flags == ("restarted",)
    old = s2.store.query("SELECT * FROM condition_run WHERE id = ?", [cond.run_id])[0]
    assert old["status"] == "interrupted" and "interrupted" in old["flags"]
    assert s2.store.event_count(cond.run_id) == 2  # kept
    s2.emitter(pid)(ev.ConditionStart(algorithm=cond.algorithm))
    assert s2.store.event_count(step.run_id) == 1
    with pytest.raises(ProtocolError, match="still active"):
        s2.next(pid)
    drive_session(s2, pid, clock)
    p = s2.progress(pid)
    assert p.state == "finished" and p.done == p.total == 9
    assert s2.resume(pid) is None
    s2.close()


def test_resume_continues_practice_and_condition_on_request(study):
    pid = study.add_participant("A")
    study.start(pid)
    s = study.resume(pid)  # practice: same attempt, flagged
    assert s.attempt == 1 and s.flags == ("interrupted", "continued")
    study.complete(pid)
    for _ in range(3):
        study.next(pid)
        study.complete(pid)
    cond = study.next(pid)
    again = study.resume(pid, continue_condition=True)
    assert again.run_id == cond.run_id and again.attempt == 1
    assert set(again.flags) == {"interrupted", "continued"}


def _a_started_study(path):
    """A study whose participant A has started step 1; returns (participant ID, run id)."""
    with Study.create(path, small_config(5), FakeClock()) as s:
        pid = s.add_participant("A")
        s.start(pid)
        return pid, s.current_step(pid).run_id


def _own(path, run, child_pid):
    """Make ``run`` look owned by process ``child_pid`` on this machine."""
    with Study.open(path) as s:
        s.store._conn.execute(
            "UPDATE condition_run SET owner = ? WHERE id = ?", (f"{os.uname().nodename}:{child_pid}:abc", run)
        )


def test_resume_refused_while_owner_alive(tmp_path):
    path = tmp_path / "s.sqlite"
    pid, run = _a_started_study(path)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        _own(path, run, child.pid)
        with Study.open(path) as s:
            with pytest.raises(ProtocolError, match="being run by another process"):
                s.resume(pid)
            s.store._conn.execute("UPDATE condition_run SET owner = 'elsewhere:1:abc'")
            with pytest.raises(ProtocolError, match="another machine"):
                s.resume(pid)
            assert s.resume(pid, force=True).run_id == run
    finally:
        child.kill()
        child.wait()


def test_tlx_step(study):
    pid = study.add_participant("A")
    clock = study.clock
    drive_session(study, pid, clock, max_steps=8)
    step = study.next(pid)
    assert step.kind == "tlx"
    with pytest.raises(ProtocolError, match="use submit_tlx"):
        study.complete(pid)
    good = {c: {"mental_demand": 2, "frustration": 4} for c in step.params["rates"]}
    first = step.params["rates"][0]
    with pytest.raises(TLXError, match="missing"):
        study.submit_tlx(pid, {k: v for k, v in good.items() if k != first})
    with pytest.raises(TLXError, match=f"{first}: TLX frustration must be an integer 1-5"):
        study.submit_tlx(pid, {**good, first: {"mental_demand": 2, "frustration": 9}})
    with pytest.raises(TLXError, match="not nope"):
        study.submit_tlx(pid, {**good, "nope": {"mental_demand": 2, "frustration": 2}})
    assert study.store.query("SELECT COUNT(*) AS n FROM tlx")[0]["n"] == 0  # nothing half-stored
    done = study.submit_tlx(pid, good)
    assert done.status == "completed"
    assert study.tlx_answers(pid) == good
    assert study.next(pid) is None
    assert study.progress(pid).state == "finished"


def test_tlx_aborted_condition_optional_and_wrong_step(study):
    pid = study.add_participant("A")
    study.start(pid)
    with pytest.raises(ProtocolError, match="not a NASA-TLX step"):
        study.submit_tlx(pid, {})
    study.complete(pid)
    for _ in range(7):
        study.abort(pid, "skip")
    step = study.next(pid)
    assert step.kind == "tlx"
    cond = [s for s in study.steps(pid) if s.kind == "condition"]
    # three aborted, none completed: completing without answers is allowed
    study.complete(pid)
    assert study.progress(pid).state == "finished"
    assert all(c.status == "aborted" for c in cond)


def test_full_tlx_with_weights(tmp_path):
    from study.tlx import PAIRS

    cfg = small_config(
        5,
        tlx_mode="full",
        pairwise=True,
        pairwise_when="each_part",
        operator_demo=False,
        concentration=False,
        robot_gated_episode=False,
        human_gated_exploration=False,
    )
    with Study.create(tmp_path / "s.sqlite", cfg, FakeClock()) as s:
        pid = s.add_participant("A")
        cond = s.start(pid)
        s.emitter(pid)(ev.ConditionEnd(reason="done", steps=5))  # it ran its 5 fleet steps
        s.complete(pid)
        s.next(pid)
        r = {
            "mental_demand": 50,
            "physical_demand": 5,
            "temporal_demand": 0,
            "performance": 90,
            "effort": 60,
            "frustration": 100,
        }
        with pytest.raises(TLXError, match="pairwise comparisons are required"):
            s.submit_tlx(pid, {cond.condition: r})
        pw = {f"{a}|{b}": b for a, b in PAIRS}
        s.submit_tlx(pid, {cond.condition: r}, {cond.condition: pw})
        rows = s.store.query("SELECT scale, value, weight FROM tlx ORDER BY id")
        assert [(x["scale"], x["value"], x["weight"]) for x in rows] == [
            ("mental_demand", 50, 0),
            ("physical_demand", 5, 1),
            ("temporal_demand", 0, 2),
            ("performance", 90, 3),
            ("effort", 60, 4),
            ("frustration", 100, 5),
        ]
        assert s.store.query("SELECT COUNT(*) AS n FROM tlx_pairwise")[0]["n"] == 15


def test_events_routed_to_active_step(study):
    pid = study.add_participant("A")
    em = study.emitter(pid)
    em(ev.Note(text="before start"))
    first = study.start(pid)
    em(ev.GameNew(cards=12, game=0))
    study.complete(pid)
    em(ev.Note(text="between steps"))
    rows = study.store.query("SELECT type, participant, condition_run FROM events ORDER BY id")
    assert [(r["type"], r["condition_run"]) for r in rows] == [
        ("note", None),
        ("game_new", first.run_id),
        ("note", None),
    ]
    assert all(r["participant"] is not None for r in rows)
    # the store's own sink refuses events for a step that has ended
    with pytest.raises(StoreError, match="after its step"):
        from thrifty_core.events import Note

        study.store.record(Note(), run=first.run_id, use_current=False)


def test_progress_text(study):
    pid = study.add_participant("A")
    study.start(pid)
    text = study.progress(pid).format()
    assert "participant A (#0" in text and "0/9 steps done, in progress" in text
    assert "active      Practice: Concentration (12 cards)" in text
    data = json.loads(study.store.study_row()["config_json"])
    assert data["study"]["name"] == study.name


def test_abort_and_withdraw_refused_while_another_live_process_runs_the_step(tmp_path, capsys):
    """`study abort`/`study withdraw` from a second terminal once marked the live condition of a
    running `serve` aborted underneath it: now refused, changing nothing, while the owner lives
    (or ran on another machine, unless --force); allowed once it is gone."""
    from app.cli import main

    path = tmp_path / "s.sqlite"
    pid, run = _a_started_study(path)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _own(path, run, child.pid)

        def refused(argv, why):
            capsys.readouterr()
            assert main(argv) == 2
            err = capsys.readouterr().err.strip()
            assert "\n" not in err and why in err, err

        refused(
            ["study", "abort", "--study", str(path), "--participant", pid, "--reason", "x"], "another process"
        )
        refused(
            ["study", "withdraw", "--study", str(path), "--participant", pid, "--reason", "x"],
            "another process",
        )
        with Study.open(path) as s:
            assert [st.status for st in s.steps(pid)][:2] == ["active", "pending"]
            assert s.store.query("SELECT COUNT(*) AS n FROM events WHERE type = 'note'")[0]["n"] == 0
            s.store._conn.execute("UPDATE condition_run SET owner = 'elsewhere:1:abc' WHERE id = ?", (run,))
        refused(["study", "abort", "--study", str(path), "--participant", pid, "--reason", "x"], "--force")
        assert (
            main(["study", "abort", "--study", str(path), "--participant", pid, "--reason", "x", "--force"])
            == 0
        )
        with Study.open(path) as s:
            assert s.steps(pid)[0].status == "aborted"
    finally:
        child.kill()
        child.wait()
    # the owner gone: allowed without --force
    with Study.open(path) as s:
        s.next(pid)
        run2 = s.current_step(pid).run_id
    _own(path, run2, child.pid)
    capsys.readouterr()
    assert main(["study", "withdraw", "--study", str(path), "--participant", pid, "--reason", "left"]) == 0
    with Study.open(path) as s:
        assert all(st.status == "aborted" for st in s.steps(pid)[1:])


def test_a_step_s_late_event_is_never_filed_in_the_next_step(tmp_path):
    """A condition's fleet that stops late (after the experimenter completed the step and
    started the next) once had its last events filed in the next step: the session's emitter
    is now pinned to its step's attempt, and the store refuses an event for an ended attempt."""
    path = tmp_path / "s.sqlite"
    with Study.create(path, small_config(5), FakeClock()) as s:
        pid = s.add_participant("A")
        first = s.start(pid)
        old = s.emitter(pid, first.run_id)
        old(ev.Note(text="during"))
        s.complete(pid)
        second = s.next(pid)
        assert second is not None and second.run_id != first.run_id
        with pytest.raises(StoreError, match="arrived after its step"):
            old(ev.Note(text="late"))
        s.emitter(pid, second.run_id)(ev.Note(text="next"))
        rows = s.store.query("SELECT condition_run, data FROM events WHERE type = 'note' ORDER BY id")
        assert [(r["condition_run"], json.loads(r["data"])["text"]) for r in rows] == [
            (first.run_id, "during"),
            (second.run_id, "next"),
        ]
        other = s.add_participant("B")
        with pytest.raises(ProtocolError, match="is not one of participant"):
            s.emitter(other, first.run_id)


def test_steps_run_without_a_condition_end_and_a_condition_that_never_ran(tmp_path):
    """Fleet steps are numbered from 1: a run whose program stopped after step 4 of 5 (no
    condition_end) ran 4, and is ended early (the old "largest fleet_step + 1" called it 5 of 5,
    completed); a condition without any event (it failed to start) ran 0, never `completed`."""
    cfg = small_config(
        5, operator_demo=False, concentration=False, robot_gated_episode=False, human_gated_exploration=False
    )
    with Study.create(tmp_path / "s.sqlite", cfg, FakeClock()) as s:
        pid = s.add_participant("A")
        s.start(pid)
        em = s.emitter(pid)
        em(ev.ConditionStart(algorithm="x", name="x", planned_steps=5, robots=1, human_gated=False))
        for k in range(1, 5):
            em(ev.RobotAction(robot=0, fleet_step=k))
        done = s.complete(pid)
        assert (done.status, done.steps_run, done.steps_planned) == ("ended_early", 4, 5)
        s.next(pid)
        empty = s.complete(pid)  # nothing was recorded for it at all
        assert (empty.status, empty.steps_run, empty.steps_planned) == ("ended_early", 0, 5)
        s.next(pid)
        em(ev.ConditionStart(algorithm="x", name="x", planned_steps=5, robots=1, human_gated=False))
        for k in range(1, 6):
            em(ev.RobotAction(robot=0, fleet_step=k))
        full = s.complete(pid)
        assert (full.status, full.steps_run) == ("completed", 5)
    from thrifty_core.counters import Counters

    c = Counters.fold([ev.RobotAction(robot=0, fleet_step=k, t_mono=k, t_wall=k) for k in (0, 1, 2, 3)])
    assert c.fleet_steps == 3 and Counters().fleet_steps == 0
