"""Export and report, end to end from studies run by the fake driver."""

import csv
import json
import random
import re
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pytest
from fake_session import drive_session, run_step, small_config

from study import export as export_mod
from study.errors import ExportError, ProtocolError
from study.export import CSV_COLUMNS, export_study
from study.protocol import Study
from study.report import FIGURES, write_report
from study.store import SCHEMA_VERSION
from thrifty_core import events as ev
from thrifty_core.events import FakeClock

DATA_MD = Path(__file__).resolve().parents[1] / "docs" / "DATA.md"


def doc_columns(filename: str) -> list[str]:
    """The first column of the table under '### <filename>' in docs/DATA.md."""
    text = DATA_MD.read_text(encoding="utf-8").splitlines()
    start = text.index(f"### {filename}")
    cols = []
    in_table = False
    for line in text[start + 1 :]:
        if line.startswith("#"):
            break
        m = re.match(r"\| `([^`]+)` \|", line)
        if m:
            in_table = True
            cols.append(m.group(1))
        elif in_table and not line.strip():
            break
    return cols


@pytest.fixture(scope="module")
def study_db(tmp_path_factory):
    """Two finished participants and one with a restarted and an aborted condition."""
    tmp = tmp_path_factory.mktemp("study")
    db = tmp / "s.sqlite"
    clock = FakeClock()
    s = Study.create(db, small_config(12), clock)
    for i in range(2):
        pid = s.add_participant(f"P{i}")
        drive_session(s, pid, clock, seed=i)
    pid = s.add_participant("P2")
    drive_session(s, pid, clock, seed=5, max_steps=4)
    cond = s.next(pid)
    em = s.emitter(pid)
    em(ev.ConditionStart(algorithm=cond.algorithm))
    em(
        "robot_action",
        robot=0,
        fleet_step=0,
        arrays={"obs": np.zeros(51), "action": np.zeros(5), "state": np.zeros(12)},
    )
    s.close()
    s = Study.open(db, clock)
    with pytest.raises(ProtocolError, match="call resume"):
        s.emitter(pid)(ev.Note(text="misfiled"))
    step = s.resume(pid)  # restart: attempt 2
    assert step.attempt == 2
    run_step(s, pid, step, clock, random.Random(1))
    s.complete(pid)
    s.abort(pid, "declined")  # the second condition, not run
    s.close()
    return db


@pytest.fixture(scope="module")
def exported(study_db, tmp_path_factory):
    out = tmp_path_factory.mktemp("x") / "export"
    assert export_study(study_db, out) == out
    return out


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], [dict(zip(rows[0], r)) for r in rows[1:]]


@pytest.mark.parametrize("filename", sorted(CSV_COLUMNS))
def test_columns_match_docs(exported, filename):
    header, _ = read_csv(exported / filename)
    documented = doc_columns(filename)
    assert documented, f"no column table for {filename} in docs/DATA.md"
    assert header == documented


def test_conditions_csv(exported):
    _, rows = read_csv(exported / "conditions.csv")
    assert len(rows) == 12  # 3 participants x 4 conditions
    assert [r["position"] for r in rows[:4]] == ["1", "2", "3", "4"]
    p2 = [r for r in rows if r["participant_id"] == "P2"]
    assert p2[0]["attempts"] == "2" and p2[0]["flags"] == "restarted"
    assert p2[0]["status"] == "completed"
    assert p2[1]["status"] == "aborted" and p2[1]["flags"] == "aborted,not_run"
    assert p2[1]["total_s"] == "" and p2[1]["robot_actions"] == ""
    assert [r["status"] for r in p2[2:]] == ["pending", "pending"]
    # counts agree with the events of the same run in events.csv
    _, events = read_csv(exported / "events.csv")
    by_run = Counter((e["run_id"], e["type"]) for e in events)
    done = [r for r in rows if r["status"] == "completed"]
    assert len(done) == 9
    for r in done:
        run = r["run_id"]
        assert int(r["robot_actions"]) == by_run[(run, "robot_action")] > 0
        assert int(r["human_actions"]) == by_run[(run, "human_action")]
        assert int(r["robot_successes"]) == by_run[(run, "success")]
        if r["gating"] == "human":  # no Concentration game there: empty, not 0
            assert r["pairs_found"] == "" and by_run[(run, "game_match")] == 0
        else:
            assert int(r["pairs_found"]) == by_run[(run, "game_match")]
        assert int(r["interventions"]) == by_run[(run, "help_served")] + by_run[(run, "takeover")]
        assert float(r["total_s"]) == pytest.approx(12 * 0.25)
        assert r["fleet_steps"] == "12" and r["robots"] == "3"
        if r["gating"] == "human":
            assert r["help_requests"] == "0"
        assert float(r["human_teleop_s"]) <= float(r["total_s"])


