"""The study protocol: participants, their sessions of steps, and the step state machine.

A study has participants; each participant has a **session**: a fixed list of steps built when
the participant is added (so the condition order is stored, not recomputed):

1. practice steps (those switched on in the config): ``practice_concentration`` (a 12-card
   game), ``practice_operator_demo`` (the experimenter performs one robot-gated episode),
   ``practice_robot_gated`` (robot-gated practice: it goes on, new episodes, until the
   participant has served one help request and handed it back and taken
   ``practice.robot_gated_min_human_actions`` human steps, or the experimenter ends it),
   ``practice_human_gated`` (free
   exploration of the human-gated interface);
2. one ``condition`` step per condition, in the participant's order (Latin square row or seeded
   shuffle); with TLX mode ``per_condition`` or ``full`` each is followed by a ``tlx`` step;
3. with TLX mode ``paper``: one ``tlx`` step rating every condition.

Each step is a row of ``condition_run`` (one row per *attempt*). Status of an attempt:
``pending -> active -> completed | ended_early | aborted``, or ``active -> interrupted``
(crash; see :meth:`Study.resume`). ``ended_early``: a ``condition`` completed (e.g. by the
experimenter) before it ran its planned fleet steps (its events say how many ran); like
``completed`` it counts as done, so the session goes on, but its data are kept out of Table 7
and the statistics unless asked for (``study.report``). Steps run strictly in order: :meth:`Study.next` refuses while a step is
active, so a step must be completed or aborted before the next one (no skipping; aborting a
step that has not started records it as ``aborted`` with flag ``not_run``).

A driver (the app, or a simulated participant) does::

    study = Study.open("study.sqlite")
    study.start(pid)                       # or study.resume(pid) after a crash
    while (step := study.current_step(pid)) is not None:
        run_it(step, study.emitter(pid))   # emits events into the store
        if step.kind == "tlx":
            study.submit_tlx(pid, answers)  # stores the answers and completes the step
        else:
            study.complete(pid)
        study.next(pid)                    # the next step, or None when the session is done
"""

from __future__ import annotations

import json
import os
import re
import secrets
import socket
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from study import tlx as tlxmod
from study.config import StudyConfig, config_from_dict, load_config
from study.errors import ProtocolError, TLXError
from study.latin import condition_order
from study.store import RunSink, StudyStore
from thrifty_core.events import Clock, ConditionEnd, ConditionStart, Emitter, SystemClock, decode_event

PARTICIPANT_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
_ID_ALPHABET = "ABCDEFGHJKLMNPQRSTUVWXYZ23456789"  # no 0/O, 1/I


class StepKind(StrEnum):
    """The kinds of session steps (stored as their value in ``condition_run.kind``)."""

    PRACTICE_CONCENTRATION = "practice_concentration"
    PRACTICE_OPERATOR_DEMO = "practice_operator_demo"
    PRACTICE_ROBOT_GATED = "practice_robot_gated"
    PRACTICE_HUMAN_GATED = "practice_human_gated"
    CONDITION = "condition"
    TLX = "tlx"


STEP_KINDS: tuple[str, ...] = tuple(StepKind)
FINISHED = ("completed", "ended_early", "aborted")  # done: the session may go on


def _part_reminder(run: dict[str, Any]) -> str:
    """A neutral reminder of a condition run for the TLX form: what the participant did and
    when, never the algorithm's name."""
    import time as _time

    what = (
        "you watched the robots and took one over when you chose"
        if run.get("gating") == "human"
        else "the robots called you for help; you played Concentration in between"
    )
    when = ""
    if run.get("started_wall"):
        when = _time.strftime("%H:%M", _time.localtime(run["started_wall"]))
        if run.get("ended_wall"):
            when += "–" + _time.strftime("%H:%M", _time.localtime(run["ended_wall"]))
        when = f" ({when})"
    note = "" if run.get("status") == "completed" else " — this part was stopped before its end"
    return what + when + note


def random_participant_id() -> str:
    """A random ID like ``P7KQ2XM`` (what the app assigns when none is typed)."""
    return "P" + "".join(secrets.choice(_ID_ALPHABET) for _ in range(6))


def validate_participant_id(pid: Any) -> str:
    if not isinstance(pid, str) or not PARTICIPANT_ID_RE.match(pid):
        raise ProtocolError(f"participant ID {pid!r} is invalid: use 1-32 letters, digits, '_' or '-'")
    return pid


