"""Benchmark the learning core.

(a) per-decision latency for one robot: ``Agent.decide_robot`` (ensemble + Q + gate), obs_dim 51,
    default nets (K=5 x 2x256, Q 2 heads x 2x256); median and p99 over ``--calls`` calls. Also
    ``decide_human``, and the same forward pass in torch (inference_mode) for comparison.
(b) ensemble training: the batched network (one optimizer) vs a Python loop over K separate
    nets, same synthetic data (2,700 x 51 -> 5), same steps per member; interleaved repeats,
    median time per step and the speed ratio. The loop runs with the same fused Adam and with
    torch's default Adam (as the authors' code).

    .venv/bin/python bench/bench_learning.py [--threads 1] [--calls 2000] [--steps 300] [--reps 3]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from thrifty_core.learning import Agent, EnsembleConfig, EnsemblePolicy, LoopEnsemble, QConfig, Transitions


def _latency(fn, calls: int) -> tuple[float, float]:
    for _ in range(min(200, calls)):
        fn()
    ts = np.empty(calls)
    for i in range(calls):
        t = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - t
    return float(np.median(ts) * 1e3), float(np.percentile(ts, 99) * 1e3)


def bench_decisions(calls: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((600, 51))
    act = np.tanh(obs[:, :5])
    agent = Agent(
        algorithm="thrifty", ensemble=EnsembleConfig(epochs=1, steps_per_epoch=50), q=QConfig(steps=50)
    )
    agent.fit_initial(obs, act)
    agent.fit_q(Transitions.from_trajectory(obs[:201], act[:200], success=True))
    probes = rng.standard_normal((calls, 51))
    it = iter(range(10**9))

    def robot() -> None:
        agent.decide_robot(probes[next(it) % calls])

    def human() -> None:
        i = next(it) % calls
        agent.decide_human(probes[i], act[i % 600])

    out = {}
    out["decide_robot_median_ms"], out["decide_robot_p99_ms"] = _latency(robot, calls)
    agent.new_iteration()
    out["decide_human_median_ms"], out["decide_human_p99_ms"] = _latency(human, calls)
    # the same forward pass in torch, for comparison with the numpy inference path
    pnet, qnet = agent.policy.net, agent.q.net

    def torch_path() -> None:
        with torch.inference_mode():
            x = torch.as_tensor(probes[next(it) % calls], dtype=torch.float32)[None]
            m = pnet(x)
            a = m.mean(0)
            _ = m.var(0, unbiased=False).mean(-1)
            _ = qnet(torch.cat([x, a], -1)).min(0).values

    out["torch_forward_median_ms"], out["torch_forward_p99_ms"] = _latency(torch_path, calls)
    return out


def bench_training(steps: int, reps: int) -> dict[str, float]:
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((2700, 51)).astype(np.float32)
    act = np.tanh(obs[:, :5] + 0.3 * obs[:, 5:10])
    cfg = EnsembleConfig()
    batched = EnsemblePolicy(51, 5, cfg, rng)
    loop_fused = LoopEnsemble(51, 5, cfg, seed=0, fused_adam=True)
    loop_default = LoopEnsemble(51, 5, cfg, seed=0, fused_adam=False)
    batched.fit(obs, act, rng, steps=20)  # warm-up (allocations, kernels)
    loop_fused.fit(obs, act, rng, steps=5)
    times: dict[str, list[float]] = {"batched": [], "loop_fused": [], "loop_default": []}
    for _ in range(reps):
        for name, fit in (
            ("batched", lambda: batched.fit(obs, act, rng, steps=steps)),
            ("loop_fused", lambda: loop_fused.fit(obs, act, rng, steps=steps)),
            ("loop_default", lambda: loop_default.fit(obs, act, rng, steps=steps)),
        ):
            t = time.perf_counter()
            fit()
            times[name].append((time.perf_counter() - t) / steps * 1e3)
    med = {k: float(np.median(v)) for k, v in times.items()}
    ratios_fused = [lf / b for lf, b in zip(times["loop_fused"], times["batched"])]
    ratios_default = [ld / b for ld, b in zip(times["loop_default"], times["batched"])]
    return {
        "batched_ms_per_step": med["batched"],
        "loop_fused_ms_per_step": med["loop_fused"],
        "loop_default_ms_per_step": med["loop_default"],
        "ratio_vs_loop_fused_median": float(np.median(ratios_fused)),
        "ratio_vs_loop_default_median": float(np.median(ratios_default)),
        "ratios_vs_loop_fused": [round(r, 3) for r in ratios_fused],
        "ratios_vs_loop_default": [round(r, 3) for r in ratios_default],
        "full_fit_seconds_estimate": med["batched"] * cfg.total_steps / 1e3,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as the app)")
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=300, help="training steps per member per repeat")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--json", help="also write the results to this file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    res: dict[str, object] = {
        "torch": torch.__version__,
        "numpy": np.__version__,
        "threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
    }
    res["decisions"] = bench_decisions(args.calls)
    res["training"] = bench_training(args.steps, args.reps)
    print(json.dumps(res, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
