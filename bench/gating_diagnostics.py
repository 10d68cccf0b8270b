"""Where a protocol run's help requests came from, from its per-step gate log.

Reads ``steps/iter_K.csv`` and ``steps/exec.csv`` of each run folder (or the same files packed
as ``steps.tar.gz`` beside a committed run's summary.json) and prints, per run and stage
(each online iteration, all of training, execution):

* robot actions, asks (robot -> human switches) by reason, and asks per robot action (as
  summary.json's switch rate);
* the share of robot-mode gate decisions over the novelty threshold delta_h and over the risk
  threshold beta_h in force at that step (ThriftyDAgger family; alpha_h is the target of each);
* **early asks**: episodes whose first ask came in their first ``--early`` steps, the share of
  those episodes' steps the supervisor drove, and the ask rate without them;
* the risk of the episodes' first states (median) and where it ranks among the stage's
  robot-mode risks (median share of them at or below it; 1.0 = the highest).

    .venv/bin/python bench/gating_diagnostics.py bench/results/protocol/peg-thrifty-seed0 \\
        --json bench/results/protocol/gating_diagnostics.json

Robot-gated runs only: HG-DAgger's take-overs are the simulated supervisor's and its gate log
has robot-mode rows only (its interventions are in episodes.csv); BC never asks.
Pack a finished run's log for committing: ``tar czf RUN/steps.tar.gz -C RUN steps``.
"""

from __future__ import annotations

import argparse
import bisect
import csv
import io
import json
import statistics
import sys
import tarfile
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any


def read_logs(run: Path) -> dict[str, list[dict[str, str]]]:
    """The gate log rows per file stem (``iter_1`` ... ``exec``), from steps/ or steps.tar.gz."""
    texts: dict[str, str] = {}
    if (run / "steps").is_dir():
        for f in sorted((run / "steps").glob("*.csv")):
            texts[f.stem] = f.read_text()
    elif (run / "steps.tar.gz").is_file():
        with tarfile.open(run / "steps.tar.gz") as tar:
            for m in tar.getmembers():
                if m.isfile() and m.name.endswith(".csv"):
                    fh = tar.extractfile(m)
                    assert fh is not None
                    texts[Path(m.name).stem] = fh.read().decode()
    else:
        raise SystemExit(f"gating_diagnostics: {run} has neither steps/ nor steps.tar.gz")
    return {k: list(csv.DictReader(io.StringIO(v))) for k, v in sorted(texts.items())}


def _num(x: str) -> bool:
    return x not in ("", "nan")


def _over(rows: list[dict[str, str]], value: str, threshold: str) -> float | None:
    pairs = [(r[value], r[threshold]) for r in rows if _num(r[value]) and _num(r[threshold])]
    if not pairs:
        return None
    return sum(float(v) > float(t) for v, t in pairs) / len(pairs)


def read_totals(run: Path) -> dict[tuple[str, str, str], tuple[int, int]]:
    """(stage, iteration, episode) -> (env steps, human actions) from episodes.csv, if any."""
    if not (run / "episodes.csv").exists():
        return {}
    with open(run / "episodes.csv", newline="") as f:
        return {
            (r["stage"], r["iteration"], r["episode"]): (int(r["steps"]), int(r["human_actions"]))
            for r in csv.DictReader(f)
        }


Totals = dict[tuple[str, str], tuple[int, int]]


