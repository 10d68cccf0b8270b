"""The study database: one SQLite file per study, and the durable :class:`EventSink`.

* stdlib ``sqlite3``; WAL journal; ``synchronous=FULL``; autocommit, so every event is one
  committed (and fsynced) transaction before :meth:`StudyStore.emit` returns.
* Schema versioned by the ``schema_version`` table (one row per applied migration) and the
  ordered :data:`MIGRATIONS`. Opening an older database migrates it (after writing a backup copy
  next to it); a newer one is refused.
* One connection guarded by a re-entrant lock: safe to call from several threads.
* Every SQLite failure becomes a :class:`~study.errors.StoreError` whose message says what
  happened (locked, disk full, corrupt, newer schema, read-only, missing) and that the event or
  change was **not** recorded. Nothing is dropped silently.

The ``events`` table is append-only (triggers refuse UPDATE and DELETE).
"""

from __future__ import annotations

import io
import json
import math
import os
import sqlite3
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from study.errors import StoreError
from thrifty_core.events import EVENT_CLASSES, Event, UnknownEventType, decode_event

SOFTWARE = "thrifty-study 0.1.0"
DEFAULT_BUSY_TIMEOUT_S = 5.0

# ------------------------------------------------------------------------------- schema
# (version, description, statements). Append new versions; never edit an applied one.
MIGRATIONS: list[tuple[int, str, list[str]]] = [
    (
        1,
        "initial schema",
        [
            """CREATE TABLE study (
                id INTEGER PRIMARY KEY CHECK (id = 1),
                name TEXT NOT NULL,
                created_wall REAL NOT NULL,
                config_json TEXT NOT NULL,
                config_source TEXT NOT NULL,
                software TEXT NOT NULL
            )""",
            """CREATE TABLE participant (
                id INTEGER PRIMARY KEY,
                participant_id TEXT NOT NULL UNIQUE COLLATE NOCASE,
                idx INTEGER NOT NULL UNIQUE,
                id_source TEXT NOT NULL CHECK (id_source IN ('random', 'typed')),
                condition_order TEXT NOT NULL,
                created_wall REAL NOT NULL,
                note TEXT NOT NULL DEFAULT ''
            )""",
            """CREATE TABLE condition_run (
                id INTEGER PRIMARY KEY,
                participant INTEGER NOT NULL REFERENCES participant(id),
                step_index INTEGER NOT NULL,
                attempt INTEGER NOT NULL DEFAULT 1,
                kind TEXT NOT NULL,
                condition TEXT,
                position INTEGER,
                algorithm TEXT,
                gating TEXT,
                params TEXT NOT NULL DEFAULT '{}',
                status TEXT NOT NULL CHECK (status IN
                    ('pending', 'active', 'completed', 'aborted', 'interrupted')),
                flags TEXT NOT NULL DEFAULT '',
                reason TEXT NOT NULL DEFAULT '',
                owner TEXT,
                started_wall REAL,
                started_mono REAL,
                ended_wall REAL,
                ended_mono REAL,
                UNIQUE (participant, step_index, attempt)
            )""",
            """CREATE TABLE events (
                id INTEGER PRIMARY KEY AUTOINCREMENT,
                participant INTEGER REFERENCES participant(id),
                condition_run INTEGER REFERENCES condition_run(id),
                type TEXT NOT NULL,
                robot INTEGER,
                fleet_step INTEGER,
                t_mono REAL NOT NULL,
                t_wall REAL NOT NULL,
                data TEXT NOT NULL,
                arrays BLOB
            )""",
            "CREATE INDEX events_by_run ON events (condition_run, id)",
            """CREATE TRIGGER events_no_update BEFORE UPDATE ON events
               BEGIN SELECT RAISE(ABORT, 'events are append-only'); END""",
            """CREATE TRIGGER events_no_delete BEFORE DELETE ON events
               BEGIN SELECT RAISE(ABORT, 'events are append-only'); END""",
            """CREATE TABLE tlx (
                id INTEGER PRIMARY KEY,
                participant INTEGER NOT NULL REFERENCES participant(id),
                condition TEXT NOT NULL,
                condition_run INTEGER REFERENCES condition_run(id),
                tlx_run INTEGER REFERENCES condition_run(id),
                mode TEXT NOT NULL,
                scale TEXT NOT NULL,
                value INTEGER NOT NULL,
                t_wall REAL NOT NULL,
                UNIQUE (participant, condition, scale)
            )""",
        ],
    ),
    (
        2,
        "NASA-TLX weights and pairwise comparisons; events index by type",
        [
            "ALTER TABLE tlx ADD COLUMN weight INTEGER",
            """CREATE TABLE tlx_pairwise (
                id INTEGER PRIMARY KEY,
                participant INTEGER NOT NULL REFERENCES participant(id),
                condition TEXT NOT NULL,
                tlx_run INTEGER REFERENCES condition_run(id),
                scale_a TEXT NOT NULL,
                scale_b TEXT NOT NULL,
                chosen TEXT NOT NULL,
                t_wall REAL NOT NULL,
                UNIQUE (participant, condition, scale_a, scale_b)
            )""",
            "CREATE INDEX events_by_type ON events (type, condition_run)",
        ],
    ),
    (
        3,
        "status ended_early (a condition ended before its fleet steps); steps planned/run and "
        "who ended a step",
        [
            # SQLite cannot alter a CHECK constraint: rebuild the table (foreign keys are off
            # during migrations, see apply_migrations; the ids, and so every reference, are kept)
            """CREATE TABLE condition_run_v3 (
                id INTEGER PRIMARY KEY,
                participant INTEGER NOT NULL REFERENCES participant(id),
                step_index INTEGER NOT NULL,
                attempt INTEGER NOT NULL DEFAULT 1,
                kind TEXT NOT NULL,
                condition TEXT,
                position INTEGER,
                algorithm TEXT,
                gating TEXT,
                params TEXT NOT NULL DEFAULT '{}',
                status TEXT NOT NULL CHECK (status IN
                    ('pending', 'active', 'completed', 'ended_early', 'aborted', 'interrupted')),
                flags TEXT NOT NULL DEFAULT '',
                reason TEXT NOT NULL DEFAULT '',
                owner TEXT,
                started_wall REAL,
                started_mono REAL,
                ended_wall REAL,
                ended_mono REAL,
                steps_planned INTEGER,
                steps_run INTEGER,
                ended_by TEXT,
                UNIQUE (participant, step_index, attempt)
            )""",
            """INSERT INTO condition_run_v3 (id, participant, step_index, attempt, kind,
                condition, position, algorithm, gating, params, status, flags, reason, owner,
                started_wall, started_mono, ended_wall, ended_mono)
               SELECT id, participant, step_index, attempt, kind, condition, position, algorithm,
                gating, params, status, flags, reason, owner, started_wall, started_mono,
                ended_wall, ended_mono FROM condition_run""",
            "DROP TABLE condition_run",
            "ALTER TABLE condition_run_v3 RENAME TO condition_run",
        ],
    ),
]
SCHEMA_VERSION = MIGRATIONS[-1][0]


