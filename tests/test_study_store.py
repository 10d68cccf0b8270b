"""The SQLite store: durability settings, migrations, and clear errors for bad databases."""

import sqlite3
import threading
from dataclasses import dataclass

import numpy as np
import pytest
from fake_session import small_config

from study.errors import StoreError
from study.protocol import Study
from study.store import MIGRATIONS, SCHEMA_VERSION, StudyStore, apply_migrations
from thrifty_core import events as E
from thrifty_core.errors import ThriftyError
from thrifty_core.events import Emitter, Event, FakeClock, HumanAction, Note, RobotAction


@pytest.fixture
def path(tmp_path):
    p = tmp_path / "s.sqlite"
    Study.create(p, small_config(5)).close()
    return p


def test_pragmas_and_schema(path):
    with StudyStore.open(path) as st:
        c = st._conn
        assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert c.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert st.schema_version() == SCHEMA_VERSION == 3
        versions = [r["version"] for r in st.query("SELECT version FROM schema_version")]
        assert versions == [1, 2, 3]
        cols = {r["name"] for r in st.query("PRAGMA table_info(events)")}
        assert cols == {
            "id",
            "participant",
            "condition_run",
            "type",
            "robot",
            "fleet_step",
            "t_mono",
            "t_wall",
            "data",
            "arrays",
        }


def test_event_round_trip_and_append_only(path):
    with StudyStore.open(path) as st:
        em = Emitter(st, FakeClock(3.5))
        obs = np.arange(51, dtype=np.float32)
        em(
            HumanAction(
                robot=2, fleet_step=7, key="w", t=np.int64(3), arrays={"obs": obs, "action": np.ones(5)}
            )
        )
        eid = st.last_event_id
        em(Note(text={"value": np.float64(np.nan), "n": np.int64(3)}))  # numpy values become JSON
        ev, note = list(st.iter_events(arrays=True))
        assert (ev.id, ev.type, ev.robot, ev.fleet_step, ev.t_mono) == (eid, "human_action", 2, 7, 3.5)
        assert ev.t_wall == 3.5 + 1_700_000_000.0
        # optional fields left out while None; operator 0: the one person
        assert ev.data == {"mode": 1, "key": "w", "t": 3, "operator": 0}
        assert note.data == {"text": {"value": None, "n": 3}}
        assert ev.arrays["obs"].dtype == np.float32
        np.testing.assert_array_equal(ev.arrays["obs"], obs)
        typed = ev.event  # the row as its class, arrays included
        assert isinstance(typed, HumanAction) and (typed.key, typed.t, typed.mode, typed.episode) == (
            "w",
            3,
            1,
            None,
        )
        assert (typed.robot, typed.fleet_step, typed.t_mono) == (2, 7, 3.5)
        np.testing.assert_array_equal(typed.arrays["obs"], obs)
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            st._conn.execute("UPDATE events SET type = 'x'")
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            st._conn.execute("DELETE FROM events")
        with pytest.raises(StoreError, match="unknown event type"):
            st.emit(Event())  # the base class is no event type

        @dataclass(frozen=True, kw_only=True, eq=False)
        class Unlisted(Note):  # a class the catalogue does not hold under its type
            pass

        with pytest.raises(StoreError, match="unknown event type"):
            st.emit(Unlisted())
        with pytest.raises(StoreError, match="cannot be stored"):
            st.emit(Note(text=object()))
        assert st.event_count() == 2


def test_threads(path):
    with StudyStore.open(path) as st:
        em = Emitter(st, FakeClock())
        ids: list[int] = []
        lock = threading.Lock()

        def work(k):
            for i in range(40):
                em(E.RobotAction(robot=k, fleet_step=i, arrays={"action": np.zeros(5)}))
                with lock:
                    ids.append(st.last_event_id)

        threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert st.event_count() == 160
        per_robot = {}
        for e in st.iter_events():
            per_robot.setdefault(e.robot, []).append(e.fleet_step)
        assert all(v == list(range(40)) for v in per_robot.values()) and len(per_robot) == 4


def test_create_refuses_existing_and_missing_folder(path, tmp_path):
    with pytest.raises(StoreError, match="already exists"):
        Study.create(path, small_config(5))
    with pytest.raises(StoreError, match="does not exist"):
        Study.create(tmp_path / "no" / "s.sqlite", small_config(5))
    with pytest.raises(StoreError, match="no study database"):
        Study.open(tmp_path / "missing.sqlite")


def test_newer_schema_refused(path):
    c = sqlite3.connect(path)
    c.execute("INSERT INTO schema_version VALUES (99, 'future', 0)")
    c.commit()
    c.close()
    with pytest.raises(
        StoreError,
        match=r"newer thrifty-study \(schema version 99; this "
        r"version reads up to 3\)",
    ):
        Study.open(path)


def test_a_refused_file_is_never_written(tmp_path, path):
    """A foreign SQLite file, or one from a newer version, is refused before any read-write
    connection exists: not switched to WAL, not a byte changed, no -wal/-shm left beside it."""
    other = tmp_path / "other.sqlite"
    c = sqlite3.connect(other)
    c.execute("CREATE TABLE t (x)")
    c.commit()
    c.close()
    c = sqlite3.connect(path)
    c.execute("PRAGMA journal_mode=DELETE")
    c.execute("INSERT INTO schema_version VALUES (99, 'future', 0)")
    c.commit()
    c.close()
    for f, why in ((other, "not a thrifty-study database"), (path, "newer thrifty-study")):
        before = f.read_bytes()
        for readonly in (False, True):
            with pytest.raises(StoreError, match=why):
                Study.open(f, readonly=readonly)
        assert f.read_bytes() == before
        c = sqlite3.connect(f)
        assert c.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
        c.close()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("other")) == ["other.sqlite"]


