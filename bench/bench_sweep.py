"""A grid of 4 short runs: `thrifty-study sweep` (local Ray, one run per core) against the same
4 `thrifty-study experiment` commands one after another, in one run (wall-time ratio).

    nice -n 5 .venv/bin/python bench/bench_sweep.py --json bench/results/sweep.json
    nice -n 5 .venv/bin/python bench/bench_sweep.py --online-steps 500 --eval-episodes 5

The demos file is collected once beforehand (not timed); both sides use it. The sweep's time
includes starting and stopping Ray.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--algorithms", nargs="+", default=["thrifty", "hgdagger"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--online-steps", type=int, default=100)
    ap.add_argument("--eval-episodes", type=int, default=2)
    ap.add_argument("--horizon", type=int, default=60)
    ap.add_argument("--policy-steps", type=int, default=50)
    ap.add_argument("--q-steps", type=int, default=50)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    opts = {
        "online_steps": args.online_steps,
        "iteration_steps": args.online_steps,
        "demos": 3,
        "eval_episodes": args.eval_episodes,
        "q_rollouts": 2,
        "horizon": args.horizon,
        "policy_steps": args.policy_steps,
        "q_steps": args.q_steps,
        "exec_episodes": 0,  # the grid benchmark predates the execution phase (issue 13)
    }
    cli = [sys.executable, "-m", "app.cli"]
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        tmp = Path(tmp)
        demos = tmp / "demos.hdf5"
        subprocess.run(
            [*cli, "demos", "--task", "peg", "--episodes", "5", "--mode", "continuous", "--out", str(demos)],
            check=True,
            cwd=ROOT,
            capture_output=True,
        )
        opts["demos_file"] = str(demos)
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        for algo in args.algorithms:
            for seed in args.seeds:
                flags = [f"--{k.replace('_', '-')}={v}" for k, v in opts.items()]
                subprocess.run(
                    [
                        *cli,
                        "experiment",
                        "--algo",
                        algo,
                        "--seed",
                        str(seed),
                        *flags,
                        "--out",
                        str(tmp / "seq" / f"{algo}-{seed}"),
                    ],
                    check=True,
                    cwd=ROOT,
                    capture_output=True,
                )
        t_seq = time.perf_counter() - t0
        cfg = tmp / "sweep.toml"
        cfg.write_text(
            '[sweep]\ntasks = ["peg"]\n'
            f"algorithms = {json.dumps(args.algorithms)}\nseeds = {json.dumps(args.seeds)}\n"
            'out = "grid"\n\n[overrides]\n' + "".join(f"{k} = {json.dumps(v)}\n" for k, v in opts.items())
        )
        t0 = time.perf_counter()
        subprocess.run([*cli, "sweep", str(cfg)], check=True, cwd=ROOT, capture_output=True)
        t_sweep = time.perf_counter() - t0
    res = {
        "command": " ".join(sys.argv),
        "cpu_count": os.cpu_count(),
        "runs": len(args.algorithms) * len(args.seeds),
        "settings": {k: v for k, v in opts.items() if k != "demos_file"},
        "load_average_at_start": load0,
        "load_average_at_end": os.getloadavg(),
        "sequential_s": round(t_seq, 1),
        "sweep_s": round(t_sweep, 1),
        "ratio_sweep_over_sequential": round(t_sweep / t_seq, 3),
    }
    print(json.dumps(res, indent=1))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