def apply_migrations(conn: sqlite3.Connection, target: int = SCHEMA_VERSION) -> int:
    """Apply the migrations after the database's version up to ``target``; return the new
    version. Each migration is one transaction (all of it or none). ``conn`` must be in
    autocommit mode (``isolation_level=None``)."""
    conn.execute(
        "CREATE TABLE IF NOT EXISTS schema_version (version INTEGER PRIMARY KEY, "
        "description TEXT NOT NULL, applied_wall REAL NOT NULL)"
    )
    current = conn.execute("SELECT COALESCE(MAX(version), 0) FROM schema_version").fetchone()[0]
    # Foreign keys are off while migrating (SQLite's procedure for rebuilding a table: they
    # cannot be switched inside a transaction), and checked before each migration commits.
    fk = conn.execute("PRAGMA foreign_keys").fetchone()[0]
    conn.execute("PRAGMA foreign_keys=OFF")
    try:
        for version, description, statements in MIGRATIONS:
            if version <= current or version > target:
                continue
            conn.execute("BEGIN IMMEDIATE")
            try:
                for sql in statements:
                    conn.execute(sql)
                bad = conn.execute("PRAGMA foreign_key_check").fetchall()
                if bad:
                    raise sqlite3.IntegrityError(
                        f"migration {version} would break {len(bad)} foreign key(s): {bad[:3]}"
                    )
                conn.execute(
                    "INSERT INTO schema_version (version, description, applied_wall) VALUES (?,?,?)",
                    (version, description, time.time()),
                )
                conn.execute("COMMIT")
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            current = version
    finally:
        conn.execute(f"PRAGMA foreign_keys={'ON' if fk else 'OFF'}")
    return current