def test_corrupt_and_foreign_files(tmp_path, path):
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"this is not a database at all" * 200)
    with pytest.raises(StoreError, match="corrupt or not a SQLite file"):
        Study.open(junk)
    other = tmp_path / "other.sqlite"
    c = sqlite3.connect(other)
    c.execute("CREATE TABLE t (x)")
    c.commit()
    c.close()
    with pytest.raises(StoreError, match="not a thrifty-study database"):
        Study.open(other)
    # damage pages inside a real study file
    with Study.open(path) as s:
        em = s.emitter()
        for _ in range(300):
            em(E.Note(text="x" * 200))
        s.store._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    raw = bytearray(path.read_bytes())
    assert len(raw) > 8 * 4096
    for off in range(4096 * 2, len(raw), 4096):
        raw[off : off + 64] = b"\xff" * 64
    path.write_bytes(bytes(raw))
    with pytest.raises(StoreError) as ei:
        Study.open(path)
    assert "corrupt" in str(ei.value)
    assert isinstance(ei.value, ThriftyError)


def test_locked_database(path):
    with StudyStore.open(path, busy_timeout_s=0.2) as st:
        other = sqlite3.connect(path, isolation_level=None)
        other.execute("BEGIN EXCLUSIVE")
        try:
            with pytest.raises(StoreError, match="locked by another program.*not done"):
                st.emit(Note(t_mono=1.0, t_wall=2.0, text=1))
        finally:
            other.execute("ROLLBACK")
            other.close()
        st.emit(Note(t_mono=1.0, t_wall=2.0, text=2))
        assert [e.data["text"] for e in st.iter_events()] == [2]


def test_disk_full(path):
    with StudyStore.open(path) as st:
        pages = st._conn.execute("PRAGMA page_count").fetchone()[0]
        st._conn.execute(f"PRAGMA max_page_count = {pages + 1}")
        big = {"obs": np.zeros(20_000)}
        with pytest.raises(StoreError, match="disk is full.*was not done"):
            for _ in range(5):
                st.emit(RobotAction(arrays=big))
        n = st.event_count()
    with StudyStore.open(path) as st:
        assert st.event_count() == n  # what was acknowledged is there; nothing half-written


def test_readonly(path):
    with StudyStore.open(path, readonly=True) as st:
        with pytest.raises(StoreError, match="read-only"):
            st.emit(Note())


def test_migration_from_version_1(tmp_path):
    p = tmp_path / "old.sqlite"
    c = sqlite3.connect(p, isolation_level=None)
    assert apply_migrations(c, target=1) == 1
    cols = {r[1] for r in c.execute("PRAGMA table_info(tlx)")}
    assert "weight" not in cols
    cfg = small_config(5)
    import json

    c.execute("INSERT INTO study VALUES (1, 'old', 0, ?, 'x', 'v0')", (json.dumps(cfg.to_dict()),))
    c.execute(
        "INSERT INTO participant (participant_id, idx, id_source, condition_order, "
        "created_wall) VALUES ('P1', 0, 'typed', '[]', 0)"
    )
    c.execute(
        "INSERT INTO condition_run (participant, step_index, kind, status) VALUES (1, 0, 'tlx', 'completed')"
    )
    c.execute(
        "INSERT INTO events (participant, condition_run, type, t_mono, t_wall, data) "
        "VALUES (1, 1, 'note', 1.0, 2.0, '{\"text\": \"old\"}')"
    )
    c.execute(
        "INSERT INTO tlx (participant, condition, condition_run, tlx_run, mode, scale, "
        "value, t_wall) VALUES (1, 'SafeDAgger', NULL, 1, 'paper', 'frustration', 4, 0)"
    )
    c.close()
    before = p.read_bytes()
    with pytest.raises(
        StoreError, match=r"older than 3; migrate it once with `thrifty-study study progress --study "
    ):
        Study.open(p, readonly=True)  # read-only (serve's and replay's checks): told how to migrate
    assert p.read_bytes() == before and not (tmp_path / "old.sqlite.schema-v1.bak").exists()
    with StudyStore.open(p) as st:
        assert st.schema_version() == SCHEMA_VERSION
        assert [r["version"] for r in st.query("SELECT version FROM schema_version")] == list(
            range(1, SCHEMA_VERSION + 1)
        )
        row = st.query("SELECT scale, value, weight FROM tlx")[0]
        assert row == {"scale": "frustration", "value": 4, "weight": None}
        assert st.query("SELECT COUNT(*) AS n FROM tlx_pairwise")[0]["n"] == 0
        assert [e.data for e in st.iter_events()] == [{"text": "old"}]
        idx = {r["name"] for r in st.query("SELECT name FROM sqlite_master WHERE type='index'")}
        assert "events_by_type" in idx
    backup = tmp_path / "old.sqlite.schema-v1.bak"
    assert backup.is_file()
    b = sqlite3.connect(backup)
    assert b.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] == 1
    b.close()
    with Study.open(p) as s:  # the migrated file works for the protocol too
        assert [x.participant_id for x in s.participants()] == ["P1"]


def test_migrations_are_ordered():
    versions = [v for v, _, _ in MIGRATIONS]
    assert versions == list(range(1, len(versions) + 1))
