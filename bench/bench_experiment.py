"""One reduced experiment before vs after issue 12, in one run (issue 12's "<= 0.5x" goal).

The same ThriftyDAgger run (same demos file, seed, settings) as separate `thrifty-study
experiment` processes, one after another, in this order:

- ``classic-1``: classic physics (``--physics classic``), evaluation and Q rollouts in-process;
- ``lite-1``: lite physics, in-process. robosuite 1.5.2 already defaulted to lite, so THIS is
  what the project ran before issue 12 (docs/BENCHMARKS.md, physics modes);
- ``lite-2``: lite physics, ``--rollout-workers 2`` (after issue 12).

    nice -n 5 .venv/bin/python bench/bench_experiment.py --online-steps 100 --eval-episodes 4 \
        --q-rollouts 2 --exec-episodes 2 --json bench/results/experiment_speed.json

Reports each run's wall time (process start to exit: imports, env, training, simulation), the
CPU time of the process and its workers, the phases' timings from summary.json, the load
average around each run, and the ratios after / before. The demos are collected once, before
the timed runs, and not counted. With --rounds 2 the order is repeated reversed (ABC CBA) to
spread load drift. Timed asserts do not belong in tests; this prints the ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "classic-1": {"physics": "classic", "rollout_workers": 1},
    "lite-1": {"physics": "lite", "rollout_workers": 1},
    "lite-2": {"physics": "lite", "rollout_workers": 2},
}


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--algo", default="thrifty")
    ap.add_argument("--online-steps", type=int, default=200)
    ap.add_argument("--eval-episodes", type=int, default=6)
    ap.add_argument("--q-rollouts", type=int, default=4)
    ap.add_argument("--exec-episodes", type=int, default=2)
    ap.add_argument("--policy-steps", type=int, default=300)
    ap.add_argument("--q-steps", type=int, default=300)
    ap.add_argument("--demos", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    opts = {
        "online_steps": args.online_steps,
        "iteration_steps": args.online_steps // 2,
        "demos": args.demos,
        "eval_episodes": args.eval_episodes,
        "q_rollouts": args.q_rollouts,
        "exec_episodes": args.exec_episodes,
        "policy_steps": args.policy_steps,
        "q_steps": args.q_steps,
        "seed": 0,
    }
    cli = [sys.executable, "-m", "app.cli"]
    res: dict = {
        "command": " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
        "nice": os.nice(0),
        "cpu_count": os.cpu_count(),
        "algo": args.algo,
        "settings": dict(opts),
        "variants": {k: VARIANTS[k] for k in args.variants},
        "runs": [],
    }
    with tempfile.TemporaryDirectory(prefix="bench-experiment-") as tmp_s:
        tmp = Path(tmp_s)
        demos = tmp / "demos.hdf5"
        subprocess.run(
            [
                *cli,
                "demos",
                "--task",
                "peg",
                "--episodes",
                str(args.demos),
                "--mode",
                "keys",
                "--out",
                str(demos),
            ],
            check=True,
            cwd=ROOT,
            capture_output=True,
        )
        order: list[str] = []
        for r in range(args.rounds):
            order += args.variants if r % 2 == 0 else list(reversed(args.variants))
        for i, name in enumerate(order):
            flags = [f"--{k.replace('_', '-')}={v}" for k, v in {**opts, **VARIANTS[name]}.items()]
            out = tmp / f"{i}-{name}"
            load0, cpu0, t0 = os.getloadavg(), _children_cpu(), time.perf_counter()
            subprocess.run(
                [
                    *cli,
                    "experiment",
                    "--algo",
                    args.algo,
                    *flags,
                    "--demos-file",
                    str(demos),
                    "--out",
                    str(out),
                ],
                check=True,
                cwd=ROOT,
                capture_output=True,
            )
            wall, cpu, load1 = time.perf_counter() - t0, _children_cpu() - cpu0, os.getloadavg()
            s = json.loads((out / "summary.json").read_text())
            t = s["timings"]
            row = {
                "variant": name,
                "wall_s": round(wall, 1),
                "cpu_s": round(cpu, 1),
                "load_before": [round(x, 2) for x in load0],
                "load_after": [round(x, 2) for x in load1],
                "online_s": round(sum(v for k, v in t.items() if k.endswith("_online_s")), 1),
                "train_and_q_rollouts_s": round(sum(v for k, v in t.items() if k.endswith("_train_s")), 1),
                "fit_initial_s": round(t.get("fit_initial_s", 0.0), 1),
                "eval_s": round(t.get("eval_s", 0.0), 1),
                "exec_s": round(t.get("exec_s", 0.0), 1),
                "auto_success": s["auto_success"],
                "online_steps": s["online_steps"],
                "train_success": s["train_success"],
                "t_ints": s["t_ints"],
            }
            res["runs"].append(row)
            print(json.dumps(row), flush=True)
    walls: dict[str, list[float]] = {}
    for row in res["runs"]:
        walls.setdefault(row["variant"], []).append(row["wall_s"])
    mean = {k: sum(v) / len(v) for k, v in walls.items()}
    res["mean_wall_s"] = {k: round(v, 1) for k, v in mean.items()}
    if "lite-2" in mean:
        for before in ("classic-1", "lite-1"):
            if before in mean:
                res[f"ratio_lite-2_over_{before}"] = round(mean["lite-2"] / mean[before], 3)
    outcomes = {(r["auto_success"], r["online_steps"], r["train_success"], r["t_ints"]) for r in res["runs"]}
    res["same_outcomes"] = len(outcomes) == 1
    print(json.dumps(res, indent=1))
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