# ------------------------------------------------------------------------------- errors
def _describe(e: sqlite3.Error, path: Path, what: str) -> StoreError:
    name = getattr(e, "sqlite_errorname", "") or ""
    msg = str(e)
    low = msg.lower()
    if name.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")) or "locked" in low or "busy" in low:
        text = (
            f"{path}: the study database is locked by another program (another "
            f"thrifty-study on the same file?); {what} was not done"
        )
    elif name.startswith("SQLITE_FULL") or "disk is full" in low or "disk full" in low:
        text = f"{path}: the disk is full; {what} was not done (free space, then resume)"
    elif (
        name.startswith(("SQLITE_NOTADB", "SQLITE_CORRUPT")) or "not a database" in low or "malformed" in low
    ):
        text = f"{path}: the study database is corrupt or not a SQLite file ({msg})"
    elif name.startswith("SQLITE_READONLY") or "readonly" in low:
        text = f"{path}: the study database is read-only; {what} was not done"
    elif name.startswith("SQLITE_CANTOPEN") or "unable to open" in low:
        text = f"{path}: cannot open the study database ({msg})"
    elif name.startswith("SQLITE_IOERR") or "disk i/o" in low:
        text = f"{path}: disk I/O error ({msg}); {what} was not done"
    else:
        text = f"{path}: {what} failed: {msg}"
    return StoreError(text)


