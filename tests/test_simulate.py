"""A whole study with simulated participants through the real protocol, live conditions
(worker processes, realtime driver), store, export and report (no browser)."""

from __future__ import annotations

import csv
import os
import tempfile
from pathlib import Path

import pytest

from app.prepare import PrepareConfig
from app.simulate import simulate_study
from study.export import export_study
from study.protocol import Study
from study.report import write_report
from thrifty_core.errors import ThriftyError

CONFIG = Path(__file__).parent / "data" / "quick_study.toml"
CACHE = Path(os.environ.get("THRIFTY_TEST_CACHE", Path(tempfile.gettempdir()) / "thrifty-test-cache"))
TINY = PrepareConfig(demos=2, q_rollouts=1, policy_steps=60, q_steps=60, workers=1)


def test_two_simulated_participants_run_export_and_report(tmp_path):
    db = tmp_path / "study.db"
    Study.create(db, CONFIG).close()
    res = simulate_study(db, 2, steps=4, speed=0.0, cache=CACHE, prepare_config=TINY, log=lambda m: None)
    assert len(res.participants) == 2 and res.person_errors == []
    st = Study.open(db, readonly=True)
    try:
        for pid in res.participants:
            prog = st.progress(pid)
            assert prog.state == "finished", prog.format()
            assert all(s.status == "completed" for s in prog.steps)
            assert set(st.tlx_answers(pid)) == {"SafeDAgger", "LazyDAgger", "ThriftyDAgger", "HG-DAgger"}
    finally:
        st.close()
    out = export_study(db, tmp_path / "export")
    rows = list(csv.DictReader((out / "conditions.csv").open()))
    assert len(rows) == 8 and {r["status"] for r in rows} == {"completed"}
    assert all(int(r["fleet_steps"]) == 4 for r in rows)
    # every autonomous or human step of every robot is one action event
    for r in rows:
        assert int(r["robot_actions"]) + int(r["human_actions"]) >= 1
    events = list(csv.DictReader((out / "events.csv").open()))
    assert sum(e["type"] == "condition_start" for e in events) == 8 + 2  # + the exploration practice
    assert sum(e["type"] == "game_match" for e in events) >= 2 * 6  # the practice games were finished
    report = write_report(db, tmp_path / "report")
    text = (report / "report.md").read_text()
    assert "Human Wall Clock Time" in text and (report / "tlx.png").stat().st_size > 1000
    assert "| 4 (config: 350) |" in text  # the report says the dry run's steps, not the config's
    # simulated participants are marked as such, and never mixed with real ones
    parts = list(csv.DictReader((out / "participants.csv").open()))
    assert [
        p["note"].startswith("simulated participant (thrifty-study simulate): person draw ") for p in parts
    ] == [True, True]
    assert "All of them are simulated participants" in text
    with Study.open(db) as st:
        st.add_participant("REAL1")
        n_events = st.store.query("SELECT COUNT(*) AS n FROM events")[0]["n"]
    with pytest.raises(ThriftyError, match=r"holds 1 participant\(s\) not added by simulate \(e.g. REAL1\)"):
        simulate_study(db, 1, steps=4, speed=0.0, cache=CACHE, prepare_config=TINY, log=lambda m: None)
    with Study.open(db, readonly=True) as st:
        assert [p.participant_id for p in st.participants()][2:] == ["REAL1"] and len(st.participants()) == 3
        assert st.store.query("SELECT COUNT(*) AS n FROM events")[0]["n"] == n_events
    text = write_report(db, tmp_path / "report2").joinpath("report.md").read_text()
    assert "2 of them are simulated participants" in text