def build_plan(config: StudyConfig, order: list[int], participant_id: str = "") -> list[dict[str, Any]]:
    """The session's steps for a participant whose condition order is ``order``."""
    pr = config.practice
    task = {k: v for k, v in vars(config.task).items() if v is not None}
    steps: list[dict[str, Any]] = []

    def add(kind: StepKind, params: dict[str, Any], **cols: Any) -> None:
        steps.append(
            {
                "kind": kind,
                "params": params,
                "condition": None,
                "position": None,
                "algorithm": None,
                "gating": None,
                **cols,
            }
        )

    if pr.concentration:
        add(StepKind.PRACTICE_CONCENTRATION, {"cards": config.concentration.practice_cards})
    if pr.operator_demo:
        add(
            StepKind.PRACTICE_OPERATOR_DEMO,
            {
                "episodes": 1,
                "robots": pr.robots,
                "by": "experimenter",
                "task": task,
                "cards": config.concentration.study_cards,
            },
            algorithm=pr.robot_gated_algorithm,
            gating="robot",
        )
    if pr.robot_gated_episode:
        add(
            StepKind.PRACTICE_ROBOT_GATED,
            {
                "episodes": 1,
                "robots": pr.robots,
                "by": "participant",
                "task": task,
                "cards": config.concentration.study_cards,
                "min_interventions": 1,
                "min_human_actions": pr.robot_gated_min_human_actions,
            },
            algorithm=pr.robot_gated_algorithm,
            gating="robot",
        )
    if pr.human_gated_exploration:
        add(
            StepKind.PRACTICE_HUMAN_GATED,
            {"free_exploration": True, "robots": pr.robots, "task": task},
            algorithm=pr.human_gated_algorithm,
            gating="human",
        )
    mode = config.tlx.mode
    rng = tlxmod.range_for(mode)
    # pairwise weights: after each part's ratings, or once per session after all parts (its own
    # ``tlx`` step, params ``weights_for``); ``pairs``: the comparisons in the order and with the
    # sides this participant is shown (seeded, see study.tlx.pair_order)
    each_part = config.tlx.pairwise_weights and config.tlx.pairwise_when == "each_part"
    tlx_common = {
        "mode": mode,
        "scales": list(tlxmod.scales_for(mode)),
        "low": rng.low,
        "high": rng.high,
        "step": rng.step,
        "pairwise": each_part,
    }

    def pairs(salt: str) -> list[list[str]]:
        return [list(p) for p in tlxmod.pair_order(config.seed, participant_id, salt)]

    names = []
    for pos, ci in enumerate(order, start=1):
        c = config.conditions[ci]
        names.append(c.name)
        params = {
            "fleet_steps": c.fleet_steps,
            "robots": c.robots,
            # the fleet's shape (app.session passes them to app.live.LiveCondition): M operator
            # seats, the allocation policy, t_T and t_R (docs/DATA.md "The study config")
            "operators": c.operators,
            "allocation": c.allocation,
            "min_intervention_steps": c.min_intervention_steps,
            "hard_reset_steps": c.hard_reset_steps,
            "online_learning": c.online_learning,
            "task": task,
            "of": len(order),
        }
        if c.gating == "robot":
            params["cards"] = c.cards
        add(
            StepKind.CONDITION, params, condition=c.name, position=pos, algorithm=c.algorithm, gating=c.gating
        )
        if mode in ("per_condition", "full"):
            extra = {"pairs": pairs(f"part{pos}")} if each_part else {}
            add(
                StepKind.TLX,
                {**tlx_common, "rates": [c.name], **extra},
                condition=c.name,
                position=pos,
                algorithm=c.algorithm,
            )
    if mode == "paper":
        add(StepKind.TLX, {**tlx_common, "rates": names})
    if config.tlx.pairwise_weights and not each_part:
        add(
            StepKind.TLX,
            {**tlx_common, "rates": [], "pairwise": True, "weights_for": names, "pairs": pairs("session")},
        )
    return steps


@dataclass(frozen=True)
class Step:
    """One step of a participant's session (its latest attempt)."""

    run_id: int
    participant_id: str
    index: int  # 0-based position in the session
    attempt: int
    kind: StepKind
    status: str
    flags: tuple[str, ...]
    condition: str | None
    position: int | None  # 1-based position of the condition in the participant's order
    algorithm: str | None
    gating: str | None
    params: dict[str, Any] = field(default_factory=dict)
    reason: str = ""
    owner: str | None = None
    started_wall: float | None = None
    ended_wall: float | None = None
    steps_planned: int | None = None  # conditions: planned fleet steps (set when it ends)
    steps_run: int | None = None  # conditions: fleet steps run (set when it ends)
    ended_by: str | None = None  # who ended it: app, experimenter, ...

    @property
    def title(self) -> str:
        return _TITLES[self.kind](self)


def _tlx_title(step: Step) -> str:
    p = step.params
    if "weights_for" in p:
        return "NASA-TLX: the 15 pairwise comparisons (weights for every part)"
    rates = p.get("rates", [])
    what = ", ".join(rates) if len(rates) <= 1 else f"all {len(rates)} conditions"
    return f"NASA-TLX ({p.get('mode')}): {what}"


def _fleet_title(step: Step) -> str:
    """``, 6 robots, 2 operators, cur`` for a fleet other than one operator with FIFO."""
    p = step.params
    ops, alloc = int(p.get("operators", 1)), str(p.get("allocation", "fifo"))
    if ops == 1 and alloc == "fifo":
        return ""
    return f", {p.get('robots')} robots, {ops} operator{'s' if ops > 1 else ''}, {alloc}"


_TITLES: dict[StepKind, Callable[[Step], str]] = {
    StepKind.PRACTICE_CONCENTRATION: lambda s: f"Practice: Concentration ({s.params.get('cards')} cards)",
    StepKind.PRACTICE_OPERATOR_DEMO: lambda s: (
        "Practice: the experimenter demonstrates one robot-gated episode"
    ),
    StepKind.PRACTICE_ROBOT_GATED: lambda s: (
        "Practice: robot-gated (until one help request is served and handed back)"
    ),
    StepKind.PRACTICE_HUMAN_GATED: lambda s: "Practice: explore the human-gated interface",
    StepKind.CONDITION: lambda s: (
        f"Condition {s.position}/{s.params.get('of')}: {s.condition} "
        f"({s.algorithm}, {s.gating}-gated, {s.params.get('fleet_steps')} fleet steps{_fleet_title(s)})"
    ),
    StepKind.TLX: _tlx_title,
}


SIMULATED_NOTE = "simulated participant (thrifty-study simulate)"
"""How ``simulate`` marks the participants it adds (the start of their note): a study file never
mixes them with real ones (``simulate`` refuses a study that holds any other participant)."""


