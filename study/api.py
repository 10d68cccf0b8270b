"""Plain entry points for the CLI (``thrifty-study study ...``, ``export``, ``report``).

Each returns what the CLI prints (or the written path) and raises only
:class:`~thrifty_core.errors.ThriftyError` subclasses for user errors.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from study.config import load_config
from study.errors import ProtocolError, StoreError
from study.export import export_study
from study.protocol import Study
from study.report import write_report
from thrifty_core.errors import ThriftyError
from thrifty_core.outpaths import check_output_file, created_parents

SQLITE_HEADER = b"SQLite format 3\x00"


def check_study_file(db_path: str | Path, flag: str = "--study") -> Path:
    """Refuse, touching nothing, unless ``db_path`` is an existing SQLite file (SQLite would
    turn an empty or foreign file into a database when opened read-write)."""
    p = Path(db_path)
    if not p.exists():
        raise StoreError(f"{flag} {p}: no study database there (create one first)")
    if not p.is_file():
        raise StoreError(f"{flag} {p}: is not a file (give the study's .db file)")
    try:
        with open(p, "rb") as f:
            head = f.read(len(SQLITE_HEADER))
    except OSError as e:
        raise StoreError(f"{flag} {p}: cannot read it ({e.strerror or e})") from None
    if head != SQLITE_HEADER:
        raise StoreError(f"{flag} {p}: not a thrifty-study database (not a SQLite file)")
    return p


def check_new_study_file(db_path: str | Path, flag: str = "--study") -> Path:
    """A path where a new study file can be created (absent; its folder writable or creatable)."""
    p = Path(db_path)
    if os.path.lexists(p):
        raise StoreError(f"{flag} {p}: a file already exists there; choose a new study file")
    return check_output_file(p, flag=flag)


def remove_new_study(path: str | Path, new_folders: Sequence[Path] = ()) -> bool:
    """Remove a study file that a failed command created, if no participant is in it (a study
    with data is always kept), and the folders made for it (deepest first, if empty)."""
    path = Path(path)
    try:
        with Study.open(path) as st:
            if st.participants():
                return False
    except ThriftyError:
        return False
    for p in (path, Path(f"{path}-wal"), Path(f"{path}-shm")):
        p.unlink(missing_ok=True)
    for d in new_folders:
        try:
            d.rmdir()
        except OSError:
            break
    return True


def create_study(db_path: str | Path, config_path: str | Path | None = None) -> str:
    """Create a new study file from a config (None: the paper's design); return a summary.
    Missing parent folders are created (and removed again if creation fails)."""
    check_new_study_file(db_path)
    config = load_config(config_path)
    with created_parents(db_path), Study.create(db_path, config) as study:
        names = ", ".join(f"{c.name} ({c.algorithm})" for c in study.config.conditions)
        return (
            f"created study {study.name!r} at {db_path}: {len(study.config.conditions)} "
            f"conditions ({names}), ordering {study.config.ordering}, "
            f"TLX {study.config.tlx.mode}"
        )


def add_participant(db_path: str | Path, participant_id: str | None = None, note: str = "") -> str:
    """Add a participant (random ID when None); return the ID."""
    check_study_file(db_path)
    with Study.open(db_path) as study:
        return study.add_participant(participant_id, note=note)


def show_progress(db_path: str | Path, participant_id: str | None = None) -> str:
    """The progress of one participant, or of the whole study, as text."""
    check_study_file(db_path)
    with Study.open(db_path) as study:
        if participant_id is not None:
            return study.progress(participant_id).format()
        parts = study.study_progress()
        head = (
            f"study {study.name!r}: {len(parts)} participant(s), "
            f"{sum(p.state == 'finished' for p in parts)} finished "
            f"(target {study.config.target_participants})"
        )
        return "\n".join([head] + [p.format() for p in parts])


def abort_step(db_path: str | Path, participant_id: str, reason: str, force: bool = False) -> str:
    """Abort a participant's active step (or mark the next one not run); refused while another
    live process runs that step (unless ``force``, for a step started on another machine)."""
    if not isinstance(reason, str) or not reason.strip():
        raise ProtocolError("--reason must say why the step is aborted (it is stored with it)")
    check_study_file(db_path)
    with Study.open(db_path) as study:
        step = study.abort(participant_id, reason.strip(), force=force)
        return f"aborted step {step.index + 1} ({step.title}) of {participant_id}"


def export(
    db_path: str | Path, out_dir: str | Path, overwrite: bool = False, participants: Sequence[str] = ()
) -> Path:
    """Export into ``out_dir`` (see :mod:`study.outdir` for what ``overwrite`` may replace);
    ``participants``: only these (an unknown one is refused before anything is written)."""
    from study.analysis_export import check_participants
    from study.outdir import check_output_folder

    check_study_file(db_path)
    check_output_folder(out_dir, overwrite=overwrite, kind="export", protect=[db_path])
    if participants:
        with Study.open(db_path, readonly=True) as study:
            check_participants(study, participants)
    return export_study(db_path, out_dir, overwrite=overwrite, only_participants=list(participants) or None)


def report(
    db_path: str | Path, out_dir: str | Path, overwrite: bool = False, include_ended_early: bool = False
) -> Path:
    """Write the report into ``out_dir`` (same rules as :func:`export`)."""
    from study.outdir import check_output_folder

    check_study_file(db_path)
    check_output_folder(out_dir, overwrite=overwrite, kind="report", protect=[db_path])
    return write_report(db_path, out_dir, overwrite=overwrite, include_ended_early=include_ended_early)