def diagnose(rows: list[dict[str, str]], early: int = 5, totals: Totals | None = None) -> dict[str, Any]:
    """Ask statistics of one stage's gate log rows (a row per gate decision: a robot-mode step,
    or a human-mode step after the ask). ``totals`` ((iteration, episode) -> (env steps, human
    actions), from episodes.csv) gives the human share of the early-ask episodes exactly; without
    it the share of human-mode rows stands in (the asking step's action is the supervisor's but
    its row is a robot-mode one, so this undercounts by about one step per ask)."""
    episodes: dict[tuple[str, str], list[dict[str, str]]] = defaultdict(list)
    for r in rows:
        episodes[(r["iteration"], r["episode"])].append(r)
    robot = [r for r in rows if r["mode"] == "robot"]
    asks = [r for r in robot if r["ask_or_cede"] == "1"]
    early_eps = []
    for eps in episodes.values():
        first = next((r for r in eps if r["mode"] == "robot" and r["ask_or_cede"] == "1"), None)
        if first is not None and int(first["t"]) < early:
            early_eps.append(eps)
    e_robot = [r for e in early_eps for r in e if r["mode"] == "robot"]
    e_asks = sum(r["ask_or_cede"] == "1" for r in e_robot)
    rest_actions = len(robot) - len(e_robot) - (len(asks) - e_asks)
    keys = [(e[0]["iteration"], e[0]["episode"]) for e in early_eps]
    if totals is not None and all(k in totals for k in keys):
        e_steps = sum(totals[k][0] for k in keys)
        e_human = sum(totals[k][1] for k in keys)
    else:
        e_steps = sum(len(e) for e in early_eps)
        e_human = e_steps - len(e_robot)
    risks = sorted(float(r["risk"]) for r in robot if _num(r["risk"]))
    start = [float(r["risk"]) for r in robot if r["t"] == "0" and _num(r["risk"])]
    # where an episode's first state sits among the stage's robot-mode risks (1.0: the highest)
    ranks = [bisect.bisect_right(risks, v) / len(risks) for v in start]
    return {
        "episodes": len(episodes),
        "start_risk_median": statistics.median(start) if start else None,
        "start_risk_rank_median": statistics.median(ranks) if ranks else None,
        "steps": len(rows),
        "robot_decisions": len(robot),
        "robot_actions": len(robot) - len(asks),
        "asks": len(asks),
        "asks_by_reason": dict(sorted(Counter(r["reason"] for r in asks).items())),
        # as summary.json's switch rate: asks per robot action (an asking state's action is the
        # supervisor's)
        "asks_per_robot_action": len(asks) / (len(robot) - len(asks)) if len(robot) > len(asks) else None,
        "robot_decisions_over_delta_h": _over(robot, "novelty", "delta_h"),
        "robot_decisions_over_beta_h": _over(robot, "risk", "beta_h"),
        "early_ask_episodes": len(early_eps),
        "early_ask_share": len(early_eps) / len(episodes) if episodes else None,
        "early_ask_episodes_human_share": e_human / e_steps if e_steps else None,
        "early_ask_episodes_human_actions": e_human,
        "asks_per_robot_action_without_early": (len(asks) - e_asks) / rest_actions if rest_actions else None,
    }


def run_diagnostics(run: Path, early: int = 5) -> dict[str, Any]:
    algo = (
        json.loads((run / "config.json").read_text()).get("algo") if (run / "config.json").exists() else None
    )
    if algo in ("hgdagger", "bc"):  # the gate log has robot-mode rows only: no asks to count
        raise SystemExit(
            f"gating_diagnostics: {run} is {algo}: its take-overs are the supervisor's (the fleet's "
            "simulated human), not in the gate log; use episodes.csv"
        )
    logs = read_logs(run)
    by_stage: dict[str, Totals] = defaultdict(dict)
    for (stage, it, ep), v in read_totals(run).items():
        by_stage[stage][(it, ep)] = v
    train_totals = by_stage.get("train")
    exec_totals = by_stage.get("exec")
    out: dict[str, Any] = {
        k: diagnose(v, early, exec_totals if k == "exec" else train_totals) for k, v in logs.items()
    }
    train = [r for k, rows in logs.items() if k.startswith("iter_") for r in rows]
    if train:
        out["train"] = diagnose(train, early, train_totals)
    return out


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.4f}"
    return str(x)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders")
    ap.add_argument("--early", type=int, default=5, help="an ask before this step is early")
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    a = ap.parse_args(argv)
    if a.early < 1:
        ap.error("--early must be >= 1")
    results = {r.name: run_diagnostics(r, a.early) for r in a.runs}
    cols = [
        "episodes",
        "robot_actions",
        "asks",
        "asks_per_robot_action",
        "robot_decisions_over_delta_h",
        "robot_decisions_over_beta_h",
        "early_ask_share",
        "early_ask_episodes_human_share",
        "asks_per_robot_action_without_early",
    ]
    print("| run | stage | " + " | ".join(cols) + " | asks by reason |")
    print("|---" * (len(cols) + 3) + "|")
    for name, stages in results.items():
        for stage, d in stages.items():
            cells = " | ".join(_fmt(d[c]) for c in cols)
            print(f"| {name} | {stage} | {cells} | {d['asks_by_reason']} |")
    if a.json:
        a.json.write_text(json.dumps({"early": a.early, "runs": results}, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
