"""robosuite's controller against our fast path (thrifty_core/tasks/fast_control.py), in one run.

(a) speed: env steps/s of the same task (1 command + 10 settle control steps, 25 MuJoCo
    substeps each) with ``fast_control=False`` (robosuite's ``robot.control`` on every substep)
    and the default fast path, interleaved in rounds so machine load hits both alike; the
    output is the ratio. Random 5-D actions, gripper toggled every 4 steps.
(b) exactness on whole episodes: the scripted key-press supervisor drives a stock and a fast
    task side by side from the same seeds (the stock task's observation picks the action);
    every env step compares the full state (qpos, qvel, gripper ramp, warm start) and the
    observation bit for bit. This exercises grasping, carrying and insertion/stacking, which
    random actions rarely reach.

    nice -n 5 .venv/bin/python bench/bench_fast_control.py --task peg --episodes 5 \\
        --json bench/results/fast_control_peg.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def speed(task_name: str, rounds: int, steps: int) -> dict:
    from thrifty_core.tasks import make_task

    tasks = {"robosuite": make_task(task_name, fast_control=False), "fast": make_task(task_name)}
    assert tasks["fast"].fast_control and not tasks["robosuite"].fast_control
    rng = np.random.default_rng(0)
    actions = [np.r_[rng.uniform(-1, 1, 4), 1.0 if (i // 4) % 2 == 0 else -1.0] for i in range(steps)]
    elapsed = {name: 0.0 for name in tasks}
    try:
        for r in range(rounds):
            order = list(tasks) if r % 2 == 0 else list(reversed(tasks))
            for name in order:
                task = tasks[name]
                task.reset(seed=r)
                t0 = time.perf_counter()
                for a in actions:
                    task.step(a)
                elapsed[name] += time.perf_counter() - t0
    finally:
        for task in tasks.values():
            task.close()
    n = rounds * steps
    rate = {name: n / elapsed[name] for name in tasks}
    return {
        "env_steps_each": n,
        "env_steps_per_s": {k: round(v, 2) for k, v in rate.items()},
        "fast_over_robosuite": round(rate["fast"] / rate["robosuite"], 3),
    }


def exactness(task_name: str, episodes: int) -> dict:
    from thrifty_core.supervisors import make_supervisor
    from thrifty_core.tasks import make_task

    stock, fast = make_task(task_name, fast_control=False), make_task(task_name)
    sup = make_supervisor(stock.spec, mode="keys")
    compared = 0
    first_difference = None
    successes = 0
    try:
        for ep in range(episodes):
            sup.reset()
            obs, obs_fast = stock.reset(seed=1000 + ep), fast.reset(seed=1000 + ep)
            done = False
            while not done and first_difference is None:
                action = sup.act(obs)
                obs, success, done, _ = stock.step(action)
                obs_fast, success_fast, done_fast, _ = fast.step(action)
                compared += 1
                same = (
                    np.array_equal(obs, obs_fast)
                    and np.array_equal(stock.get_state(), fast.get_state())
                    and (success, done) == (success_fast, done_fast)
                )
                if not same:
                    first_difference = {
                        "episode": ep,
                        "step": stock.t,
                        "max_state_diff": float(np.abs(stock.get_state() - fast.get_state()).max()),
                    }
                successes += int(bool(success))
            print(f"episode {ep}: {stock.t} steps, success {bool(success)}", flush=True)
    finally:
        stock.close()
        fast.close()
    return {
        "episodes": episodes,
        "env_steps_compared": compared,
        "supervisor_successes": successes,
        "all_equal": first_difference is None,
        "first_difference": first_difference,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="peg", choices=("peg", "stack"))
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=20, help="env steps per round and variant")
    ap.add_argument("--episodes", type=int, default=3, help="scripted-supervisor episodes for (b)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    result = {"task": args.task, "speed": speed(args.task, args.rounds, args.steps)}
    print(json.dumps(result["speed"]), flush=True)
    if args.episodes > 0:
        result["exactness"] = exactness(args.task, args.episodes)
        print(json.dumps(result["exactness"]), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result.get("exactness", {}).get("all_equal", True) else 1


if __name__ == "__main__":
    raise SystemExit(main())
