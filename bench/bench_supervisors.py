"""Benchmark the scripted supervisors: success rate, episode length and speed over seeded episodes.

Examples::

    nice -n 5 .venv/bin/python bench/bench_supervisors.py --task peg --episodes 100
    nice -n 5 .venv/bin/python bench/bench_supervisors.py --task peg --mode continuous \\
        --action-scale 2.0 --noise-std 0.02
    nice -n 5 .venv/bin/python bench/bench_supervisors.py --task all --mode all --episodes 10

Episode ``i`` uses ``task.reset(seed=seed_start + i)``; the supervisor acts alone until success
or the horizon. ``--json PATH`` also writes the per-episode results.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from thrifty_core.errors import ThriftyError
from thrifty_core.supervisors import SUPERVISOR_MODES, make_supervisor, tilt_degrees
from thrifty_core.tasks import TASK_NAMES, make_task


def run_config(
    task_name: str,
    mode: str,
    episodes: int,
    seed_start: int,
    action_scale: float,
    noise_std: float,
    horizon: int | None,
    verbose: bool,
    physics: str = "lite",
) -> dict:
    task = make_task(
        task_name, action_scale=action_scale, noise_std=noise_std, horizon=horizon, physics=physics
    )
    sup = make_supervisor(task.spec, mode=mode)
    rows = []
    t_start = time.perf_counter()
    try:
        for i in range(episodes):
            seed = seed_start + i
            obs = task.reset(seed=seed)
            sup.reset()
            success = False
            phases: Counter[str] = Counter()
            no_press = 0
            quat = task.spec.obs_slices()["robot0_eef_quat"]
            max_tilt = tilt_degrees(obs[quat])
            t0 = time.perf_counter()
            while True:
                action = sup.act(obs)
                phases[sup.phase] += 1
                if mode == "keys" and sup.last_key is None:
                    no_press += 1
                obs, success, done, info = task.step(action)
                max_tilt = max(max_tilt, tilt_degrees(obs[quat]))
                if done:
                    break
            row = {
                "seed": seed,
                "success": bool(success),
                "steps": int(info["t"]),
                "seconds": time.perf_counter() - t0,
                "last_phase": sup.phase,
                "phases": dict(phases),
                "no_press_steps": no_press,
                "max_tilt_deg": max_tilt,
            }
            rows.append(row)
            if verbose or not success:
                print(
                    f"  {task_name}/{mode} seed {seed}: success={success} steps={row['steps']} "
                    f"last phase={sup.phase} max tilt {max_tilt:.1f} deg ({row['seconds']:.1f} s)",
                    flush=True,
                )
    finally:
        task.close()
    wall = time.perf_counter() - t_start
    steps = np.array([r["steps"] for r in rows], dtype=float)
    ok = np.array([r["success"] for r in rows])
    ok_steps = steps[ok] if ok.any() else np.array([np.nan])
    return {
        "task": task_name,
        "mode": mode,
        "episodes": episodes,
        "seed_start": seed_start,
        "action_scale": action_scale,
        "noise_std": noise_std,
        "horizon": task.spec.horizon,
        "success_rate": float(ok.mean()) if rows else float("nan"),
        "mean_steps": float(steps.mean()),
        "std_steps": float(steps.std()),
        "mean_steps_success": float(np.nanmean(ok_steps)),
        "std_steps_success": float(np.nanstd(ok_steps)),
        "env_steps": int(steps.sum()),
        "wall_seconds": wall,
        "env_steps_per_second": float(steps.sum() / wall) if wall > 0 else float("nan"),
        "failed_seeds": [r["seed"] for r in rows if not r["success"]],
        "no_press_steps": int(sum(r["no_press_steps"] for r in rows)),
        "max_tilt_deg": float(max(r["max_tilt_deg"] for r in rows)),
        "mean_max_tilt_deg": float(np.mean([r["max_tilt_deg"] for r in rows])),
        "per_episode": rows,
    }


def summary_line(res: dict) -> str:
    return (
        f"{res['task']:5s} {res['mode']:10s} scale={res['action_scale']:g} "
        f"noise={res['noise_std']:g}: success {res['success_rate'] * 100:.1f}% "
        f"({round(res['success_rate'] * res['episodes'])}/{res['episodes']}), "
        f"steps {res['mean_steps']:.1f} +- {res['std_steps']:.1f} "
        f"(successful: {res['mean_steps_success']:.1f} +- {res['std_steps_success']:.1f}), "
        f"{res['wall_seconds']:.0f} s wall, {res['env_steps_per_second']:.2f} env steps/s, "
        f"gripper tilt max {res['max_tilt_deg']:.1f} deg "
        f"(episode mean {res['mean_max_tilt_deg']:.1f}), "
        f"failed seeds {res['failed_seeds']}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", choices=[*TASK_NAMES, "all"], default="peg")
    ap.add_argument("--mode", choices=[*SUPERVISOR_MODES, "all"], default="continuous")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--action-scale", type=float, default=1.0)
    ap.add_argument("--noise-std", type=float, default=0.0)
    ap.add_argument("--horizon", type=int, default=None, help="default: the task's (175)")
    ap.add_argument("--json", type=Path, default=None, help="write all results here")
    ap.add_argument("--verbose", action="store_true", help="print every episode")
    ap.add_argument("--physics", choices=["lite", "classic"], default="lite", help="robosuite's lite_physics")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    tasks = TASK_NAMES if args.task == "all" else (args.task,)
    modes = SUPERVISOR_MODES if args.mode == "all" else (args.mode,)
    results = []
    for task_name in tasks:
        for mode in modes:
            try:
                res = run_config(
                    task_name,
                    mode,
                    args.episodes,
                    args.seed_start,
                    args.action_scale,
                    args.noise_std,
                    args.horizon,
                    args.verbose,
                    physics=args.physics,
                )
            except ThriftyError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
            results.append(res)
            print(summary_line(res), flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=args.json.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump({"command": sys.argv, "results": results}, fh, indent=1)
        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