@dataclass(frozen=True)
class Participant:
    row_id: int
    participant_id: str
    index: int
    id_source: str
    order: tuple[str, ...]  # condition names in the participant's order
    created_wall: float
    note: str = ""

    @property
    def simulated(self) -> bool:
        """Added by ``thrifty-study simulate`` (its note starts with :data:`SIMULATED_NOTE`)."""
        return self.note.startswith(SIMULATED_NOTE)


@dataclass(frozen=True)
class Progress:
    participant: Participant
    state: str  # not_started | in_progress | finished
    done: int
    total: int
    steps: tuple[Step, ...]
    current: Step | None  # the active step
    stale: bool = False  # the active step's process is gone (resume it)

    def format(self) -> str:
        p = self.participant
        head = (
            f"participant {p.participant_id} (#{p.index}, order: {' > '.join(p.order)}): "
            f"{self.done}/{self.total} steps done, {self.state.replace('_', ' ')}"
        )
        if self.stale:
            head += " - interrupted (its process is gone): resume it"
        lines = [head]
        for s in self.steps:
            extra = []
            if s.attempt > 1:
                extra.append(f"attempt {s.attempt}")
            if s.flags:
                extra.append("flags " + ",".join(s.flags))
            if s.status == "ended_early":
                extra.append(
                    f"ran {s.steps_run} of {s.steps_planned} fleet steps"
                    + (f", ended by the {s.ended_by}" if s.ended_by else "")
                )
            if s.reason:
                extra.append(f"reason: {s.reason}")
            tail = f"  [{'; '.join(extra)}]" if extra else ""
            lines.append(f"  {s.index + 1:2d}. {s.status:<11} {s.title}{tail}")
        return "\n".join(lines)


def _flags(text: str) -> tuple[str, ...]:
    return tuple(f for f in text.split(",") if f)


def _add_flags(text: str, *new: str) -> str:
    cur = list(_flags(text))
    for f in new:
        if f not in cur:
            cur.append(f)
    return ",".join(cur)