def test_other_csvs(exported, study_db):
    _, parts = read_csv(exported / "participants.csv")
    assert [(p["participant_id"], p["state"], p["steps_done"]) for p in parts] == [
        ("P0", "finished", "9"),
        ("P1", "finished", "9"),
        ("P2", "in_progress", "6"),
    ]
    assert parts[2]["aborted_steps"] == "1"
    _, steps = read_csv(exported / "steps.csv")
    assert len(steps) == 9 * 3 + 1  # one extra attempt
    interrupted = [s for s in steps if s["status"] == "interrupted"]
    assert len(interrupted) == 1 and interrupted[0]["events"] == "2"
    _, events = read_csv(exported / "events.csv")
    with Study.open(study_db) as s:
        assert len(events) == s.store.event_count()
    assert [int(e["event_id"]) for e in events] == sorted(int(e["event_id"]) for e in events)
    json.loads(events[0]["data"])
    _, tlx = read_csv(exported / "tlx.csv")
    assert len(tlx) == 2 * 4 * 2  # two finished participants x 4 conditions x 2 scales
    assert {t["scale"] for t in tlx} == {"mental_demand", "frustration"}
    assert all(1 <= int(t["value"]) <= 5 for t in tlx)
    m = json.loads((exported / "manifest.json").read_text())
    assert m["rows"]["events.csv"] == len(events) and m["schema_version"] == SCHEMA_VERSION


def test_hdf5(exported):
    _, events = read_csv(exported / "events.csv")
    _, steps = read_csv(exported / "steps.csv")
    cond_runs = {s["run_id"] for s in steps if s["kind"] == "condition"}
    actions = [
        e for e in events if e["type"] in ("robot_action", "human_action") and e["run_id"] in cond_runs
    ]
    with h5py.File(exported / "transitions.hdf5") as f:
        data = f["data"]
        env = json.loads(data.attrs["env_args"])  # robomimic's {env_name, type, env_kwargs}
        assert env["env_name"] == "NutAssemblyRound" and env["type"] == 1
        assert json.loads(data.attrs["thrifty_env_args"])["action_scale"] == 2.0
        assert data.attrs["env_args_source"].startswith("condition_start event")
        layout = json.loads(data.attrs["obs_layout"])
        assert sum(w for _, w in layout) == 51 and layout[0] == ["RoundNut_pos", 3]
        demos = [data[k] for k in data]
        assert data.attrs["total"] == sum(d.attrs["num_samples"] for d in demos) == len(actions)
        assert data.attrs["num_demos"] == len(demos)
        ids = np.concatenate([d["event_ids"][:] for d in demos])
        assert sorted(ids.tolist()) == sorted(int(e["event_id"]) for e in actions)
        mode_of = {int(e["event_id"]): (0 if e["type"] == "robot_action" else 1) for e in actions}
        for d in demos:
            n = d.attrs["num_samples"]
            obs = np.concatenate([d["obs"][k][:] for k, _ in layout], axis=1)
            nxt = np.concatenate([d["next_obs"][k][:] for k, _ in layout], axis=1)
            assert obs.shape == (n, 51) and d["actions"].shape == (n, 5)
            np.testing.assert_array_equal(nxt[:-1], obs[1:])
            assert d["states"].shape == (n, 12) and d["rewards"].shape == (n,)
            if d.attrs["run_status"] == "completed":
                assert d["executed_actions"].shape == (n, 5)
            assert [mode_of[i] for i in d["event_ids"][:]] == d["action_mode"][:].tolist()
            assert d["dones"][-1] == 1 and d["dones"][:].sum() == 1
            assert d["rewards"][:].sum() == (1.0 if d.attrs["success"] else 0.0)
        assert {d.attrs["run_status"] for d in demos} == {"completed", "interrupted"}
        masks = {k: [x.decode() for x in f["mask"][k][:]] for k in f["mask"]}
        by_cond = {k: v for k, v in masks.items() if k.startswith("condition_")}
        assert sorted(sum(by_cond.values(), [])) == sorted(data)
        assert set(by_cond) == {
            f"condition_{c}" for c in ("SafeDAgger", "LazyDAgger", "ThriftyDAgger", "HG-DAgger")
        }
    # the project's loader reads it
    from thrifty_core.datasets import load_dataset

    ds = load_dataset(exported / "transitions.hdf5")
    assert ds.num_transitions == len(actions) and ds.obs_layout[0] == ("RoundNut_pos", 3)
    obs, act = ds.stacked(modes=[1])
    assert len(obs) == sum(e["type"] == "human_action" for e in actions) and act.shape[1] == 5


