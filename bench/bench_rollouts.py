"""Autonomous evaluation in-process vs in worker processes (`experiment --rollout-workers`), in
one run: the same BC run (same demos, seed and evaluation seeds) with 1 and with N workers.

    nice -n 5 .venv/bin/python bench/bench_rollouts.py --episodes 10 --workers 2 --json bench/results/rollouts.json

Reports the evaluation phase's wall time (``timings.eval_s`` of each run's summary, worker
start-up included) and whole-run wall time, and whether the success counts agree.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--policy-steps", type=int, default=300)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from thrifty_core.demos import write_demos
    from thrifty_core.experiment import Experiment, ExperimentConfig

    res = {
        "command": " ".join(sys.argv),
        "cpu_count": os.cpu_count(),
        "episodes": args.episodes,
        "load_average_at_start": os.getloadavg(),
        "runs": {},
    }
    with tempfile.TemporaryDirectory(prefix="bench-rollouts-") as tmp:
        demos = Path(tmp) / "demos.hdf5"
        write_demos(demos, "peg", 15, mode="keys")
        for workers in (1, args.workers):
            cfg = ExperimentConfig(
                algo="bc",
                demos=10,
                eval_episodes=args.episodes,
                policy_steps=args.policy_steps,
                demos_file=str(demos),
                rollout_workers=workers,
            )
            t0 = time.perf_counter()
            s = Experiment(cfg, Path(tmp) / f"w{workers}", log=lambda m: None).run()
            res["runs"][workers] = {
                "run_s": round(time.perf_counter() - t0, 1),
                "eval_s": round(s["timings"]["eval_s"], 1),
                "auto_success": s["auto_success"],
            }
            print(workers, res["runs"][workers], flush=True)
    one, many = res["runs"][1], res["runs"][args.workers]
    res["ratio_eval_workers_over_serial"] = round(many["eval_s"] / one["eval_s"], 3)
    res["same_success"] = one["auto_success"] == many["auto_success"]
    res["load_average_at_end"] = os.getloadavg()
    print(json.dumps(res, indent=1))
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
