"""Merge the parts of a simulated user study (``bench/user_study/run.py --first-participant``)
into appendix Table 7 and the other per-condition figures (docs/RESULTS.md "User study,
simulated").

    .venv/bin/python bench/user_study/table7.py bench/results/user_study_sim/real-time

reads every ``pKK-LL/`` part under the folder (or the folder itself, a whole run without
``--first-participant``) and refuses (one line, exit 2) parts that do not
belong to one study: a different design (``study_config.json``), other base policies (their
sha256), other run settings, or a participant index simulated twice. Only completed
conditions count; any other is listed. Below the tables, the within-subject tests of the
report (study/stats.py: Friedman with Kendall's W, pairwise Wilcoxon with Holm's correction) on
human time, context switches, robot successes and pairs found, over the participants with a
completed condition of every algorithm. Prints it all (Markdown) and writes ``table7.md``,
``conditions_all.csv`` and ``stats.csv`` (the report's columns) beside the parts.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from study.stats import STATS_COLUMNS, measure_stats, report_lines, stats_rows  # noqa: E402  (after the sys.path line: a script)

PAPER = {  # appendix Table 7: human / total wall clock (s), mean ± sd over 10 participants
    "SafeDAgger": ((448.0, 48.1), (613.0, 33.1)),
    "LazyDAgger": ((415.3, 90.3), (609.6, 49.5)),
    "HG-DAgger": ((532.6, 105.2), (792.8, 68.7)),
    "ThriftyDAgger": ((365.4, 88.1), (625.5, 52.3)),
}
SAME = ("config", "steps_override", "prepare", "practice", "clock", "base_policies_sha256")
FIGURES = (
    ("help_requests", "help requests"),
    ("interventions", "interventions"),
    ("context_switches", "context switches"),
    ("human_actions", "human actions"),
    ("queue_wait_mean_s", "mean queue wait (s)"),
    ("robot_successes", "robot successes"),
    ("pairs_found", "pairs found"),
)
TESTED = (  # the measures tested within subjects (column, label)
    ("human_teleop_s", "Human time (s)"),
    ("context_switches", "Context switches"),
    ("robot_successes", "Robot successes"),
    ("pairs_found", "Pairs found"),
)


class MergeError(Exception):
    pass


def load_parts(folder: Path) -> tuple[list[dict], list[dict], dict]:
    parts = sorted(
        p
        for p in folder.glob("p*-*")
        if p.is_dir() and not p.name.endswith(".tmp") and (p / "run.json").exists()
    )
    if not parts and (folder / "run.json").exists():  # a whole run (no --first-participant)
        parts = [folder]
    if not parts:
        raise MergeError(f"no finished part (pKK-LL/run.json) under {folder}")
    first = json.loads((parts[0] / "run.json").read_text())
    design = (parts[0] / "study_config.json").read_text()
    seen: dict[int, str] = {}
    rows: list[dict] = []
    infos = []
    for p in parts:
        info = json.loads((p / "run.json").read_text())
        for k in SAME:
            if info.get(k) != first.get(k):
                raise MergeError(f"{p.name}: {k} is {info.get(k)!r}, {parts[0].name} has {first.get(k)!r}")
        if (p / "study_config.json").read_text() != design:
            raise MergeError(f"{p.name}: its study_config.json differs from {parts[0].name}'s")
        for i in info.get("participant_indices", []):
            if i in seen:
                raise MergeError(f"participant index {i} is in both {seen[i]} and {p.name}")
            seen[i] = p.name
        with (p / "conditions.csv").open(newline="") as f:
            rows.extend(dict(r, part=p.name) for r in csv.DictReader(f))
        infos.append(dict(info, part=p.name))
    return rows, infos, json.loads(design)


def mean_sd(values: list[float]) -> str:
    if not values:
        return "—"
    m = statistics.fmean(values)
    return f"{m:.1f} ± {statistics.stdev(values):.1f}" if len(values) > 1 else f"{m:.1f}"


def num(v: str) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def condition_names(rows: list[dict], design: dict) -> list[str]:
    return [c["name"] for c in design.get("conditions", [])] or sorted({r["condition"] for r in rows})


def completed(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r["status"] == "completed"]


def tables(rows: list[dict], infos: list[dict], design: dict, tests: list) -> str:
    done = completed(rows)
    other = [r for r in rows if r["status"] != "completed"]
    target = int(design.get("study", {}).get("target_participants") or 0)
    indices = sorted({int(r["participant_index"]) for r in rows})
    names = condition_names(rows, design)
    pace = design.get("study", {}).get("pace_s")
    out = [
        f"{len(indices)} simulated participants (indices {', '.join(map(str, indices))})"
        + (f" of the design's {target}" if target else "")
        + f"; pace {pace if pace is not None else 'real time'}"
        + f"; {len(infos)} part(s); CPU {sum(i.get('cpu_seconds', 0) for i in infos) / 3600:.2f} h.",
        "",
        "| Algorithm | paper: human / total wall clock (s) | simulated: human / total wall clock (s) | n |",
        "|---|---|---|---|",
    ]
    for name in names:
        rs = [r for r in done if r["condition"] == name]
        human = [x for r in rs if (x := num(r["human_teleop_s"])) is not None]
        total = [x for r in rs if (x := num(r["total_s"])) is not None]
        p = PAPER.get(name)
        paper = f"{p[0][0]} ± {p[0][1]} / {p[1][0]} ± {p[1][1]}" if p else "—"
        out.append(f"| {name} | {paper} | {mean_sd(human)} / {mean_sd(total)} | {len(rs)} |")
    out += [
        "",
        "| Algorithm | " + " | ".join(label for _, label in FIGURES) + " |",
        "|---" * (len(FIGURES) + 1) + "|",
    ]
    for name in names:
        rs = [r for r in done if r["condition"] == name]
        cells = []
        for col, _ in FIGURES:
            vals = [x for r in rs if (x := num(r.get(col, ""))) is not None]
            cells.append(mean_sd(vals))
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    out += ["", *report_lines(tests, max((m.n for m in tests), default=0))]
    if other:
        out += ["", "Not counted (not completed): " + ", ".join(
            f"{r['participant_id']} {r['condition']} ({r['status']})" for r in other
        )]  # fmt: skip
    return "\n".join(out) + "\n"


def within_subject_tests(done: list[dict], names: list[str]) -> list:
    """The report's within-subject tests over the completed conditions (participant_id ->
    condition -> value; a participant missing a condition is left out of that measure)."""
    results = []
    # pairs found only between conditions with a Concentration game (a human-gated one has
    # none: its cell is empty, not 0), as the report does
    with_game = [n for n in names if any(r["condition"] == n and r.get("gating") != "human" for r in done)]
    for col, label in TESTED:
        values: dict[str, dict[str, float]] = {}
        for r in done:
            x = num(r.get(col, ""))
            if x is not None:
                values.setdefault(r["participant_id"], {})[r["condition"]] = x
        results.append(measure_stats(col, label, values, with_game if col == "pairs_found" else names))
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path)
    a = ap.parse_args(argv)
    try:
        rows, infos, design = load_parts(a.folder)
    except (MergeError, OSError, ValueError, KeyError) as exc:
        print(f"table7: error: {exc}", file=sys.stderr)
        return 2
    tests = within_subject_tests(completed(rows), condition_names(rows, design))
    text = tables(rows, infos, design, tests)
    print(text, end="")
    (a.folder / "table7.md").write_text(text)
    fields = list(rows[0].keys())
    with (a.folder / "conditions_all.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    with (a.folder / "stats.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=STATS_COLUMNS)
        w.writeheader()
        w.writerows(stats_rows(tests))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