def test_export_folder_rules(study_db, tmp_path, monkeypatch):
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("x")
    with pytest.raises(ExportError, match="not empty"):
        export_study(study_db, full)
    assert sorted(p.name for p in full.iterdir()) == ["keep.txt"]
    empty = tmp_path / "empty"
    empty.mkdir()
    export_study(study_db, empty)
    assert (empty / "conditions.csv").is_file()
    # --overwrite replaces only an earlier export (its manifest lists every file), never keep.txt
    with pytest.raises(ExportError, match="not a folder written by thrifty-study"):
        export_study(study_db, full, overwrite=True)
    assert sorted(p.name for p in full.iterdir()) == ["keep.txt"]
    before = (empty / "events.csv").stat().st_ino
    export_study(study_db, empty, overwrite=True)
    assert (empty / "events.csv").is_file() and (empty / "events.csv").stat().st_ino != before

    def boom(*a, **k):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(export_mod, "write_transitions", boom)
    target = tmp_path / "new"
    with pytest.raises(RuntimeError):
        export_study(study_db, target)
    assert not target.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_report(study_db, tmp_path):
    out = write_report(study_db, tmp_path / "rep")
    md = (out / "report.md").read_text()
    assert "## Wall clock time (appendix Table 7)" in md
    table = [ln for ln in md.splitlines() if ln.startswith("| ThriftyDAgger (thrifty) |")]
    assert len(table) == 1 and table[0].count("±") == 2
    # ThriftyDAgger: 2 finished participants + P2 only if it was their first condition
    for name in FIGURES:
        b = (out / name).read_bytes()
        assert b[:8] == b"\x89PNG\r\n\x1a\n" and len(b) > 5000
        assert f"]({name})" in md
    assert "Excluded runs" in md and "declined" not in md  # reasons stay out of the summary
    _, summary = read_csv(out / "summary.csv")
    _, conds = read_csv(export_study(study_db, tmp_path / "x") / "conditions.csv")
    for cname in ("SafeDAgger", "HG-DAgger"):
        vals = [float(r["total_s"]) for r in conds if r["condition"] == cname and r["status"] == "completed"]
        row = next(r for r in summary if r["condition"] == cname and r["metric"] == "total_s")
        assert int(row["n"]) == len(vals) and float(row["mean"]) == pytest.approx(np.mean(vals))
    with pytest.raises(ExportError, match="not empty"):
        write_report(study_db, out)


def test_report_with_one_participant(tmp_path):
    db = tmp_path / "one.sqlite"
    clock = FakeClock()
    with Study.create(db, small_config(6), clock) as s:
        drive_session(s, s.add_participant("solo"), clock, seed=3)
    out = write_report(db, tmp_path / "rep")
    md = (out / "report.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith("| SafeDAgger (safedagger) |")]
    assert re.search(r"\d+\.\d ± n/a \| \d+\.\d ± n/a \|$", rows[0]), rows[0]
    assert all((out / f).is_file() for f in FIGURES)
    # an empty study (no participants) renders too
    db2 = tmp_path / "empty.sqlite"
    Study.create(db2, small_config(6)).close()
    md2 = (write_report(db2, tmp_path / "rep2") / "report.md").read_text()
    assert "| HG-DAgger (hgdagger) | n/a | n/a |" in md2


def test_duration_of_a_step_continued_by_another_process_uses_wall_time(tmp_path):
    """A practice step resumed (continued) by a second program: its started_mono is the first
    process's clock, so steps.csv's duration_s is the wall-clock span, not a mono difference."""
    db = tmp_path / "s.db"
    clock = FakeClock(1000.0)
    with Study.create(db, small_config(5), clock) as s:
        pid = s.add_participant("A")
        first = s.start(pid)
        assert first.kind != "condition"
        # another process, after a reboot: monotonic time started again near 0
        s.store._conn.execute(
            "UPDATE condition_run SET started_mono = 5e6, owner = 'gone:1:x', started_wall = 100.0 WHERE id = ?",
            (first.run_id,),
        )
    with Study.open(db, FakeClock(7.0)) as s:
        s.store._conn.execute("UPDATE condition_run SET owner = NULL WHERE id = ?", (first.run_id,))
        s.resume(pid)
        s.complete(pid)
        wall = s.store.query("SELECT ended_wall FROM condition_run WHERE id = ?", [first.run_id])[0][
            "ended_wall"
        ]
    out = export_study(db, tmp_path / "x")
    row = next(r for r in csv.DictReader((out / "steps.csv").open()) if r["run_id"] == str(first.run_id))
    assert "continued" in row["flags"]
    assert float(row["duration_s"]) == pytest.approx(wall - 100.0)
