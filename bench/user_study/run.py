"""The simulated user study (docs/RESULTS.md "User study, simulated"): one design at one pace,
N simulated participants on the virtual clock, then export + report; the summaries (and the
run's real and CPU seconds) go to bench/results/user_study_sim/<name>/.

    nice -n 19 .venv/bin/python bench/user_study/run.py --name paper-pace \
        --config bench/user_study/paper_pace.toml --participants 10
    nice -n 19 .venv/bin/python bench/user_study/run.py --name real-time \
        --config study/default_study.toml --participants 10

is the replication (base policies prepared at the study's settings, cached in ./cache; 350
fleet steps per condition). On a machine that cannot give it ~2 CPU-hours at once it runs in
parts that can be spread over working sessions:

    nice -n 19 .venv/bin/python bench/user_study/run.py --name real-time \
        --config study/default_study.toml --first-participant 0 --participants 2
    # ... later, anywhere: --first-participant 2 --participants 2, and so on to 10

simulates participants K..K+N-1 of the one study (their Latin-square rows and person draws are
those of indices K..; the K before are placeholders left out of every file), writes
``<name>/pKK-LL/`` (a finished part is not run again) and ``bench/user_study/table7.py`` merges
the parts into Table 7, refusing parts of different designs or base policies. ``--steps K`` shortens each condition and ``--prepare tiny`` uses
test-size base policies (2 demos, 60 training steps): a pilot only, whose numbers say nothing
about the algorithms.

Bad input (a count or index out of range, a --name that is not a plain folder name, a --config
that is missing, a folder or not a valid study design) gets one line on stderr and exit 2 before
anything is created; a whole run (no --first-participant) refuses a folder that already holds
parts, and a part refuses a folder that holds a whole run, so neither replaces the other.
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
NAME_RE = re.compile(r"(?!\.\.?$)[A-Za-z0-9._-]{1,100}")
KEEP = ("conditions.csv", "participants.csv", "steps.csv", "study_config.json")


def cpu_seconds() -> float:
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def keep_rows(src: Path, dst: Path, participants: set[str]) -> None:
    import csv

    with src.open(newline="") as f:
        r = csv.DictReader(f)
        rows = [row for row in r if row.get("participant_id") in participants]
        fields = r.fieldnames or []
    with dst.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def fingerprint(folder: Path) -> str:
    """sha256 over the prepared base policies' files (names and bytes): parts of one study must
    have been simulated with the same ones."""
    import hashlib

    h = hashlib.sha256()
    for p in sorted(Path(folder).rglob("*")):
        if p.is_file() and "agents" in p.relative_to(folder).parts:
            h.update(str(p.relative_to(folder)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


class OneLineParser(argparse.ArgumentParser):
    """Bad input: one line on stderr, exit 2, nothing created."""

    def error(self, message: str):  # type: ignore[override]  # argparse's returns NoReturn
        self.exit(2, f"run.py: error: {message}\n")


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--name", required=True)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--participants", type=int, default=10)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--prepare", choices=("full", "tiny"), default="full")
    ap.add_argument("--no-practice", action="store_true", help="pilot: leave out the practice steps")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "user_study_sim")
    ap.add_argument(
        "--first-participant",
        type=int,
        default=None,
        help="run a part: participants K..K+N-1 of the study, into <name>/pKK-LL/",
    )
    a = ap.parse_args(argv)
    first = a.first_participant
    if first is not None and not 0 <= first <= 999:
        ap.error(f"--first-participant must be 0..999, got {first}")
    if not 1 <= a.participants <= 1000:
        ap.error(f"--participants must be 1..1000, got {a.participants}")
    if a.steps is not None and not 1 <= a.steps <= 100_000:
        ap.error(f"--steps must be 1..100000, got {a.steps}")
    if not NAME_RE.fullmatch(a.name):
        ap.error(
            f"--name must be a folder name of letters, digits, '.', '_' or '-' (not '.' or '..'), got {a.name!r}"
        )
    sys.path.insert(0, str(ROOT))
    from study.config import load_config
    from thrifty_core.errors import ThriftyError
    from thrifty_core.outpaths import check_input_file

    try:  # the design is read (and checked) before anything is created
        design = load_config(check_input_file(a.config, f"--config {a.config}"))
    except (ThriftyError, OSError) as exc:
        ap.error(str(exc))
    dest = a.out / a.name
    for path in (a.out, dest):
        if path.exists() and not path.is_dir():
            ap.error(f"{path} exists and is not a folder")
    if first is None:
        if (dest / "run.json").exists():
            print(f"{dest} is finished (its run.json exists): nothing to do")
            return 0
        if dest.exists() and any(dest.iterdir()):  # e.g. the parts of a study run in parts
            ap.error(f"{dest} exists and is not a finished run (parts of a study?): use another --name")
    else:
        if (dest / "run.json").exists():
            ap.error(f"{dest} holds a whole run (its run.json): a part needs another --name")
        dest = dest / f"p{first:02d}-{first + a.participants - 1:02d}"
        if (dest / "run.json").exists():
            print(f"{dest} is finished (its run.json exists): nothing to do")
            return 0
    from app.prepare import PrepareConfig
    from app.simulate import simulate_study
    from study.export import export_study
    from study.protocol import SIMULATED_NOTE, Study
    from study.report import write_report

    prep = (
        PrepareConfig()
        if a.prepare == "full"
        else PrepareConfig(demos=2, q_rollouts=1, policy_steps=60, q_steps=60)
    )
    cache = a.cache
    if cache is None and a.prepare == "tiny":
        cache = Path(tempfile.gettempdir()) / "thrifty-test-cache"
    work = Path(tempfile.mkdtemp(prefix=f"user-study-{a.name}-"))
    db = work / "study.db"
    config = design  # read and checked above
    if a.no_practice:  # the same design without the practice steps (they are not in Table 7)
        from study.config import config_from_dict

        raw = design.to_dict()
        raw["practice"].update(
            concentration=False, operator_demo=False, robot_gated_episode=False, human_gated_exploration=False
        )
        config = config_from_dict(raw, source=f"{a.config} without practice")
    Study.create(db, config).close()
    if first:  # the indices before this part: placeholders, never simulated, left out below
        with Study.open(db) as st:
            for _ in range(first):
                # marked as simulate's own: a study file never mixes simulated and real people
                st.add_participant(note=f"{SIMULATED_NOTE}: placeholder, simulated in another part")
    t0, c0 = time.monotonic(), cpu_seconds()
    res = simulate_study(
        db,
        a.participants,
        steps=a.steps,
        clock="virtual",
        cache=cache,
        prepare_config=prep,
        log=lambda m: print(f"{time.monotonic() - t0:8.1f}s {m}", flush=True),
    )
    seconds, cpu = time.monotonic() - t0, cpu_seconds() - c0
    export = export_study(db, work / "export")
    tmp = dest.with_name(dest.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    ours = set(res.participants)
    for f in KEEP:
        if first is None or not f.endswith(".csv"):
            shutil.copy2(export / f, tmp / f)
        else:  # this part's participants only
            keep_rows(export / f, tmp / f, ours)
    if first is None:
        report = write_report(db, work / "report")
        for f in ("report.md", "summary.csv"):
            if (report / f).exists():
                shutil.copy2(report / f, tmp / f)
    import csv

    rows = list(csv.DictReader((tmp / "conditions.csv").open()))
    steps = sum(int(r["fleet_steps"] or 0) for r in rows)
    info = {
        "name": a.name,
        "config": str(a.config),
        "participants": a.participants,
        "steps_override": a.steps,
        "prepare": a.prepare,
        "practice": not a.no_practice,
        "clock": "virtual",
        "real_seconds": round(seconds, 1),
        "cpu_seconds": round(cpu, 1),
        "virtual_seconds": round(res.virtual_seconds or 0.0, 1),
        "condition_fleet_steps": steps,
        "cpu_seconds_per_condition_fleet_step": round(cpu / steps, 3) if steps else None,
        "first_participant": first,
        "participant_indices": sorted({int(r["participant_index"]) for r in rows}),
        "base_policies_sha256": fingerprint(res.prepared_folder) if res.prepared_folder else None,
        "person_errors": res.person_errors[:5],
        "people": {pid: p.as_dict() for pid, p in (res.params or {}).items()},
        "study_file": str(db),
    }
    (tmp / "run.json").write_text(json.dumps(info, indent=1) + "\n")
    if dest.exists():
        shutil.rmtree(dest)
    tmp.replace(dest)  # a part is there whole (run.json included) or not at all
    print(json.dumps({k: v for k, v in info.items() if k != "people"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
