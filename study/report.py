"""A Markdown report with PNG figures (matplotlib, Agg) from a study database.

``write_report(db_path, out_dir)`` writes ``report.md``, ``summary.csv`` and the figures
``wallclock.png`` (appendix Table 7 as bars), ``tlx.png`` (like Figure 4, right),
``scores.png`` (robot successes, pairs found) and ``interventions.png``. Statistics are over
participants whose condition run **completed** (latest attempt); the sd is the sample standard
deviation and is "n/a" with fewer than two participants. Runs that **ended early** (stopped
before their fleet steps) are listed in their own section and left out of Table 7, the figures
and the statistics unless ``include_ended_early=True`` (then they are marked). Each run's
real-time factor is shown; runs below 0.9x real time are flagged (their times are inflated).
The "Statistics (within-subject)" section and ``stats.csv`` hold the Friedman and pairwise
Wilcoxon tests of the counted runs (``study.stats``). "Operators" gives each operator's share
of each condition (``operators.csv``) and "Allocation policies" the counted runs grouped by
gating, allocation policy and number of operators. Withdrawn participants
(``study.withdrawal``) are left out of everything and listed under "Withdrawn".
"""

from __future__ import annotations

import csv
import datetime as _dt
from pathlib import Path
from typing import Any

from study.export import collect_condition_rows, tlx_rows
from study.metrics import SLOW_REALTIME_FACTOR, mean_sd
from study.outdir import atomic_folder
from study.protocol import Study
from study.stats import STATS_COLUMNS, measure_stats, report_lines, stats_rows
from study.tlx import SCALES
from study.withdrawal import withdrawn_participants

FIGURES = ("wallclock.png", "tlx.png", "scores.png", "interventions.png")
TESTED = ("human_teleop_s", "total_s", "robot_successes", "pairs_found", "interventions")
"""The measures the within-subject tests are run on (with the TLX scales; study/stats.py)."""
METRICS = (
    ("human_teleop_s", "Human wall clock time (s)"),
    ("total_s", "Total wall clock time (s)"),
    ("robot_successes", "Robot successes"),
    ("pairs_found", "Pairs found"),
    ("interventions", "Interventions"),
    ("help_requests", "Help requests"),
    ("context_switches", "Context switches"),
    ("human_actions", "Human actions"),
    ("robot_actions", "Robot actions"),
    ("queue_wait_mean_s", "Mean queue wait (s)"),
)


def fmt_mean_sd(values: list[float], digits: int = 1) -> str:
    m, sd = mean_sd(values)
    if m is None:
        return "n/a"
    sd_s = "n/a" if sd is None else f"{sd:.{digits}f}"
    return f"{m:.{digits}f} ± {sd_s}"


def _steps_cell(configured: int, done: list, name: str) -> str:
    """The fleet steps the completed runs actually had (a dry run may override the config's)."""
    ran = sorted({r.metrics.fleet_steps for r in done if r.condition == name})
    if not ran or ran == [configured]:
        return str(configured)
    return f"{', '.join(map(str, ran))} (config: {configured})"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _bars(ax: Any, labels: list[str], series: list[tuple[str, list[list[float]]]], ylabel: str) -> None:
    """Grouped bars: one group per label, one bar per series; error bars = sd."""
    import numpy as np

    n = max(1, len(series))
    width = 0.8 / n
    x = np.arange(len(labels))
    for i, (name, per_label) in enumerate(series):
        means, sds = [], []
        for vals in per_label:
            m, sd = mean_sd(vals)
            means.append(np.nan if m is None else m)  # no value: no bar (never a bar at 0)
            sds.append(0.0 if sd is None else sd)
        pos = x + (i - (n - 1) / 2) * width
        ax.bar(pos, means, width, yerr=sds, capsize=3, label=name)
        for px, m in zip(pos, means):
            if np.isnan(m):
                ax.text(px, 0, "n/a", ha="center", va="bottom", fontsize=8, color="0.4")
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=15, ha="right")
    ax.set_ylabel(ylabel)
    if len(series) > 1:
        ax.legend(fontsize=8)


