"""The analysis-friendly export (issue 15): codebook, interventions.csv, ISO times, a subset of
participants, withdrawn participants, and the CLI's refusals."""

import csv
import datetime as dt
import json
from pathlib import Path

import h5py
import pytest
from fake_session import drive_session, small_config

from study.codebook import CODEBOOK, CODEBOOK_FILE, from_docs
from study.export import CSV_COLUMNS, export_study
from study.outdir import MANIFEST
from study.protocol import Study
from study.withdrawal import withdraw
from thrifty_core.events import FakeClock

DATA_MD = Path(__file__).resolve().parents[1] / "docs" / "DATA.md"


def read_csv(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def study_db(tmp_path_factory):
    db = tmp_path_factory.mktemp("analysis") / "s.sqlite"
    clock = FakeClock()
    with Study.create(db, small_config(8), clock) as s:
        for i in range(3):
            drive_session(s, s.add_participant(f"P{i}"), clock, seed=20 + i)
    withdraw(db, "P2", "asked to stop")
    return db


@pytest.fixture(scope="module")
def exported(study_db, tmp_path_factory):
    return export_study(study_db, tmp_path_factory.mktemp("x") / "export")


def test_codebook_is_in_the_folder_and_matches_the_docs_and_the_files(exported):
    rows = read_csv(exported / CODEBOOK_FILE)
    assert [(r["file"], r["column"], r["meaning"]) for r in rows] == list(CODEBOOK)
    assert list(CODEBOOK) == from_docs(DATA_MD.read_text(encoding="utf-8")), (
        "study/codebook.py and docs/DATA.md disagree: run python -m study.codebook docs/DATA.md"
    )
    for fn, columns in CSV_COLUMNS.items():
        with open(exported / fn, newline="") as f:
            header = next(csv.reader(f))
        assert header == columns == [c for f_, c, _ in CODEBOOK if f_ == fn], fn
    manifest = json.loads((exported / MANIFEST).read_text())
    assert CODEBOOK_FILE in manifest["files"] and "interventions.csv" in manifest["files"]


def test_iso_times_next_to_unix(exported):
    events = read_csv(exported / "events.csv")
    assert events
    for e in events[:50]:
        t = dt.datetime.fromisoformat(e["t_iso"])
        assert t.tzinfo is not None and t.utcoffset() == dt.timedelta(0)
        assert abs(t.timestamp() - float(e["t_wall"])) < 0.001
    parts = read_csv(exported / "participants.csv")
    assert all(
        dt.datetime.fromisoformat(p["created_iso"]).timestamp()
        == pytest.approx(float(p["created_wall"]), abs=1e-3)
        for p in parts
    )
    conds = read_csv(exported / "conditions.csv")
    assert all(c["started_iso"].endswith("+00:00") for c in conds if c["started_wall"])


def test_interventions_csv_agrees_with_the_counters(exported):
    conds = read_csv(exported / "conditions.csv")
    rows = read_csv(exported / "interventions.csv")
    events = read_csv(exported / "events.csv")
    assert rows, "the fake sessions have interventions"
    for c in conds:
        mine = [r for r in rows if r["run_id"] == c["run_id"]]
        if c["interventions"]:
            assert len(mine) == int(c["interventions"]), c["condition"]
        assert [int(r["intervention"]) for r in mine] == list(range(1, len(mine) + 1))
    by_id = {e["event_id"]: e for e in events}
    for r in rows:
        start = by_id[r["start_event_id"]]
        assert start["type"] in ("help_served", "takeover") and start["robot"] == r["robot"]
        assert r["start_wall"] == start["t_wall"] and r["start_iso"]
        if r["gating"] == "robot":
            assert r["reason"] and not r["reason"].startswith("takeover") and r["requested_wall"]
            assert float(r["queue_wait_s"]) >= 0
        else:
            assert r["reason"].startswith("takeover (")
        if r["end_event_id"]:
            end = by_id[r["end_event_id"]]
            assert end["type"] in ("help_ended", "handback") and end["robot"] == r["robot"]
            assert json.loads(end["data"]).get("how") == r["how_ended"]
            assert int(r["steps"]) == int(end["fleet_step"]) - int(start["fleet_step"])
            # the human actions of that robot between start and end
            n = sum(
                1
                for e in events
                if e["type"] == "human_action"
                and e["robot"] == r["robot"]
                and int(r["start_event_id"]) < int(e["event_id"]) < int(r["end_event_id"])
            )
            assert int(r["human_actions"]) == n


def test_withdrawn_marked_in_the_export(exported):
    parts = {p["participant_id"]: p for p in read_csv(exported / "participants.csv")}
    assert parts["P2"]["withdrawn"] == "1" and parts["P2"]["withdrawn_reason"] == "asked to stop"
    assert parts["P0"]["withdrawn"] == "0" and parts["P0"]["withdrawn_reason"] == ""
    conds = read_csv(exported / "conditions.csv")
    assert {c["withdrawn"] for c in conds if c["participant_id"] == "P2"} == {"1"}
    assert json.loads((exported / "manifest.json").read_text())["withdrawn"] == ["P2"]
    notes = [
        e for e in read_csv(exported / "events.csv") if e["type"] == "note" and e["participant_id"] == "P2"
    ]
    assert [json.loads(n["data"])["text"] for n in notes] == ["participant withdrew: asked to stop"]


def test_subset_of_participants(study_db, tmp_path, exported):
    out = export_study(study_db, tmp_path / "sub", only_participants=["p1"])  # IDs match case-insensitively
    for fn in (
        "participants.csv",
        "steps.csv",
        "conditions.csv",
        "tlx.csv",
        "interventions.csv",
        "events.csv",
    ):
        rows = read_csv(out / fn)
        assert {r["participant_id"] for r in rows} <= {"P1"}, fn
        full = [r for r in read_csv(exported / fn) if r["participant_id"] == "P1"]
        assert len(rows) == len(full), fn
    with h5py.File(out / "transitions.hdf5") as f:
        assert {f["data"][k].attrs["participant_id"] for k in f["data"]} == {"P1"}
        assert set(f["mask"]) >= {"participant_P1"} and "participant_P0" not in f["mask"]
    assert json.loads((out / "manifest.json").read_text())["participants"] == ["P1"]


def test_cli_export_subset_and_refusals(study_db, tmp_path, capsys):
    from app.cli import main

    assert (
        main(["export", "--study", str(study_db), "--out", str(tmp_path / "a"), "--participant", "P0", "P1"])
        == 0
    )
    assert {r["participant_id"] for r in read_csv(tmp_path / "a" / "participants.csv")} == {"P0", "P1"}
    capsys.readouterr()
    bad = tmp_path / "deep" / "b"
    assert main(["export", "--study", str(study_db), "--out", str(bad), "--participant", "nobody"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "thrifty-study: error: --participant nobody: no such participant"
    )
    assert not (tmp_path / "deep").exists()
    # withdraw: an empty reason, an unknown participant, a second withdrawal
    for args, needle in (
        (["--participant", "P0", "--reason", " "], "--reason must say why"),
        (["--participant", "ghost", "--reason", "x"], "no participant 'ghost'"),
        (["--participant", "P2", "--reason", "x"], "already withdrawn"),
    ):
        assert main(["study", "withdraw", "--study", str(study_db), *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
