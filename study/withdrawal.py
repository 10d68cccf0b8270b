"""A participant's withdrawal from the study (``thrifty-study study withdraw``).

Withdrawing (:func:`withdraw`) aborts the participant's active step and every remaining one
(``Study.withdraw``: status ``aborted``, flag ``withdrawn``, the reason stored with each) and
records one ``note`` event for the participant (no run) whose ``text`` is ``"participant
withdrew: R"``: the record that stays even when nothing was left to abort. Their
data stay in the study file; the report leaves a withdrawn participant out of every table,
figure and test, and the export marks them (``participants.csv``: ``withdrawn``,
``withdrawn_reason``; ``conditions.csv``: ``withdrawn``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from study.errors import ProtocolError
from study.protocol import Study
from thrifty_core.events import Note

NOTE_PREFIX = "participant withdrew: "


@dataclass(frozen=True)
class Withdrawal:
    participant_id: str
    reason: str
    t_wall: float | None  # when the note was recorded (None: known only from step flags)


def withdrawn_participants(study: Study) -> dict[str, Withdrawal]:
    """participant_id -> their withdrawal: a ``withdrawn`` note, else a step flagged ``withdrawn``."""
    out: dict[str, Withdrawal] = {}
    for r in study.store.query(
        "SELECT p.participant_id AS pid, e.data AS data, e.t_wall AS t_wall FROM events e "
        "JOIN participant p ON p.id = e.participant WHERE e.type = 'note' ORDER BY e.id"
    ):
        try:
            data = json.loads(r["data"])
        except ValueError:
            continue
        text = data.get("text") if isinstance(data, dict) else None
        if isinstance(text, str) and text.startswith(NOTE_PREFIX) and r["pid"] not in out:
            out[r["pid"]] = Withdrawal(r["pid"], text[len(NOTE_PREFIX) :], r["t_wall"])
    for r in study.store.query(
        "SELECT p.participant_id AS pid, r.reason AS reason, r.flags AS flags FROM condition_run r "
        "JOIN participant p ON p.id = r.participant ORDER BY r.id"
    ):
        if "withdrawn" in str(r["flags"]).split(",") and r["pid"] not in out:
            out[r["pid"]] = Withdrawal(r["pid"], str(r["reason"]), None)
    return out


def withdraw(db_path: str | Path, participant_id: str, reason: str, force: bool = False) -> str:
    """Withdraw a participant (see the module docstring); return what the CLI prints."""
    from study.api import check_study_file

    if not isinstance(reason, str) or not reason.strip():
        raise ProtocolError("--reason must say why the participant withdrew (it is stored)")
    reason = " ".join(reason.split())
    check_study_file(db_path)
    with Study.open(db_path) as study:
        pid = study.participant(participant_id).participant_id  # unknown: ProtocolError
        if pid in withdrawn_participants(study):
            raise ProtocolError(f"participant {pid!r} has already withdrawn")
        n = study.withdraw(pid, reason, force=force)
        study.emitter(pid)(Note(text=NOTE_PREFIX + reason))
        steps = f"{n} remaining step(s) aborted" if n else "no step was left to abort"
        return f"withdrew {pid} ({steps}); their data stay in the study file, the report leaves them out"