def _rtf_cell(runs: list) -> str:
    """Real-time factors of the runs: min-max (or one value); "unpaced" / "n/a" without."""
    f = [r.metrics.realtime_factor for r in runs if r.metrics.realtime_factor is not None]
    if not f:
        return "unpaced" if any(r.metrics.pace == "unpaced" for r in runs) else "n/a"
    lo, hi = min(f), max(f)
    cell = f"{lo:.2f}x" if abs(hi - lo) < 0.005 else f"{lo:.2f}-{hi:.2f}x"
    return cell + (" ⚠️" if lo < SLOW_REALTIME_FACTOR else "")


OPERATOR_METRICS = (
    ("interventions", "Interventions"),
    ("human_actions", "Human actions"),
    ("human_seconds", "Human time (s)"),
    ("robots_served", "Robots served"),
)
POLICY_METRICS = (
    "robot_successes",
    "interventions",
    "human_actions",
    "human_teleop_s",
    "queue_wait_mean_s",
)


def _operator_lines(cfg: Any, done: list, vals: dict[str, dict[str, list[float]]]) -> list[str]:
    """The "Operators" table (each operator's share of each condition, mean ± sd over the
    counted runs) and the "Allocation policies" table (the counted runs by gating, policy and M)."""
    lines = ["## Operators", ""]
    lines.append(
        "Each operator is one participant seat; a control period belongs to the operator who "
        "began it (operators.csv; docs/DATA.md). With one operator these are the task scores above."
    )
    lines.append("")
    rows = []
    for c in cfg.conditions:
        per: dict[int, dict[str, list[float]]] = {
            k: {m: [] for m, _ in OPERATOR_METRICS} for k in range(c.operators)
        }
        for r in done:
            if r.condition != c.name or r.operator_metrics is None:
                continue
            for om in r.operator_metrics:
                d = om.as_dict()
                for m, _ in OPERATOR_METRICS:
                    per.setdefault(om.operator, {x: [] for x, _ in OPERATOR_METRICS})[m].append(float(d[m]))
        for k in sorted(per):
            rows.append([c.name, str(k)] + [fmt_mean_sd(per[k][m]) for m, _ in OPERATOR_METRICS])
    lines += _table(["Condition", "Operator"] + [label for _, label in OPERATOR_METRICS], rows)
    lines += ["", "## Allocation policies", ""]
    lines.append(
        "The counted runs grouped by gating, allocation policy and number of operators (mean ± sd over runs)."
    )
    lines.append("")
    label = dict(METRICS)
    groups: dict[tuple[str, str, int], list[str]] = {}
    for c in cfg.conditions:
        groups.setdefault((c.gating, c.allocation, c.operators), []).append(c.name)
    prow = []
    for (gating, alloc, ops), conds in groups.items():
        runs = [r for r in done if r.condition in conds]
        cells = [fmt_mean_sd([v for n in conds for v in vals[n][k]]) for k in POLICY_METRICS]
        prow.append([gating, alloc, str(ops), ", ".join(conds), str(len(runs))] + cells)
    lines += _table(
        ["Gating", "Allocation", "Operators", "Conditions", "Runs"] + [label[k] for k in POLICY_METRICS], prow
    )
    lines.append("")
    return lines


