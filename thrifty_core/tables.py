"""Appendix tables 4/5 from experiment folders (``summary.json`` of each run)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from thrifty_core.errors import ThriftyError
from thrifty_core.learning.gating import ALGORITHMS
from thrifty_core.paper_tables import paper_execution_line, paper_training_line
from thrifty_core.state_check import finite_number

# rows in the appendix's order, named as there (from the algorithm registry)
ORDER = sorted(ALGORITHMS, key=lambda name: ALGORITHMS[name].table_rank)
NAMES = {name: spec.table_name for name, spec in ALGORITHMS.items()}
CSV_FIELDS = [
    "algo",
    "task",
    "seeds",
    "ints_mean",
    "ints_std",
    "acts_h_mean",
    "acts_h_std",
    "acts_r_mean",
    "acts_r_std",
    "auto_success",
    "auto_episodes",
    "t_ints",
    "t_acts_h",
    "t_acts_r",
    "train_success",
    "train_episodes",
    "switch_rate",
    "alpha_h",
    "online_steps",
    "exec_t_ints",
    "exec_t_acts_h",
    "exec_t_acts_r",
    "exec_success",
    "exec_episodes",
    "exec_switch_rate",
    "unsafe_fraction_initial",
    "unsafe_fraction_last",
    "wall_s",
    "t_ints_sd",
    "t_acts_h_sd",
    "t_acts_r_sd",
    "auto_rate_sd",
    "auto_ci_lo",
    "auto_ci_hi",
    "train_ci_lo",
    "train_ci_hi",
    "exec_ci_lo",
    "exec_ci_hi",
    "setting",
]

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson(k: float | None, n: float | None, z: float = Z95) -> tuple[float | None, float | None]:
    """Wilson score interval for k successes in n trials (None, None when n is 0 or unknown)."""
    if k is None or not n:
        return None, None
    p = k / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * float(np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def _sd_over_seeds(rows: list[dict[str, Any]], key: str) -> float | None:
    """Sample sd (ddof 1) of a per-run value over the seeds; None with fewer than 2 values."""
    vals = [float(r[key]) for r in rows if r.get(key) is not None]
    return float(np.std(vals, ddof=1)) if len(vals) >= 2 else None


def _rate(r: dict[str, Any], k: str, n: str) -> float | None:
    return r[k] / r[n] if r.get(k) is not None and r.get(n) else None


MEAN_KEYS = (
    "ints_mean",
    "ints_std",
    "acts_h_mean",
    "acts_h_std",
    "acts_r_mean",
    "acts_r_std",
    "t_ints",
    "t_acts_h",
    "t_acts_r",
    "switch_rate",
    "alpha_h",
    "online_steps",
    "exec_t_ints",
    "exec_t_acts_h",
    "exec_t_acts_r",
    "exec_switch_rate",
    "unsafe_fraction_initial",
    "unsafe_fraction_last",
)
COUNT_KEYS = (
    "auto_success",
    "auto_episodes",
    "train_success",
    "train_episodes",
    "exec_success",
    "exec_episodes",
)


def _check_summary(p: Path, s: Any) -> None:
    """One error for a summary.json the tables cannot read (hand-edited, or not a run's)."""
    if not isinstance(s, dict) or "algo" not in s:
        raise ThriftyError(f"{p} is not an experiment summary")
    for key in ("algo", "task"):
        if not isinstance(s.get(key), str):
            raise ThriftyError(f"{p}: {key} is not a name ({s.get(key)!r})")
    seed = s.get("seed")
    if seed is not None and (type(seed) is not int or not 0 <= seed < 2**53):
        raise ThriftyError(f"{p}: seed is not a run seed ({seed!r})")
    for key in MEAN_KEYS:
        if s.get(key) is not None and not finite_number(s[key]):
            raise ThriftyError(f"{p}: {key} is not a number ({s[key]!r})")
    for key in COUNT_KEYS:
        v = s.get(key)
        if v is not None and (type(v) is not int or not 0 <= v < 2**53):
            raise ThriftyError(f"{p}: {key} is not a count ({v!r})")
    for name in ("auto", "train", "exec"):
        k, n = s.get(f"{name}_success"), s.get(f"{name}_episodes")
        if k is not None and (n is None or k > n):
            raise ThriftyError(f"{p}: {name}_success ({k}) is not a count of its {name}_episodes ({n})")
    timings = s.get("timings", {})
    if not isinstance(timings, dict) or not all(
        finite_number(v) for k, v in timings.items() if k.endswith("_s")
    ):
        raise ThriftyError(f"{p}: timings is not a table of seconds")


# config fields that do not make a run another condition: its identity, where its demos file
# sat, how many simulator processes ran its rollouts
NOT_SETTINGS = ("algo", "task", "seed", "demos_file", "rollout_workers")


def setting(folder: Path, algo: str) -> str:
    """How the run in ``folder`` (its config.json) departs from the protocol defaults, e.g.
    ``"online_steps=2000, refit_schedule=growing"``; "" for a protocol run. Runs of one
    algorithm with different settings are different rows, never pooled as seeds."""
    from dataclasses import asdict

    from thrifty_core.experiment import ExperimentConfig

    p = folder / "config.json"
    if not p.exists():
        return "no config.json"
    try:
        cfg = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ThriftyError(f"{p} is not valid JSON") from None
    if not isinstance(cfg, dict):
        raise ThriftyError(f"{p} is not an experiment configuration")
    default = asdict(ExperimentConfig(algo=algo))
    diff = [
        f"{k}={cfg[k]}"
        for k in sorted(cfg)
        if k not in NOT_SETTINGS and k in default and cfg[k] != default[k]
    ]
    unknown = sorted(k for k in cfg if k not in default)
    return ", ".join(diff + [f"{k}={cfg[k]} (unknown)" for k in unknown])


def load_summaries(dirs: list[Path]) -> list[dict[str, Any]]:
    out = []
    seen: dict[tuple[Any, ...], str] = {}
    for d in dirs:
        p = Path(d) / "summary.json"
        if not p.exists():
            state = Path(d) / "state.json"
            hint = " (the run is not finished: resume it with the same command)" if state.exists() else ""
            raise ThriftyError(f"{d} has no summary.json{hint}")
        try:
            s = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ThriftyError(f"{p} is not valid JSON ({exc})") from None
        _check_summary(p, s)
        s["_dir"] = str(d)
        s["_setting"] = setting(Path(d), s["algo"])
        key = (s["task"], s["algo"], s["_setting"], s.get("seed"))
        if key in seen:
            other = seen[key]
            same = Path(other).resolve() == Path(d).resolve()
            raise ThriftyError(
                f"{d} is given twice"
                if same
                else f"{other} and {d} are both {s['algo']} on {s['task']} with seed {s.get('seed')} "
                "and the same settings: a row would count that run twice"
            )
        seen[key] = str(d)
        out.append(s)
    return out


def _avg(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def _sum(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.sum(vals)) if vals else None


def aggregate(summaries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (task, algorithm): per-seed metrics averaged; counts summed for success."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for s in summaries:
        groups.setdefault((s["task"], s["algo"], s.get("_setting", "")), []).append(s)
    rows: list[dict[str, Any]] = []
    for (task, algo, how), rs in sorted(
        groups.items(),
        key=lambda kv: (kv[0][0], ORDER.index(kv[0][1]) if kv[0][1] in ORDER else 99, kv[0][2]),
    ):
        wall = [sum(v for k, v in r.get("timings", {}).items() if k.endswith("_s")) for r in rs]
        rows.append(
            {
                "algo": algo,
                "task": task,
                "setting": how,
                "name": NAMES.get(algo, algo) + (f" ({how})" if how else ""),
                "seeds": len(rs),
                **{k: _avg(rs, k) for k in MEAN_KEYS},
                **{k: _sum(rs, k) for k in COUNT_KEYS},
                "wall_s": float(np.mean(wall)) if wall else None,
                # spread over seeds (mean ± sd in the tables): totals and the autonomous rate
                **{f"{k}_sd": _sd_over_seeds(rs, k) for k in ("t_ints", "t_acts_h", "t_acts_r")},
                "auto_rate_sd": _sd_over_seeds(
                    [{"v": _rate(r, "auto_success", "auto_episodes")} for r in rs], "v"
                ),
            }
        )
        row = rows[-1]
        for name, k, n in (
            ("auto", "auto_success", "auto_episodes"),
            ("train", "train_success", "train_episodes"),
            ("exec", "exec_success", "exec_episodes"),
        ):
            row[f"{name}_ci_lo"], row[f"{name}_ci_hi"] = wilson(row[k], row[n])
    return rows


def _pm(m: float | None, s: float | None, nd: int = 2) -> str:
    if m is None:
        return "N/A"
    return f"{m:.{nd}f} ± {s:.{nd}f}" if s is not None else f"{m:.{nd}f}"


def _int(x: float | None) -> str:
    return "N/A" if x is None else f"{x:.0f}"


def _frac(a: float | None, b: float | None) -> str:
    return "N/A" if a is None or not b else f"{a:.0f}/{b:.0f}"


def _succ(r: dict[str, Any], name: str, k: str, n: str) -> str:
    """``k/n [lo, hi]``: pooled over the seeds, with the Wilson 95 % interval."""
    if r.get(k) is None or not r.get(n):
        return "N/A"
    return f"{_frac(r[k], r[n])} [{r[f'{name}_ci_lo']:.2f}, {r[f'{name}_ci_hi']:.2f}]"


def _total(r: dict[str, Any], key: str) -> str:
    """A per-run total: its mean over the seeds, ± the sd over seeds when there are 2 or more."""
    m, sd = r.get(key), r.get(f"{key}_sd")
    if m is None:
        return "N/A"
    return f"{m:.0f} ± {sd:.0f}" if sd is not None else f"{m:.0f}"


def _by_task(rows: list[dict[str, Any]]) -> list[tuple[str, list[dict[str, Any]]]]:
    tasks: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        tasks.setdefault(r["task"], []).append(r)
    return list(tasks.items())


def markdown(rows: list[dict[str, Any]], paper: bool = False) -> str:
    """The training table, then the execution table; one pair per task (with a heading when the
    folders hold more than one task: the rows carry no task column). ``paper``: the appendix's
    row, in italics, under each of ours (thrifty_core/paper_tables.py)."""
    groups = _by_task(rows)
    parts = []
    for task, task_rows in groups:
        heading = f"**Task: {task}**\n\n" if len(groups) > 1 else ""
        parts.append(
            heading + _markdown_training(task_rows, paper) + "\n" + markdown_execution(task_rows, paper)
        )
    return "\n".join(parts)


def _markdown_training(rows: list[dict[str, Any]], paper: bool) -> str:
    head = (
        "| Algorithm | Ints | Acts (H) | Acts (R) | Auto Succ. [95 % CI] | T Ints | T Acts (H) | T Acts (R) "
        "| Train Succ. [95 % CI] | switches / auto step (α_h where tuned to it) | seeds |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        online = r["algo"] != "bc"
        rate = "N/A" if r["switch_rate"] is None else f"{r['switch_rate']:.4f}"
        spec = ALGORITHMS.get(r["algo"])
        if (
            r["switch_rate"] is not None
            and r["alpha_h"] is not None
            and spec is not None
            and spec.tunes_thresholds
        ):
            rate += f" ({r['alpha_h']:.3g})"  # the budget it is tuned to; the others have none
        name = NAMES.get(r["algo"], r["algo"])
        lines.append(
            f"| {r.get('name', name)} "
            f"| {_pm(r['ints_mean'], r['ints_std']) if online else 'N/A'} "
            f"| {_pm(r['acts_h_mean'], r['acts_h_std'], 1) if online else 'N/A'} "
            f"| {_pm(r['acts_r_mean'], r['acts_r_std'], 1) if online else 'N/A'} "
            f"| {_succ(r, 'auto', 'auto_success', 'auto_episodes')} "
            f"| {_total(r, 't_ints') if online else 'N/A'} | {_total(r, 't_acts_h')} "
            f"| {_total(r, 't_acts_r') if online else 'N/A'} "
            f"| {_succ(r, 'train', 'train_success', 'train_episodes') if online else 'N/A'} | {rate} | {r['seeds']} |"
        )
        line = paper_training_line(r["task"], r["algo"], name) if paper else None
        if line is not None:
            lines.append(line)
    return "\n".join(lines) + "\n"


def _ratio(x: float | None, nd: int = 3) -> str:
    return "N/A" if x is None else f"{x:.{nd}f}"


def markdown_execution(rows: list[dict[str, Any]], paper: bool = False) -> str:
    """Table 4's execution half (gate + supervisor, learning off; T Acts (H) online only) and
    SafeDAgger/LazyDAgger's labelled-unsafe share of D_h (first and last classifier fit)."""
    lines = [
        "| Algorithm | Exec T Ints | Exec T Acts (H) | Exec T Acts (R) | Exec Succ. [95 % CI] "
        "| Exec switches / robot step | unsafe fraction (first → last fit) | seeds |",
        "|" + "---|" * 8,
    ]
    for r in rows:
        unsafe = (
            "N/A"
            if r.get("unsafe_fraction_initial") is None
            else f"{_ratio(r['unsafe_fraction_initial'])} → {_ratio(r.get('unsafe_fraction_last'))}"
        )
        lines.append(
            f"| {r.get('name', NAMES.get(r['algo'], r['algo']))} | {_int(r.get('exec_t_ints'))} "
            f"| {_int(r.get('exec_t_acts_h'))} | {_int(r.get('exec_t_acts_r'))} "
            f"| {_succ(r, 'exec', 'exec_success', 'exec_episodes')} "
            f"| {_ratio(r.get('exec_switch_rate'), 4)} | {unsafe} | {r['seeds']} |"
        )
        line = paper_execution_line(r["task"], r["algo"], NAMES.get(r["algo"], r["algo"])) if paper else None
        if line is not None:
            lines.append(line)
    return "\n".join(lines) + "\n"


def csv_text(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r[k]) for k in CSV_FIELDS})
    return buf.getvalue()
