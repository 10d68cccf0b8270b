"""Plain entry points for the CLI (``thrifty-study study ...``, ``export``, ``report``).

Each returns what the CLI prints (or the written path) and raises only
:class:`~thrifty_core.errors.ThriftyError` subclasses for user errors.
"""

from __future__ import annotations

from pathlib import Path

from study.config import load_config
from study.export import export_study
from study.protocol import Study
from study.report import write_report


def create_study(db_path: str | Path, config_path: str | Path | None = None) -> str:
    """Create a new study file from a config (None: the paper's design); return a summary."""
    config = load_config(config_path)
    with Study.create(db_path, config) as study:
        names = ", ".join(f"{c.name} ({c.algorithm})" for c in study.config.conditions)
        return (f"created study {study.name!r} at {db_path}: {len(study.config.conditions)} "
                f"conditions ({names}), ordering {study.config.ordering}, "
                f"TLX {study.config.tlx.mode}")


def add_participant(db_path: str | Path, participant_id: str | None = None,
                    note: str = "") -> str:
    """Add a participant (random ID when None); return the ID."""
    with Study.open(db_path) as study:
        return study.add_participant(participant_id, note=note)


def show_progress(db_path: str | Path, participant_id: str | None = None) -> str:
    """The progress of one participant, or of the whole study, as text."""
    with Study.open(db_path) as study:
        if participant_id is not None:
            return study.progress(participant_id).format()
        parts = study.study_progress()
        head = (f"study {study.name!r}: {len(parts)} participant(s), "
                f"{sum(p.state == 'finished' for p in parts)} finished "
                f"(target {study.config.target_participants})")
        return "\n".join([head] + [p.format() for p in parts])


def abort_step(db_path: str | Path, participant_id: str, reason: str) -> str:
    """Abort a participant's active step (or mark the next one not run)."""
    with Study.open(db_path) as study:
        step = study.abort(participant_id, reason)
        return f"aborted step {step.index + 1} ({step.title}) of {participant_id}"


def export(db_path: str | Path, out_dir: str | Path, overwrite: bool = False) -> Path:
    return export_study(db_path, out_dir, overwrite=overwrite)


def report(db_path: str | Path, out_dir: str | Path, overwrite: bool = False) -> Path:
    return write_report(db_path, out_dir, overwrite=overwrite)