def write_report(
    db_path: str | Path, out_dir: str | Path, *, overwrite: bool = False, include_ended_early: bool = False
) -> Path:
    """Write the report folder (absent or empty unless ``overwrite``); return its path.

    ``include_ended_early``: count runs that ended before their fleet steps in Table 7 and the
    statistics too (marked †); by default they are only listed in "Ended early"."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    with Study.open(db_path) as study, atomic_folder(out, overwrite, kind="report", protect=[db_path]) as tmp:
        cfg = study.config
        names = [c.name for c in cfg.conditions]
        algo = {c.name: c.algorithm for c in cfg.conditions}
        gone = withdrawn_participants(study)  # left out of everything below
        rows = [r for r in collect_condition_rows(study) if r.participant_id not in gone]
        early = [r for r in rows if r.status == "ended_early"]
        counted = ("completed", "ended_early") if include_ended_early else ("completed",)
        done = [r for r in rows if r.status in counted and r.metrics is not None]
        excluded = [r for r in rows if r.status not in ("completed", "pending", "ended_early")]
        early_in = {r.condition for r in done if r.status == "ended_early"}
        mark = {n: " †" if n in early_in else "" for n in names}
        vals: dict[str, dict[str, list[float]]] = {n: {k: [] for k, _ in METRICS} for n in names}
        per_p: dict[str, dict[str, dict[str, float]]] = {}  # measure -> participant -> condition -> value
        for r in done:
            md = r.metrics.as_dict()  # type: ignore[union-attr]  # `done` rows have metrics
            for k, _ in METRICS:
                if md[k] is not None:
                    vals[r.condition][k].append(float(md[k]))
                    per_p.setdefault(k, {}).setdefault(r.participant_id, {})[r.condition] = float(md[k])
        # TLX: answers about parts that completed (flagged ones, about parts that did not,
        # are counted apart); full mode adds the raw and weighted TLX scores per part
        tlx_mode = cfg.tlx.mode
        scales = ["mental_demand", "frustration"] if tlx_mode != "full" else list(SCALES)
        score_keys_tlx = ["raw_tlx", "weighted_tlx"] if tlx_mode == "full" else []
        tlx: dict[str, dict[str, list[float]]] = {n: {s: [] for s in scales + score_keys_tlx} for n in names}
        tlx_flagged: set[tuple[str, str]] = set()
        for t in tlx_rows(study):
            if t["participant_id"] in gone:
                continue
            if t["flagged"]:
                tlx_flagged.add((t["participant_id"], t["condition"]))
            elif t["condition"] in tlx and t["scale"] in tlx[t["condition"]]:
                tlx[t["condition"]][t["scale"]].append(float(t["value"]))
                per_p.setdefault(f"tlx_{t['scale']}", {}).setdefault(t["participant_id"], {})[
                    t["condition"]
                ] = float(t["value"])
        parts = [p for p in study.study_progress() if p.participant.participant_id not in gone]
        tested = [(k, dict(METRICS)[k]) for k in TESTED] + [
            (f"tlx_{s}", "TLX " + (SCALES[s].label if s in SCALES else s.replace("_", " ")))
            for s in scales + score_keys_tlx
        ]
        n_stat = len({r.participant_id for r in done})
        # pairs found are compared only between conditions with a Concentration game (a
        # human-gated condition has none: its pairs are empty, not 0)
        with_game = [c.name for c in cfg.conditions if c.gating != "human" and c.cards]
        results = [
            measure_stats(k, lab, per_p.get(k, {}), with_game if k == "pairs_found" else names)
            for k, lab in tested
        ]

        lines = [f"# Study report: {study.name}", ""]
        lines.append(
            f"Generated {_dt.datetime.now().astimezone().isoformat(timespec='seconds')}"
            f" from `{Path(db_path).name}`."
        )
        finished = sum(p.state == "finished" for p in parts)
        what = (
            "completed condition runs and runs that ended early (marked †)"
            if include_ended_early
            else "completed condition runs only (not those that ended early)"
        )
        lines.append(
            f"Participants: {len(parts)} ({finished} finished). Statistics use "
            f"{what}; values are mean ± sample sd over participants (n/a with fewer "
            "than 2)."
            + (
                f' {len(gone)} withdrawn participant(s) are left out of everything below (see "Withdrawn").'
                if gone
                else ""
            )
            + (
                (
                    " All of them are simulated participants (`thrifty-study simulate`): a dry run,"
                    " not people."
                    if all(p.participant.simulated for p in parts)
                    else f" {sum(p.participant.simulated for p in parts)} of them are simulated"
                    " participants (`thrifty-study simulate`; their note in participants.csv says so)."
                )
                if any(p.participant.simulated for p in parts)
                else ""
            )
        )
        ran = [r for r in rows if r.metrics is not None and r.status != "pending"]
        slow = [
            (r, r.metrics.realtime_factor)
            for r in ran
            if r.metrics is not None
            and r.metrics.realtime_factor is not None
            and r.metrics.realtime_factor < SLOW_REALTIME_FACTOR
        ]
        if slow:
            lines += [
                "",
                f"⚠️ **{len(slow)} run(s) ran below {SLOW_REALTIME_FACTOR}x real time** "
                "(the machine was too slow for the fleet clock): their wall clock times are "
                "inflated. " + ", ".join(f"{r.participant_id}/{r.condition} {rtf:.2f}x" for r, rtf in slow),
            ]
        # the pace used (seconds per fleet step) and the clock: the paper's setup ran ~1.75 s/step
        ms = [r.metrics for r in ran if r.metrics is not None]
        paces = sorted({round(m.nominal_step_s, 4) for m in ms if m.nominal_step_s})
        clocks = sorted({m.clock for m in ms if m.clock})
        if paces or clocks:
            pace = ", ".join(f"{x:g} s" for x in paces) if paces else "unpaced"
            clock = f"; clock: {', '.join(clocks)}" if clocks else ""
            if "virtual" in clocks:
                clock += " (a simulated run: every time in this report is virtual time)"
            lines += ["", f"Pace: {pace} per fleet step (the paper's setup: about 1.75 s){clock}."]
        lines += ["", "## Conditions", ""]
        lines += _table(
            [
                "Condition",
                "Algorithm",
                "Gating",
                "Fleet steps",
                "Robots",
                "Operators",
                "Allocation",
                "Completed runs",
                "Ended early",
                "Real-time factor",
            ],
            [
                [
                    c.name,
                    c.algorithm,
                    c.gating,
                    _steps_cell(c.fleet_steps, [r for r in done if r.status == "completed"], c.name),
                    str(c.robots),
                    str(c.operators),
                    c.allocation,
                    str(len([r for r in done if r.condition == c.name and r.status == "completed"])),
                    str(len([r for r in early if r.condition == c.name]))
                    + (" (counted)" if include_ended_early and c.name in early_in else ""),
                    _rtf_cell([r for r in done if r.condition == c.name]),
                ]
                for c in cfg.conditions
            ],
        )
        lines += ["", "## Wall clock time (appendix Table 7)", ""]
        lines += _table(
            ["Algorithm", "Human Wall Clock Time (s)", "Total Wall Clock Time (s)"],
            [
                [
                    f"{n} ({algo[n]}){mark[n]}",
                    fmt_mean_sd(vals[n]["human_teleop_s"]),
                    fmt_mean_sd(vals[n]["total_s"]),
                ]
                for n in names
            ],
        )
        if early_in:
            lines += ["", '† includes runs that ended before their fleet steps (see "Ended early").']
        lines += ["", "![Wall clock time](wallclock.png)", "", "## Task scores", ""]
        score_keys = [
            "robot_successes",
            "pairs_found",
            "interventions",
            "help_requests",
            "context_switches",
            "human_actions",
            "robot_actions",
            "queue_wait_mean_s",
        ]
        label = dict(METRICS)
        lines += _table(
            ["Condition"] + [label[k] for k in score_keys],
            [[n] + [fmt_mean_sd(vals[n][k]) for k in score_keys] for n in names],
        )
        lines += ["", "![Scores](scores.png)", "", "![Interventions](interventions.png)", ""]
        lines += _operator_lines(cfg, done, vals)
        rng = "1 (very low) - 5 (very high)" if tlx_mode != "full" else "0-100"
        lines += [f"## NASA-TLX ({tlx_mode}; {rng})", ""]
        if tlx_mode == "full":
            lines.append(
                "Performance is stored raw: 0 = perfect, 100 = failure (the standard's reversed anchors)."
            )
            lines.append("")
        lines += _table(
            ["Condition"] + [SCALES[s].label for s in scales],
            [[n] + [fmt_mean_sd(tlx[n][s]) for s in scales] for n in names],
        )
        if tlx_mode == "full":
            weighted = cfg.tlx.pairwise_weights
            lines += [
                "",
                "Workload scores beside the paper's two-scale form (mental demand and "
                "frustration): raw TLX = the mean of the six scales; weighted TLX = "
                "sum(weight x rating) / 15, weights = times each scale was chosen in the "
                "15 pairwise comparisons"
                + (
                    f" (asked {'once per session' if cfg.tlx.pairwise_when == 'session' else 'after each part'})."
                    if weighted
                    else " (not asked in this study: n/a)."
                ),
                "",
            ]
            lines += _table(
                ["Condition", "Mental demand", "Frustration", "Raw TLX", "Weighted TLX"],
                [
                    [n]
                    + [
                        fmt_mean_sd(tlx[n][k])
                        for k in ("mental_demand", "frustration", "raw_tlx", "weighted_tlx")
                    ]
                    for n in names
                ],
            )
        if tlx_flagged:
            lines += [
                "",
                f"{len(tlx_flagged)} questionnaire(s) about parts that did not complete "
                "(flagged in tlx.csv) are not in these statistics.",
            ]
        lines += ["", "![NASA-TLX](tlx.png)", ""]
        lines += report_lines(results, n_stat)
        if early:
            lines += ["## Ended early", ""]
            lines.append(
                "Condition runs stopped before their planned fleet steps. "
                + (
                    "They are counted in the statistics above (marked †)."
                    if include_ended_early
                    else "They are not in Table 7, the figures or the statistics (write the "
                    "report with --include-ended-early to count them)."
                )
            )
            lines.append("")
            lines += _table(
                ["Participant", "Condition", "Fleet steps run", "Ended by", "Reason", "Real-time factor"],
                [
                    [
                        r.participant_id,
                        r.condition,
                        f"{r.steps_run if r.steps_run is not None else '?'} of "
                        f"{r.steps_planned if r.steps_planned is not None else '?'}",
                        r.ended_by or "-",
                        r.end_reason or "-",
                        _rtf_cell([r]) if r.metrics is not None else "n/a",
                    ]
                    for r in early
                ],
            )
            lines.append("")
        if excluded:
            lines += ["## Excluded runs", ""]
            lines += _table(
                ["Participant", "Condition", "Status", "Flags", "Attempts"],
                [
                    [r.participant_id, r.condition, r.status, r.flags or "-", str(r.attempts)]
                    for r in excluded
                ],
            )
            lines.append("")
        if gone:
            lines += ["## Withdrawn", ""]
            lines += _table(
                ["Participant", "Reason"], [[w.participant_id, w.reason or "-"] for w in gone.values()]
            )
            lines.append("")
        restarted = [r for r in done if r.attempts > 1]
        if restarted:
            lines.append(
                f"{len(restarted)} completed run(s) were restarts of an interrupted "
                "attempt; only the final attempt is counted."
            )
            lines.append("")
        lines.append("Column definitions: docs/DATA.md.")
        (tmp / "report.md").write_text("\n".join(lines) + "\n", encoding="utf-8")

        with open(tmp / "summary.csv", "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["condition", "algorithm", "metric", "n", "mean", "sd"])
            for n in names:
                for k, _ in METRICS:
                    m, sd = mean_sd(vals[n][k])
                    w.writerow(
                        [
                            n,
                            algo[n],
                            k,
                            len(vals[n][k]),
                            "" if m is None else repr(m),
                            "" if sd is None else repr(sd),
                        ]
                    )
                for s in scales + score_keys_tlx:
                    m, sd = mean_sd(tlx[n][s])
                    w.writerow(
                        [
                            n,
                            algo[n],
                            f"tlx_{s}",
                            len(tlx[n][s]),
                            "" if m is None else repr(m),
                            "" if sd is None else repr(sd),
                        ]
                    )

        with open(tmp / "stats.csv", "w", newline="", encoding="utf-8") as f:
            sw = csv.DictWriter(f, STATS_COLUMNS, restval="")
            sw.writeheader()
            for row in stats_rows(results):
                sw.writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})

        def save(fig: Any, name: str) -> None:
            fig.tight_layout()
            fig.savefig(tmp / name, dpi=110)
            plt.close(fig)

        fig, ax = plt.subplots(figsize=(7, 4))
        _bars(
            ax,
            names,
            [
                ("Human", [vals[n]["human_teleop_s"] for n in names]),
                ("Total", [vals[n]["total_s"] for n in names]),
            ],
            "Wall clock time (s)",
        )
        ax.set_title("Wall clock time per condition (mean ± sd)")
        save(fig, "wallclock.png")

        fig, ax = plt.subplots(figsize=(7, 4))
        _bars(ax, names, [(SCALES[s].label, [tlx[n][s] for n in names]) for s in scales], "Rating")
        if tlx_mode != "full":
            ax.set_ylim(0, 5.5)
        ax.set_title("NASA-TLX (mean ± sd)")
        save(fig, "tlx.png")

        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        _bars(axes[0], names, [("", [vals[n]["robot_successes"] for n in names])], "Robot successes")
        _bars(axes[1], names, [("", [vals[n]["pairs_found"] for n in names])], "Pairs found")
        axes[0].set_title("Robot task successes")
        axes[1].set_title("Concentration pairs found")
        save(fig, "scores.png")

        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        _bars(axes[0], names, [("", [vals[n]["interventions"] for n in names])], "Interventions")
        _bars(axes[1], names, [("", [vals[n]["context_switches"] for n in names])], "Context switches")
        axes[0].set_title("Interventions")
        axes[1].set_title("Context switches")
        save(fig, "interventions.png")
    return out
