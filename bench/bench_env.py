"""Our task's env step rate next to bare robosuite stepping the same env, in one run.

One env step = 1 command + 10 settle control steps. "bare" calls robosuite's env.step 11 times
with the same 7-D actions; "task" calls PegInsertionTask.step (validation, 5->7 mapping, the
51-D observation by key, the success check). Interleaved in rounds so load affects both alike.

    .venv/bin/python bench/bench_env.py --task peg --rounds 5 --steps 20
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="peg")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from thrifty_core.tasks import make_task, to_robosuite_action

    task = make_task(args.task, fast_control=False)  # bare = robosuite's own controller
    env = task.env
    rng = np.random.default_rng(0)
    actions = np.clip(rng.normal(0, 0.5, (args.steps, 5)), -1, 1)
    t_bare = t_task = 0.0
    for r in range(args.rounds):
        env.reset()
        t0 = time.perf_counter()
        for a in actions:
            a7 = to_robosuite_action(a)
            env.step(a7)
            hold = np.zeros(7)
            hold[6] = a7[6]
            for _ in range(10):
                env.step(hold)
        t_bare += time.perf_counter() - t0
        task.reset(seed=r)
        t0 = time.perf_counter()
        for a in actions:
            task.step(a)
        t_task += time.perf_counter() - t0
    n = args.rounds * args.steps
    res = {
        "task": args.task,
        "env_steps": n,
        "bare_env_steps_per_s": n / t_bare,
        "task_env_steps_per_s": n / t_task,
        "ratio_task_over_bare": t_bare / t_task,
        "bare_control_steps_per_s": 11 * n / t_bare,
    }
    print(json.dumps(res, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
