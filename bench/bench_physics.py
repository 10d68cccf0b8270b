"""Physics modes side by side, in one run: robosuite's ``lite_physics`` (our default) against
``classic`` stepping, and both against raw ``mj_step`` on the same MuJoCo model.

(a) speed: robosuite control steps/s (``env.step`` with random 7-D OSC actions, 25 MuJoCo
    substeps each at 20 Hz / 2 ms) in lite and classic mode, and the raw ``mj_step`` rate on a
    copy of the same model and state (control steps/s = substeps/s / 25: the limit robosuite's
    Python side could reach). Interleaved in rounds so machine load hits every variant alike;
    the output is ratios.
(b) the scripted supervisors (bench/bench_supervisors.py) over the same seeded episodes in
    both modes: success, steps, and whether every episode's outcome is the same.

    nice -n 5 .venv/bin/python bench/bench_physics.py --episodes 20 --json bench/results/physics.json
    nice -n 5 .venv/bin/python bench/bench_physics.py --episodes 100    # the full comparison
    .venv/bin/python bench/bench_physics.py --episodes 0                # (a) only
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

MODES = ("lite", "classic")


def speed(task_name: str, rounds: int, steps: int) -> dict:
    import mujoco

    from thrifty_core.tasks import make_task

    step = mujoco.mj_step
    # robosuite's own controller in both modes: this compares physics stepping alone
    tasks = {m: make_task(task_name, physics=m, fast_control=False) for m in MODES}
    try:
        env = tasks["lite"].env
        substeps = int(round(env.control_timestep / env.model_timestep))
        rng = np.random.default_rng(0)
        actions = np.clip(rng.normal(0, 0.5, (steps, 7)), -1, 1)
        t = {m: 0.0 for m in (*MODES, "mj_step")}
        for r in range(rounds):
            for m in MODES:
                tasks[m].reset(seed=r)
                e = tasks[m].env
                t0 = time.perf_counter()
                for a in actions:
                    e.step(a)
                t[m] += time.perf_counter() - t0
            model = tasks["lite"].model
            data = copy.copy(tasks["lite"].data)  # the same model, the state robosuite left
            t0 = time.perf_counter()
            for _ in range(steps * substeps):
                step(model, data)
            t["mj_step"] += time.perf_counter() - t0
    finally:
        for task in tasks.values():
            task.close()
    n = rounds * steps
    rate = {m: n / t[m] for m in t}  # control steps/s; mj_step's: substeps/s / substeps
    return {
        "task": task_name,
        "rounds": rounds,
        "control_steps_per_round": steps,
        "substeps": substeps,
        "control_steps_per_s": {m: round(v, 1) for m, v in rate.items()},
        "mj_step_substeps_per_s": round(rate["mj_step"] * substeps),
        "ratio_lite_over_classic": round(rate["lite"] / rate["classic"], 3),
        "fraction_of_mj_step_limit": {m: round(rate[m] / rate["mj_step"], 3) for m in MODES},
    }


def supervisors(task_name: str, mode: str, episodes: int, seed_start: int) -> dict:
    from bench_supervisors import run_config

    res = {}
    for physics in MODES:
        r = run_config(task_name, mode, episodes, seed_start, 1.0, 0.0, None, False, physics=physics)
        res[physics] = {
            k: r[k]
            for k in (
                "success_rate",
                "mean_steps",
                "mean_steps_success",
                "failed_seeds",
                "wall_seconds",
                "env_steps_per_second",
            )
        }
        res[physics]["outcomes"] = [(e["success"], e["steps"]) for e in r["per_episode"]]
    same = res["lite"]["outcomes"] == res["classic"]["outcomes"]
    for physics in MODES:
        res[physics].pop("outcomes")
    return {
        "task": task_name,
        "mode": mode,
        "episodes": episodes,
        "seed_start": seed_start,
        "identical_outcomes": same,
        **res,
        "wall_ratio_lite_over_classic": round(
            res["lite"]["wall_seconds"] / res["classic"]["wall_seconds"], 3
        ),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=60, help="control steps per round and mode")
    ap.add_argument(
        "--episodes", type=int, default=20, help="supervisor episodes per config and mode (0: skip)"
    )
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--tasks", nargs="+", default=["peg", "stack"], choices=["peg", "stack"])
    ap.add_argument("--modes", nargs="+", default=["continuous", "keys"], choices=["continuous", "keys"])
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    out = {
        "command": " ".join(sys.argv),
        "cpu_count": os.cpu_count(),
        "load_average_at_start": os.getloadavg(),
        "speed": [],
        "supervisors": [],
    }
    for task in args.tasks if args.rounds > 0 else ():  # --rounds 0: skip the speed part
        s = speed(task, args.rounds, args.steps)
        out["speed"].append(s)
        print(
            f"{task}: control steps/s lite {s['control_steps_per_s']['lite']}, classic "
            f"{s['control_steps_per_s']['classic']} (lite/classic {s['ratio_lite_over_classic']}x); "
            f"raw mj_step {s['mj_step_substeps_per_s']} substeps/s = {s['control_steps_per_s']['mj_step']} "
            f"control steps/s; fraction of that limit: lite {s['fraction_of_mj_step_limit']['lite']}, "
            f"classic {s['fraction_of_mj_step_limit']['classic']}",
            flush=True,
        )
    if args.episodes > 0:
        for task in args.tasks:
            for mode in args.modes:
                r = supervisors(task, mode, args.episodes, args.seed_start)
                out["supervisors"].append(r)
                print(
                    f"{task}/{mode}, {args.episodes} episodes: success lite {r['lite']['success_rate']:.2f} "
                    f"classic {r['classic']['success_rate']:.2f}; mean steps lite {r['lite']['mean_steps']:.1f} "
                    f"classic {r['classic']['mean_steps']:.1f}; identical outcomes: {r['identical_outcomes']}; "
                    f"wall lite/classic {r['wall_ratio_lite_over_classic']}",
                    flush=True,
                )
    out["load_average_at_end"] = os.getloadavg()
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=args.json.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(out, fh, indent=1)
        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