# ------------------------------------------------------------------------------- encoding
def _jsonable(obj: Any) -> Any:
    """Plain JSON values; numpy scalars/arrays become numbers/lists; NaN/inf become null."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, np.bool_):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store a {type(obj).__name__} in event data")


def encode_data(data: dict[str, Any]) -> str:
    return json.dumps(_jsonable(data), separators=(",", ":"), allow_nan=False)


def encode_arrays(arrays: Mapping[str, Any]) -> bytes | None:
    """``np.savez`` bytes (uncompressed: the arrays are small and emit must be fast)."""
    if not arrays:
        return None
    clean = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise TypeError(f"array {k!r} has dtype object")
        clean[str(k)] = a
    buf = io.BytesIO()
    np.savez(buf, **clean)
    return buf.getvalue()


def decode_arrays(blob: bytes | None) -> dict[str, np.ndarray]:
    if not blob:
        return {}
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@dataclass
class StoredEvent:
    """An event row as read back: ids resolved, ``data`` the stored JSON as written (what
    ``events.csv`` shows), ``arrays`` only if asked for; :attr:`event` is the row as its event
    class (old field names mapped: ``thrifty_core.events.LEGACY_FIELDS``)."""

    id: int
    participant: int | None  # participant row id
    run: int | None  # condition_run row id
    type: str
    robot: int | None
    fleet_step: int | None
    t_mono: float
    t_wall: float
    data: dict[str, Any]
    arrays: dict[str, np.ndarray] | None = None

    @property
    def event(self) -> Event:
        """The typed event (decoded on each access; read it once per row)."""
        try:
            return decode_event(
                self.type,
                self.data,
                robot=self.robot,
                fleet_step=self.fleet_step,
                t_mono=self.t_mono,
                t_wall=self.t_wall,
                arrays=self.arrays,
            )
        except UnknownEventType:
            raise StoreError(f"event {self.id} has an unknown type {self.type!r}") from None


# ------------------------------------------------------------------------------- the store
class StudyStore:
    """The study's SQLite file. Use :meth:`create` for a new study, :meth:`open` otherwise.

    As an :class:`~thrifty_core.events.EventSink`, :meth:`emit` records into the *current run*
    (set by the protocol with :meth:`set_current_run` when a step starts; events emitted while
    no step is active are kept with no run). :meth:`record` is ``emit`` returning the event id.
    """

    def __init__(self, path: str | Path, conn: sqlite3.Connection, readonly: bool) -> None:
        self.path = Path(path)
        self._conn = conn
        self._lock = threading.RLock()
        self.readonly = readonly
        self._current: tuple[int | None, int | None] = (None, None)  # (participant, run)
        self._closed_runs: set[int] = set()
        self.last_event_id: int | None = None

    # -- opening --------------------------------------------------------------------------
    @staticmethod
    def _connect(path: Path, readonly: bool, busy_timeout_s: float) -> sqlite3.Connection:
        try:
            if readonly:
                conn = sqlite3.connect(
                    path.resolve().as_uri() + "?mode=ro",
                    uri=True,
                    timeout=busy_timeout_s,
                    isolation_level=None,
                    check_same_thread=False,
                )
            else:
                conn = sqlite3.connect(
                    str(path), timeout=busy_timeout_s, isolation_level=None, check_same_thread=False
                )
        except sqlite3.Error as e:
            raise _describe(e, path, "opening") from None
        try:
            if not readonly:
                mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
                if str(mode).lower() != "wal":
                    raise StoreError(f"{path}: cannot switch the database to WAL mode ({mode})")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
        except sqlite3.Error as e:
            conn.close()
            raise _describe(e, path, "opening") from None
        return conn

    @classmethod
    def create(
        cls,
        path: str | Path,
        *,
        name: str,
        config_json: str,
        config_source: str,
        busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S,
    ) -> StudyStore:
        """A new study file at ``path`` (which must not exist)."""
        path = Path(path)
        if path.exists():
            raise StoreError(f"{path}: a file already exists there; choose a new study file")
        if not path.parent.is_dir():
            raise StoreError(f"{path}: the folder {path.parent} does not exist")
        # Build in a temp file, then rename: a crash never leaves a half-created study.
        tmp = path.with_name(f".{path.name}.creating-{os.getpid()}")
        for p in (tmp, Path(str(tmp) + "-wal"), Path(str(tmp) + "-shm")):
            p.unlink(missing_ok=True)
        conn = cls._connect(tmp, False, busy_timeout_s)
        try:
            apply_migrations(conn)
            conn.execute(
                "INSERT INTO study (id, name, created_wall, config_json, config_source, software)"
                " VALUES (1, ?, ?, ?, ?, ?)",
                (name, time.time(), config_json, config_source, SOFTWARE),
            )
            conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            conn.execute("PRAGMA journal_mode=DELETE")  # fold the WAL in before the rename
        except sqlite3.Error as e:
            conn.close()
            tmp.unlink(missing_ok=True)
            raise _describe(e, path, "creating the study") from None
        conn.close()
        try:
            os.link(tmp, path)  # fails if ``path`` appeared meanwhile (no overwrite)
        except FileExistsError:
            tmp.unlink(missing_ok=True)
            raise StoreError(f"{path}: a file already exists there; choose a new study file") from None
        except OSError:
            os.replace(tmp, path)
        tmp.unlink(missing_ok=True)
        _fsync_dir(path.parent)
        return cls.open(path, busy_timeout_s=busy_timeout_s)

    @staticmethod
    def _checked_version(conn: sqlite3.Connection, path: Path, check: bool) -> int:
        """The file's schema version, or StoreError: corrupt, not ours, or from a newer version."""
        if check:
            res = conn.execute("PRAGMA quick_check").fetchone()[0]
            if res != "ok":
                raise StoreError(f"{path}: the study database is corrupt ({res})")
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "schema_version" not in tables or "study" not in tables:
            raise StoreError(f"{path}: not a thrifty-study database (no schema_version or study table)")
        version = int(conn.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] or 0)
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{path}: written by a newer thrifty-study (schema version {version}; this "
                f"version reads up to {SCHEMA_VERSION}); upgrade thrifty-study to open it"
            )
        return version

    @classmethod
    def open(
        cls,
        path: str | Path,
        *,
        readonly: bool = False,
        check: bool = True,
        busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S,
    ) -> StudyStore:
        """Open an existing study file, migrating an older schema (read-write only).

        Every check (integrity, the tables, the schema version) is made on a read-only
        connection first: a file that is refused — foreign, corrupt, from a newer version — is
        never written to (a read-write open would switch it to WAL mode)."""
        path = Path(path)
        if not path.is_file():
            raise StoreError(f"{path}: no study database there (create one first)")
        probe = cls._connect(path, True, busy_timeout_s)
        try:
            version = cls._checked_version(probe, path, check)
        except sqlite3.Error as e:
            raise _describe(e, path, "opening") from None
        finally:
            probe.close()
        if version < SCHEMA_VERSION and readonly:
            raise StoreError(
                f"{path}: schema version {version} is older than {SCHEMA_VERSION}; migrate it "
                f"once with `thrifty-study study progress --study {path}` (it keeps a backup "
                f"{path.name}.schema-v{version}.bak), then start again"
            )
        conn = cls._connect(path, readonly, busy_timeout_s)
        try:
            if not readonly:
                version = cls._checked_version(conn, path, False)  # it may have changed meanwhile
            if version < SCHEMA_VERSION:
                backup = path.with_name(f"{path.name}.schema-v{version}.bak")
                if not backup.exists():
                    dst = sqlite3.connect(str(backup))
                    try:
                        conn.backup(dst)
                    finally:
                        dst.close()
                apply_migrations(conn)
        except StoreError:
            conn.close()
            raise
        except sqlite3.Error as e:
            conn.close()
            raise _describe(e, path, "opening") from None
        return cls(path, conn, readonly)

    def close(self) -> None:
        with self._lock:
            try:
                self._conn.close()
            except sqlite3.Error:
                pass

    def __enter__(self) -> StudyStore:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- low level --------------------------------------------------------------------------
    @contextmanager
    def transaction(self, what: str) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` under the lock; any SQLite error -> StoreError."""
        with self._lock:
            try:
                self._conn.execute("BEGIN IMMEDIATE")
            except sqlite3.Error as e:
                raise _describe(e, self.path, what) from None
            try:
                yield self._conn
                self._conn.execute("COMMIT")
            except sqlite3.Error as e:
                _rollback(self._conn)
                raise _describe(e, self.path, what) from None
            except BaseException:
                _rollback(self._conn)
                raise

    @contextmanager
    def reading(self, what: str = "reading") -> Iterator[sqlite3.Connection]:
        """The connection under the store's lock, for several reads that belong together (no
        other thread of this process writes between them); any SQLite error -> StoreError."""
        with self._lock:
            try:
                yield self._conn
            except sqlite3.Error as e:
                raise _describe(e, self.path, what) from None

    def query(self, sql: str, params: Sequence[Any] = (), what: str = "reading") -> list[dict[str, Any]]:
        with self._lock:
            try:
                cur = self._conn.execute(sql, params)
                cols = [d[0] for d in cur.description or ()]
                return [dict(zip(cols, row)) for row in cur.fetchall()]
            except sqlite3.Error as e:
                raise _describe(e, self.path, what) from None

    def schema_version(self) -> int:
        return int(self.query("SELECT MAX(version) AS v FROM schema_version")[0]["v"])

    def study_row(self) -> dict[str, Any]:
        rows = self.query("SELECT * FROM study WHERE id = 1")
        if not rows:
            raise StoreError(f"{self.path}: the study row is missing")
        return rows[0]

    # -- the event sink ---------------------------------------------------------------------
    def set_current_run(self, participant: int | None, run: int | None) -> None:
        """The run that :meth:`emit` records into (``None``: no step is active)."""
        with self._lock:
            self._current = (participant, run)
            if run is not None:
                self._closed_runs.discard(run)

    def mark_run_closed(self, run: int) -> None:
        """Refuse further events for ``run`` (it was completed/aborted/interrupted)."""
        with self._lock:
            self._closed_runs.add(run)
            if self._current[1] == run:
                self._current = (self._current[0], None)

    def emit(self, event: Event) -> None:
        """Record ``event`` into the current run; returns once it is committed to disk."""
        self.record(event)

    def record(
        self,
        event: Event,
        *,
        participant: int | None = None,
        run: int | None = None,
        use_current: bool = True,
    ) -> int:
        """Insert one event (one fsynced transaction) and return its id."""
        if self.readonly:
            raise StoreError(f"{self.path}: opened read-only; event {event.type!r} not recorded")
        if not isinstance(event, Event) or EVENT_CLASSES.get(event.type) is not type(event):
            raise StoreError(f"unknown event type {getattr(event, 'type', event)!r}; not recorded")
        try:
            t_mono = float(event.t_mono)
            t_wall = float(event.t_wall)
            if not (math.isfinite(t_mono) and math.isfinite(t_wall)):
                raise ValueError("clock values must be finite")
            robot = None if event.robot is None else int(event.robot)
            fleet_step = None if event.fleet_step is None else int(event.fleet_step)
            data = encode_data(event.data)
            blob = encode_arrays(event.arrays)
        except (TypeError, ValueError) as e:
            raise StoreError(f"event {event.type!r} cannot be stored ({e}); not recorded") from None
        with self._lock:
            if use_current and run is None:
                participant, run = self._current
            if run is not None and run in self._closed_runs:
                raise StoreError(
                    f"event {event.type!r} arrived after its step (run {run}) ended; not recorded"
                )
            try:
                cur = self._conn.execute(
                    "INSERT INTO events (participant, condition_run, type, robot, fleet_step, "
                    "t_mono, t_wall, data, arrays) VALUES (?,?,?,?,?,?,?,?,?)",
                    (participant, run, event.type, robot, fleet_step, t_mono, t_wall, data, blob),
                )
            except sqlite3.Error as e:
                raise _describe(e, self.path, f"recording event {event.type!r}") from None
            if cur.lastrowid is None:  # pragma: no cover - an INSERT always sets it
                raise StoreError(f"{self.path}: event {event.type!r} got no id")
            self.last_event_id = int(cur.lastrowid)
            return self.last_event_id

    # -- reading events ---------------------------------------------------------------------
    def iter_events(
        self,
        run: int | None = None,
        *,
        types: Sequence[str] | None = None,
        arrays: bool = False,
        batch: int = 2000,
    ) -> Iterator[StoredEvent]:
        """Events in id order (all, or one run's), optionally only some types."""
        cols = "id, participant, condition_run, type, robot, fleet_step, t_mono, t_wall, data"
        if arrays:
            cols += ", arrays"
        where: list[str] = []
        params: list[Any] = []
        if run is not None:
            where.append("condition_run = ?")
            params.append(run)
        if types:
            where.append(f"type IN ({','.join('?' * len(types))})")
            params.extend(types)
        last = 0
        while True:
            clause = " AND ".join(["id > ?"] + where)
            rows = self.query(
                f"SELECT {cols} FROM events WHERE {clause} ORDER BY id LIMIT ?", [last, *params, batch]
            )
            for r in rows:
                try:
                    data = json.loads(r["data"])
                    arr = decode_arrays(r["arrays"]) if arrays else None
                except (ValueError, OSError) as e:
                    raise StoreError(f"{self.path}: event {r['id']} is unreadable ({e})") from None
                yield StoredEvent(
                    r["id"],
                    r["participant"],
                    r["condition_run"],
                    r["type"],
                    r["robot"],
                    r["fleet_step"],
                    r["t_mono"],
                    r["t_wall"],
                    data,
                    arr,
                )
            if len(rows) < batch:
                return
            last = rows[-1]["id"]

    def event_count(self, run: int | None = None) -> int:
        if run is None:
            return int(self.query("SELECT COUNT(*) AS n FROM events")[0]["n"])
        return int(self.query("SELECT COUNT(*) AS n FROM events WHERE condition_run = ?", [run])[0]["n"])


class RunSink:
    """An :class:`EventSink` bound to a function that names the run to record into."""

    def __init__(self, store: StudyStore, target: Any) -> None:
        self.store = store
        self._target = target  # () -> (participant_row_id, run_row_id | None)

    def emit(self, event: Event) -> None:
        self.record(event)

    def record(self, event: Event) -> int:
        participant, run = self._target()
        return self.store.record(event, participant=participant, run=run, use_current=False)


def _rollback(conn: sqlite3.Connection) -> None:
    try:
        conn.execute("ROLLBACK")
    except sqlite3.Error:
        pass


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