def _owner_alive(owner: str | None, me: str) -> bool | None:
    """Is the process that owns a run still running? None: cannot tell (another host)."""
    if not owner or owner == me:
        return False
    try:
        host, pid_s, _token = owner.rsplit(":", 2)
        pid = int(pid_s)
    except ValueError:
        return None
    if host != socket.gethostname():
        return None
    if pid == os.getpid():
        return False  # another Study object of this process: it is ours to take over
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Study:
    """A study database plus its protocol. Thread-safe through the store's lock."""

    def __init__(self, store: StudyStore, clock: Clock | None = None) -> None:
        self.store = store
        self.clock = clock or SystemClock()
        row = store.study_row()
        self.name: str = row["name"]
        self.config: StudyConfig = config_from_dict(
            json.loads(row["config_json"]), source=f"{store.path} (stored config)", stored=True
        )
        self.owner = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._active: dict[int, int] = {}  # participant row id -> run row id activated here

    # -- opening ----------------------------------------------------------------------------
    @classmethod
    def create(
        cls, db_path: str | Path, config: StudyConfig | str | Path | None = None, clock: Clock | None = None
    ) -> Study:
        """A new study file with ``config`` (a StudyConfig, a config file, or None: default)."""
        if not isinstance(config, StudyConfig):
            config = load_config(config)
        store = StudyStore.create(
            db_path,
            name=config.name,
            config_json=json.dumps(config.to_dict(), sort_keys=True),
            config_source=config.source,
        )
        return cls(store, clock)

    @classmethod
    def open(cls, db_path: str | Path, clock: Clock | None = None, *, readonly: bool = False) -> Study:
        return cls(StudyStore.open(db_path, readonly=readonly), clock)

    def close(self) -> None:
        self.store.close()

    def __enter__(self) -> Study:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- participants -----------------------------------------------------------------------
    def add_participant(self, participant_id: str | None = None, note: str = "") -> str:
        """Add a participant (a random ID if none is given); return the ID."""
        source = "typed"
        if participant_id is None:
            source = "random"
        else:
            validate_participant_id(participant_id)
        n = len(self.config.conditions)
        with self.store.transaction("adding a participant") as conn:
            if participant_id is None:
                for _ in range(100):
                    cand = random_participant_id()
                    if not conn.execute(
                        "SELECT 1 FROM participant WHERE participant_id = ?", (cand,)
                    ).fetchone():
                        participant_id = cand
                        break
                else:  # pragma: no cover - 32^6 IDs
                    raise ProtocolError("could not find an unused random participant ID")
            dup = conn.execute(
                "SELECT participant_id FROM participant WHERE participant_id = ?", (participant_id,)
            ).fetchone()
            if dup:
                raise ProtocolError(
                    f"participant ID {participant_id!r} is already used "
                    f"(as {dup[0]!r}; IDs are case-insensitive)"
                )
            idx = conn.execute("SELECT COALESCE(MAX(idx) + 1, 0) FROM participant").fetchone()[0]
            order = condition_order(self.config.ordering, idx, n, self.config.seed)
            names = [self.config.conditions[i].name for i in order]
            cur = conn.execute(
                "INSERT INTO participant (participant_id, idx, id_source, condition_order, "
                "created_wall, note) VALUES (?,?,?,?,?,?)",
                (participant_id, idx, source, json.dumps(names), self.clock.wall(), note),
            )
            pk = cur.lastrowid
            for i, s in enumerate(build_plan(self.config, order, participant_id)):
                conn.execute(
                    "INSERT INTO condition_run (participant, step_index, attempt, kind, "
                    "condition, position, algorithm, gating, params, status) "
                    "VALUES (?,?,1,?,?,?,?,?,?, 'pending')",
                    (
                        pk,
                        i,
                        s["kind"],
                        s["condition"],
                        s["position"],
                        s["algorithm"],
                        s["gating"],
                        json.dumps(s["params"], sort_keys=True),
                    ),
                )
        return participant_id

    def participants(self) -> list[Participant]:
        rows = self.store.query("SELECT * FROM participant ORDER BY idx")
        return [self._participant_from_row(r) for r in rows]

    def participant(self, participant_id: str) -> Participant:
        rows = self.store.query("SELECT * FROM participant WHERE participant_id = ?", [participant_id])
        if not rows:
            raise ProtocolError(f"no participant {participant_id!r} in study {self.name!r}")
        return self._participant_from_row(rows[0])

    @staticmethod
    def _participant_from_row(r: dict[str, Any]) -> Participant:
        return Participant(
            r["id"],
            r["participant_id"],
            r["idx"],
            r["id_source"],
            tuple(json.loads(r["condition_order"])),
            r["created_wall"],
            r["note"],
        )

    # -- steps ------------------------------------------------------------------------------
    def _latest_rows(self, conn: Any, pk: int) -> list[dict[str, Any]]:
        cur = conn.execute(
            "SELECT * FROM condition_run r WHERE participant = ? AND attempt = "
            "(SELECT MAX(attempt) FROM condition_run r2 WHERE r2.participant = r.participant "
            "AND r2.step_index = r.step_index) ORDER BY step_index",
            (pk,),
        )
        cols = [d[0] for d in cur.description]
        return [dict(zip(cols, row)) for row in cur.fetchall()]

    @staticmethod
    def _step(row: dict[str, Any], pid: str) -> Step:
        return Step(
            run_id=row["id"],
            participant_id=pid,
            index=row["step_index"],
            attempt=row["attempt"],
            kind=StepKind(row["kind"]),
            status=row["status"],
            flags=_flags(row["flags"]),
            condition=row["condition"],
            position=row["position"],
            algorithm=row["algorithm"],
            gating=row["gating"],
            params=json.loads(row["params"]),
            reason=row["reason"],
            owner=row["owner"],
            started_wall=row["started_wall"],
            ended_wall=row["ended_wall"],
            steps_planned=row.get("steps_planned"),
            steps_run=row.get("steps_run"),
            ended_by=row.get("ended_by"),
        )

    def steps(self, participant_id: str) -> list[Step]:
        """The session's steps (latest attempt of each), in order."""
        p = self.participant(participant_id)
        with self.store.reading("reading the session's steps") as conn:
            rows = self._latest_rows(conn, p.row_id)
        return [self._step(r, p.participant_id) for r in rows]

    def current_step(self, participant_id: str) -> Step | None:
        """The active step (being run), or None (not started, between steps, or finished)."""
        for s in self.steps(participant_id):
            if s.status == "active":
                return s
        return None

    def upcoming_step(self, participant_id: str) -> Step | None:
        """The step :meth:`next` would start (None when none is pending)."""
        for s in self.steps(participant_id):
            if s.status == "pending":
                return s
        return None

    def _now(self) -> tuple[float, float]:
        return self.clock.wall(), self.clock.monotonic()

    def _activate(self, pk: int, run: int) -> None:
        self._active[pk] = run
        self.store.set_current_run(pk, run)

    def _deactivate(self, pk: int, run: int) -> None:
        if self._active.get(pk) == run:
            del self._active[pk]
        self.store.mark_run_closed(run)

    def start(self, participant_id: str) -> Step:
        """Start the participant's session (its first step)."""
        if any(s.status != "pending" for s in self.steps(participant_id)):
            raise ProtocolError(
                f"participant {participant_id!r}'s session has already started: use next() to "
                "go on, or resume() after a crash"
            )
        step = self.next(participant_id)
        assert step is not None
        return step

    def next(self, participant_id: str) -> Step | None:
        """Start the next pending step and return it; None when the session is finished.

        Refused while a step is active: complete or abort it first (no skipping)."""
        p = self.participant(participant_id)
        wall, mono = self._now()
        with self.store.transaction("starting the next step") as conn:
            rows = self._latest_rows(conn, p.row_id)
            for r in rows:
                if r["status"] in ("active", "interrupted"):
                    s = self._step(r, p.participant_id)
                    raise ProtocolError(
                        f"step {s.index + 1} ({s.title}) of participant {participant_id!r} is "
                        f"still active: complete or abort it first"
                    )
            nxt = next((r for r in rows if r["status"] == "pending"), None)
            if nxt is None:
                return None
            conn.execute(
                "UPDATE condition_run SET status = 'active', started_wall = ?, started_mono = ?, "
                "owner = ? WHERE id = ?",
                (wall, mono, self.owner, nxt["id"]),
            )
            nxt.update(status="active", started_wall=wall, started_mono=mono, owner=self.owner)
        self._activate(p.row_id, nxt["id"])
        return self._step(nxt, p.participant_id)

    def _require_active(self, conn: Any, p: Participant) -> dict[str, Any]:
        for r in self._latest_rows(conn, p.row_id):
            if r["status"] == "active":
                return r
        raise ProtocolError(f"participant {p.participant_id!r} has no active step (start() or next() first)")

    def _check_owner(self, r: dict[str, Any], force: bool, pid: str) -> None:
        alive = _owner_alive(r["owner"], self.owner)
        if alive and not force:
            raise ProtocolError(
                f"participant {pid!r}'s step {r['step_index'] + 1} is being run by another "
                f"process ({r['owner']}); abort it in that program (its experimenter page), or close it first"
            )
        if alive is None and not force:
            raise ProtocolError(
                f"participant {pid!r}'s step {r['step_index'] + 1} was started on another "
                f"machine ({r['owner']}); pass --force (force=True) if that program is closed"
            )

    @staticmethod
    def _steps_of_run(conn: Any, r: dict[str, Any]) -> tuple[int | None, int | None]:
        """(planned, run) fleet steps of a condition attempt, from its events: the first
        ``condition_start``'s planned steps (else the step's configured ``fleet_steps``) and the
        last ``condition_end``'s steps (else the largest fleet_step: steps are numbered from 1;
        0 when the attempt has no event at all: it never ran)."""
        planned = run = None
        for typ, data in conn.execute(
            "SELECT type, data FROM events WHERE condition_run = ? AND type IN "
            "('condition_start', 'condition_end') ORDER BY id",
            (r["id"],),
        ):
            ev = decode_event(typ, json.loads(data))  # old rows' fleet_steps: events.LEGACY_FIELDS
            raw = (
                ev.planned_steps
                if isinstance(ev, ConditionStart)
                else ev.steps
                if isinstance(ev, ConditionEnd)
                else None
            )
            v = raw if isinstance(raw, int) and not isinstance(raw, bool) else None
            if isinstance(ev, ConditionStart) and planned is None:
                planned = v
            elif isinstance(ev, ConditionEnd) and v is not None:
                run = v
        if planned is None:
            fs = json.loads(r["params"]).get("fleet_steps")
            planned = fs if isinstance(fs, int) else None
        if run is None:
            m = conn.execute(
                "SELECT MAX(fleet_step) FROM events WHERE condition_run = ?", (r["id"],)
            ).fetchone()[0]
            if m is not None:
                run = int(m)
            elif (
                conn.execute("SELECT 1 FROM events WHERE condition_run = ? LIMIT 1", (r["id"],)).fetchone()
                is None
            ):
                run = 0  # no event at all: the condition never ran (it failed to start, say)
        return planned, run

    def complete(
        self, participant_id: str, note: str = "", by: str = "app", flags: tuple[str, ...] = ()
    ) -> Step:
        """Mark the active step done (a ``tlx`` step completes via :meth:`submit_tlx`).

        A ``condition`` whose events show it ran fewer fleet steps than planned becomes
        ``ended_early`` (not ``completed``), with ``steps_planned``, ``steps_run``, ``ended_by``
        (``by``) and ``note`` as its reason — one without any event ran 0; a condition that ran
        them all, or whose events do not say, is ``completed``. Either way the session can go on with :meth:`next`."""
        p = self.participant(participant_id)
        wall, mono = self._now()
        with self.store.transaction("completing a step") as conn:
            r = self._require_active(conn, p)
            if r["kind"] == StepKind.TLX:
                required = self._required_ratings(conn, p, json.loads(r["params"]))
                if required:
                    raise ProtocolError(
                        f"the NASA-TLX step needs answers for {', '.join(required)}: use submit_tlx()"
                    )
            planned = ran = None
            status = "completed"
            if r["kind"] == StepKind.CONDITION:
                planned, ran = self._steps_of_run(conn, r)
                if planned is not None and ran is not None and ran < planned:
                    status = "ended_early"
            new_flags = _add_flags(r["flags"], *flags, *(("ended_early",) if status == "ended_early" else ()))
            conn.execute(
                "UPDATE condition_run SET status = ?, ended_wall = ?, ended_mono = ?, "
                "reason = ?, flags = ?, steps_planned = ?, steps_run = ?, ended_by = ? "
                "WHERE id = ?",
                (status, wall, mono, note, new_flags, planned, ran, by, r["id"]),
            )
            r.update(
                status=status,
                ended_wall=wall,
                reason=note,
                flags=new_flags,
                steps_planned=planned,
                steps_run=ran,
                ended_by=by,
            )
        self._deactivate(p.row_id, r["id"])
        return self._step(r, p.participant_id)

    def abort(
        self, participant_id: str, reason: str = "", by: str | None = None, *, force: bool = False
    ) -> Step:
        """Abort the active step, or (none active) mark the next step aborted without running
        it (flag ``not_run``). Either way the session can go on with :meth:`next`. An active
        step that another live process runs (the ``serve`` of that participant) is refused, as is
        one started on another machine, unless ``force`` (that program is closed): that program is
        what ends it."""
        return self._abort(participant_id, reason, (), by, force=force)

    def _abort(
        self,
        participant_id: str,
        reason: str,
        more_flags: tuple[str, ...],
        by: str | None = None,
        *,
        force: bool = False,
    ) -> Step:
        p = self.participant(participant_id)
        wall, mono = self._now()
        with self.store.transaction("aborting a step") as conn:
            rows = self._latest_rows(conn, p.row_id)
            r = next((x for x in rows if x["status"] == "active"), None)
            extra: tuple[str, ...] = ("aborted",)
            if r is None:
                r = next((x for x in rows if x["status"] == "pending"), None)
                extra = ("aborted", "not_run")
            if r is None:
                raise ProtocolError(f"participant {participant_id!r}'s session is finished: nothing to abort")
            if r["status"] == "active":
                self._check_owner(r, force, participant_id)
            flags = _add_flags(r["flags"], *extra, *more_flags)
            planned = ran = None
            if r["kind"] == StepKind.CONDITION and r["status"] == "active":
                planned, ran = self._steps_of_run(conn, r)
            conn.execute(
                "UPDATE condition_run SET status = 'aborted', flags = ?, reason = ?, "
                "ended_wall = ?, ended_mono = ?, steps_planned = ?, steps_run = ?, ended_by = ? "
                "WHERE id = ?",
                (flags, reason, wall, mono, planned, ran, by, r["id"]),
            )
            r.update(
                status="aborted",
                flags=flags,
                reason=reason,
                ended_wall=wall,
                steps_planned=planned,
                steps_run=ran,
                ended_by=by,
            )
        self._deactivate(p.row_id, r["id"])
        return self._step(r, p.participant_id)

    def withdraw(self, participant_id: str, reason: str = "withdrawn", *, force: bool = False) -> int:
        """Abort the active step and every remaining one (flag ``withdrawn``); return how many.
        Refused, changing nothing, while another live process runs the active step (see
        :meth:`abort`)."""
        n = 0
        while True:
            steps = self.steps(participant_id)
            if not any(s.status in ("active", "pending") for s in steps):
                return n
            self._abort(participant_id, reason, ("withdrawn",), force=force)
            n += 1

    def resume(
        self, participant_id: str, *, continue_condition: bool = False, force: bool = False
    ) -> Step | None:
        """Pick up a session whose program stopped (crash, power loss, closed browser tab).

        * An interrupted ``condition`` step is **restarted**: its attempt keeps its events and
          becomes ``interrupted`` (flag ``interrupted``), and a new attempt (``attempt + 1``,
          flag ``restarted``) starts from scratch. The fleet's state (policies, simulations,
          the queue) is not in the database, so a condition cannot be continued faithfully by
          default. ``continue_condition=True`` keeps the same attempt instead (flags
          ``interrupted,continued``), for a driver that can restore the fleet itself (it can
          read the events recorded so far).
        * Practice and TLX steps are **continued**: the same attempt stays active, flagged
          ``interrupted,continued`` (TLX answers are stored atomically with the step's
          completion, so none are half-stored).

        Refused while the process that started the step still runs (same host), or if it ran
        on another host, unless ``force``. Returns the active step, or None when no step was
        active (then call :meth:`next`)."""
        p = self.participant(participant_id)
        wall, mono = self._now()
        with self.store.transaction("resuming") as conn:
            rows = self._latest_rows(conn, p.row_id)
            r = next((x for x in rows if x["status"] == "active"), None)
            if r is None:
                return None
            self._check_owner(r, force, participant_id)
            if r["kind"] == StepKind.CONDITION and not continue_condition:
                last = conn.execute(
                    "SELECT t_wall, t_mono FROM events WHERE condition_run = ? ORDER BY id DESC LIMIT 1",
                    (r["id"],),
                ).fetchone()
                end_wall, end_mono = last if last else (r["started_wall"], r["started_mono"])
                conn.execute(
                    "UPDATE condition_run SET status = 'interrupted', flags = ?, ended_wall = ?, "
                    "ended_mono = ?, reason = ? WHERE id = ?",
                    (
                        _add_flags(r["flags"], "interrupted"),
                        end_wall,
                        end_mono,
                        "interrupted (its process stopped); restarted",
                        r["id"],
                    ),
                )
                flags = _add_flags("", "restarted")
                cur = conn.execute(
                    "INSERT INTO condition_run (participant, step_index, attempt, kind, "
                    "condition, position, algorithm, gating, params, status, flags, owner, "
                    "started_wall, started_mono) VALUES (?,?,?,?,?,?,?,?,?, 'active', ?,?,?,?)",
                    (
                        p.row_id,
                        r["step_index"],
                        r["attempt"] + 1,
                        r["kind"],
                        r["condition"],
                        r["position"],
                        r["algorithm"],
                        r["gating"],
                        r["params"],
                        flags,
                        self.owner,
                        wall,
                        mono,
                    ),
                )
                new = dict(
                    r,
                    id=cur.lastrowid,
                    attempt=r["attempt"] + 1,
                    status="active",
                    flags=flags,
                    owner=self.owner,
                    started_wall=wall,
                    started_mono=mono,
                    ended_wall=None,
                    ended_mono=None,
                    reason="",
                )
                self.store.mark_run_closed(r["id"])
                r = new
            else:
                flags = _add_flags(r["flags"], "interrupted", "continued")
                conn.execute(
                    "UPDATE condition_run SET flags = ?, owner = ? WHERE id = ?", (flags, self.owner, r["id"])
                )
                r.update(flags=flags, owner=self.owner)
        self._activate(p.row_id, r["id"])
        return self._step(r, p.participant_id)

    # -- TLX --------------------------------------------------------------------------------
    def _condition_run(self, conn: Any, pk: int, name: str) -> dict[str, Any] | None:
        cur = conn.execute(
            "SELECT * FROM condition_run WHERE participant = ? AND kind = 'condition' AND "
            "condition = ? ORDER BY attempt DESC LIMIT 1",
            (pk, name),
        )
        row = cur.fetchone()
        if row is None:
            return None
        return dict(zip([d[0] for d in cur.description], row))

    def _required_ratings(self, conn: Any, p: Participant, params: dict[str, Any]) -> list[str]:
        """Conditions the TLX step must rate: those whose (latest) run completed, and with
        ``[tlx] ask_incomplete`` also those that ran but did not complete (any other status:
        aborted, ended early, interrupted). For the session's pairwise step: the parts it
        weights that have ratings (no ratings, nothing to weigh)."""
        if "weights_for" in params:
            rated = {
                r[0]
                for r in conn.execute(
                    "SELECT DISTINCT condition FROM tlx WHERE participant = ? AND mode = ?",
                    (p.row_id, params["mode"]),
                )
            }
            return [n for n in params["weights_for"] if n in rated]
        out = []
        for name in params.get("rates", []):
            r = self._condition_run(conn, p.row_id, name)
            if r is None:
                continue
            if r["status"] == "completed" or (
                self.config.tlx.ask_incomplete
                and r["status"] not in ("pending",)
                and "not_run" not in _flags(r["flags"])
            ):
                out.append(name)
        return out

    def tlx_questionnaire(self, participant_id: str) -> tlxmod.Questionnaire | None:
        """The active TLX step as the participant is asked it: the parts (named by their place
        in the order with a neutral reminder, never the condition's name), the scales, the
        comparisons in this participant's order. None when the step asks nothing (every part
        it rates did not complete and ``ask_incomplete`` is off): complete it without answers."""
        p = self.participant(participant_id)
        with self.store.reading("reading the questionnaire") as conn:
            r = self._require_active(conn, p)
            if r["kind"] != StepKind.TLX:
                raise ProtocolError(
                    f"the active step of {participant_id!r} is {r['kind']}, not a NASA-TLX step"
                )
            params = json.loads(r["params"])
            asked = self._required_ratings(conn, p, params)
            runs: dict[str, dict[str, Any]] = {}
            for n in asked:
                run = self._condition_run(conn, p.row_id, n)
                if run is None:  # pragma: no cover - asked parts are conditions that ran
                    raise ProtocolError(f"{participant_id!r}: no run of condition {n!r} to ask about")
                runs[n] = run
        if not asked:
            return None
        pairs = params.get("pairs") or (
            tlxmod.pair_order(
                self.config.seed,
                participant_id,
                "session" if "weights_for" in params else f"part{r['position']}",
            )
            if params.get("pairwise")
            else None
        )
        if "weights_for" in params:
            return tlxmod.Questionnaire(params["mode"], [], pairs=pairs, weights_step=True)
        parts = []
        for name in sorted(asked, key=lambda n: runs[n]["position"] or 0):
            run = runs[name]
            parts.append(
                tlxmod.Part(
                    name,
                    f"Part {run['position']} of {len(self.config.conditions)}",
                    _part_reminder(run),
                    run["status"] == "completed",
                )
            )
        return tlxmod.Questionnaire(params["mode"], parts, pairs=pairs if params.get("pairwise") else None)

    def submit_tlx(
        self,
        participant_id: str,
        ratings: Mapping[str, Mapping[str, int]],
        pairwise: Mapping[str, Mapping[Any, str]] | None = None,
    ) -> Step:
        """Store the active TLX step's answers and complete it (one transaction).

        ``ratings``: condition name -> {scale: value}. Every part the step asks about (see
        :meth:`tlx_questionnaire`) must be answered, and no other. ``pairwise`` (when the step
        asks the comparisons, ``pairwise_when = "each_part"``): condition name -> the 15
        pairwise choices (see ``study.tlx``). The session's pairwise step
        (``pairwise_when = "session"``, params ``weights_for``) takes ``ratings = {}`` and
        ``pairwise`` = the 15 choices; it stores them once (``tlx_pairwise.condition`` = '')
        and sets the weight of every rated part's rows."""
        p = self.participant(participant_id)
        wall, mono = self._now()
        if not isinstance(ratings, Mapping):
            raise TLXError("TLX ratings must map condition name -> {scale: value}")
        with self.store.transaction("storing TLX answers") as conn:
            r = self._require_active(conn, p)
            if r["kind"] != StepKind.TLX:
                raise ProtocolError(
                    f"the active step of {participant_id!r} is {r['kind']}, not a NASA-TLX step"
                )
            params = json.loads(r["params"])
            mode, rates, want_pairs = params["mode"], params["rates"], params.get("pairwise")
            if "weights_for" in params:
                self._store_session_weights(conn, p, r, params, ratings, pairwise, wall, mono)
                rates = []  # nothing else to store
            unknown = [c for c in ratings if c not in rates]
            if unknown:
                raise TLXError(f"this TLX step rates {', '.join(rates)}; not {', '.join(map(str, unknown))}")
            required = [] if "weights_for" in params else self._required_ratings(conn, p, params)
            missing = [c for c in required if c not in ratings]
            if missing:
                raise TLXError(f"TLX answers missing for {', '.join(missing)}")
            not_asked = [c for c in ratings if c not in required]
            if not_asked:
                raise TLXError(
                    f"{', '.join(map(str, not_asked))} did not complete: this study does "
                    "not ask about it (set [tlx] ask_incomplete = true to ask)"
                )
            clean: dict[str, dict[str, int]] = {}
            weights: dict[str, dict[str, int] | None] = {}
            for name in rates:
                if name not in ratings:
                    continue
                clean[name] = tlxmod.validate_ratings(mode, ratings[name], where=name)
                weights[name] = None
                if want_pairs:
                    if pairwise is None or name not in pairwise:
                        raise TLXError(f"{name}: the 15 pairwise comparisons are required")
                    weights[name] = tlxmod.weights_from_pairwise(pairwise[name])
                elif pairwise:
                    raise TLXError("this study's TLX has no pairwise comparisons")
            for name, vals in clean.items():
                crun = self._condition_run(conn, p.row_id, name)
                for scale, value in vals.items():
                    wn = weights[name]
                    w = wn[scale] if wn else None
                    conn.execute(
                        "INSERT INTO tlx (participant, condition, condition_run, tlx_run, mode, "
                        "scale, value, weight, t_wall) VALUES (?,?,?,?,?,?,?,?,?)",
                        (p.row_id, name, crun["id"] if crun else None, r["id"], mode, scale, value, w, wall),
                    )
                if weights[name]:
                    for pair, chosen in pairwise[name].items():  # type: ignore[index]  # set when weights[name]
                        a, b = sorted(tlxmod._pair_key(pair))
                        conn.execute(
                            "INSERT INTO tlx_pairwise (participant, condition, tlx_run, scale_a, "
                            "scale_b, chosen, t_wall) VALUES (?,?,?,?,?,?,?)",
                            (p.row_id, name, r["id"], a, b, chosen, wall),
                        )
            conn.execute(
                "UPDATE condition_run SET status = 'completed', ended_wall = ?, ended_mono = ? WHERE id = ?",
                (wall, mono, r["id"]),
            )
            r.update(status="completed", ended_wall=wall)
        self._deactivate(p.row_id, r["id"])
        return self._step(r, p.participant_id)

    def _store_session_weights(
        self,
        conn: Any,
        p: Participant,
        r: dict[str, Any],
        params: dict[str, Any],
        ratings: Any,
        pairwise: Any,
        wall: float,
        mono: float,
    ) -> None:
        if ratings:
            raise TLXError("the pairwise step takes no ratings (ratings = {})")
        if not self._required_ratings(conn, p, params):
            raise TLXError("no part has ratings to weigh: complete this step without answers")
        if not isinstance(pairwise, Mapping) or not pairwise:
            raise TLXError("the 15 pairwise comparisons are required")
        weights = tlxmod.weights_from_pairwise(pairwise)
        for pair, chosen in pairwise.items():
            a, b = sorted(tlxmod._pair_key(pair))
            conn.execute(
                "INSERT INTO tlx_pairwise (participant, condition, tlx_run, scale_a, scale_b, "
                "chosen, t_wall) VALUES (?,?,?,?,?,?,?)",
                (p.row_id, "", r["id"], a, b, chosen, wall),
            )
        for scale, w in weights.items():
            conn.execute(
                "UPDATE tlx SET weight = ? WHERE participant = ? AND mode = ? AND scale = ?",
                (w, p.row_id, params["mode"], scale),
            )
        conn.execute(
            "UPDATE condition_run SET status = 'completed', ended_wall = ?, ended_mono = ? WHERE id = ?",
            (wall, mono, r["id"]),
        )
        r.update(status="completed", ended_wall=wall)

    def tlx_weights(self, participant_id: str) -> dict[str, dict[str, int]]:
        """condition -> the weights stored with its ratings (parts without weights left out)."""
        p = self.participant(participant_id)
        out: dict[str, dict[str, int]] = {}
        for row in self.store.query(
            "SELECT condition, scale, weight FROM tlx WHERE participant = ? "
            "AND weight IS NOT NULL ORDER BY id",
            [p.row_id],
        ):
            out.setdefault(row["condition"], {})[row["scale"]] = row["weight"]
        return out

    def tlx_answers(self, participant_id: str) -> dict[str, dict[str, int]]:
        p = self.participant(participant_id)
        out: dict[str, dict[str, int]] = {}
        for row in self.store.query(
            "SELECT condition, scale, value FROM tlx WHERE participant = ? ORDER BY id", [p.row_id]
        ):
            out.setdefault(row["condition"], {})[row["scale"]] = row["value"]
        return out

    # -- progress ---------------------------------------------------------------------------
    def progress(self, participant_id: str) -> Progress:
        p = self.participant(participant_id)
        steps = tuple(self.steps(participant_id))
        done = sum(s.status in FINISHED for s in steps)
        current = next((s for s in steps if s.status == "active"), None)
        if all(s.status == "pending" for s in steps):
            state = "not_started"
        elif any(s.status in ("pending", "active") for s in steps):
            state = "in_progress"
        else:
            state = "finished"
        stale = bool(
            current
            and _owner_alive(current.owner, self.owner) is False
            and self._active.get(p.row_id) != current.run_id
        )
        return Progress(p, state, done, len(steps), steps, current, stale)

    def study_progress(self) -> list[Progress]:
        return [self.progress(p.participant_id) for p in self.participants()]

    # -- events -----------------------------------------------------------------------------
    def sink(self, participant_id: str, run_id: int | None = None) -> RunSink:
        """An EventSink for this participant: records into whichever of their steps is active
        in this process at emit time (between steps: the participant, no run) — or, with
        ``run_id``, always into that attempt of theirs: a step's own activity (its fleet, its
        game) is pinned to its attempt, so an event its fleet emits after the step ended
        (a fleet that stopped late) is filed there, never in the step that came next."""
        pk = self.participant(participant_id).row_id
        if run_id is not None:
            own = self.store.query(
                "SELECT 1 FROM condition_run WHERE id = ? AND participant = ?", [run_id, pk]
            )
            if not own:
                raise ProtocolError(f"run {run_id} is not one of participant {participant_id!r}'s steps")
            pinned = int(run_id)
            return RunSink(self.store, lambda: (pk, pinned))

        def target() -> tuple[int, int | None]:
            run = self._active.get(pk)
            if run is None:
                # Between steps in this process. If a step is active in the file, another
                # Study object started it: recording "between steps" would misfile the event.
                rows = self.store.query(
                    "SELECT step_index FROM condition_run WHERE participant = ? AND status = 'active'", [pk]
                )
                if rows:
                    raise ProtocolError(
                        f"participant {participant_id!r}'s step {rows[0]['step_index'] + 1} is "
                        "active but was not started by this program: call resume() first; "
                        "the event was not recorded"
                    )
            return pk, run

        return RunSink(self.store, target)

    def emitter(self, participant_id: str | None = None, run_id: int | None = None) -> Emitter:
        """An Emitter stamped with this study's clock, into :meth:`sink` (or the store)."""
        target = self.sink(participant_id, run_id) if participant_id is not None else self.store
        return Emitter(target, self.clock)
