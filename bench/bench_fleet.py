"""Fleet loop speed, in one run (ratios, not absolute numbers; this machine is noisy):

1. bare robosuite: N envs stepped round-robin in one process (control steps/s);
2. the fleet, unpaced (speed 0): N worker processes + the realtime driver + a controller;
   the ratio to (1) is the "fleet throughput >= 0.85x bare" target;
3. the fleet at real time (speed 1) with the viewer's pose streaming (a viser server and the
   FleetScene, 20 Hz): real-time factor per robot and pose updates per second;
4. key -> executed step latency: human keys to a held robot (submit -> first control step);
5. pose update rate while a background retrain (policy fit, 2,500 steps) runs.

    .venv/bin/python bench/bench_fleet.py --seconds 20 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np


class Constant:
    """Never asks; a small fixed action (the policy's cost is not what we measure here)."""

    robot_gated = True

    def __init__(self, ask_robot: int | None = None) -> None:
        self.ask_robot = ask_robot

    def decide_robot(self, obs):
        from thrifty_core.fleet import RobotDecision

        return RobotDecision(False, "ok", np.array([0.0, 0.0, 0.0, 0.0, -1.0]))

    def decide_human(self, obs, a):
        return False, "hold"

    def end_episode(self):
        pass


def bare(n: int, seconds: float) -> float:
    from thrifty_core.tasks import make_task

    tasks = [make_task("peg") for _ in range(n)]
    for t in tasks:
        t.reset(seed=0)
    a7 = np.zeros(7)
    a7[6] = -1
    steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for t in tasks:
            t.env.step(a7)
            steps += 1
    rate = steps / (time.perf_counter() - t0)
    for t in tasks:
        t.close()
    return rate


def fleet_run(robots, seconds: float, speed: float, stream=None):
    from thrifty_core.events import Emitter, ListSink
    from thrifty_core.fleet import Fleet
    from thrifty_core.fleet.realtime import RealtimeDriver

    fleet = Fleet(len(robots), Constant(), Emitter(ListSink()), steps=10**9)
    d = RealtimeDriver(fleet, robots, speed=speed)
    d.start()
    time.sleep(2.0)  # past the resets
    c0, t0 = d.stats.control_steps, time.perf_counter()
    env0 = fleet.counters.robot_actions
    out = {}
    if stream is not None:
        out["stream"] = stream(seconds)
    else:
        time.sleep(seconds)
    el = time.perf_counter() - t0
    ctrl = d.stats.control_steps - c0
    env = fleet.counters.robot_actions - env0
    d.stop()
    d.wait(20)
    spec = robots[0].spec
    out.update(
        control_steps_per_s=ctrl / el,
        realtime_factor_per_robot=(env / len(robots)) * spec.env_step_seconds / el,
    )
    return out


def streamer(robots):
    """The app's pose path: a viser server, FleetScene, 20 Hz reads of the shared poses."""
    import viser

    from app.scene import PEG_TASK_COLORS, FleetScene, SceneOptions
    from app.ui_loop import PoseReader

    server = viser.ViserServer(host="127.0.0.1", port=8099, verbose=False)
    scene = FleetScene(
        server, [robots[0].model] * len(robots), options=SceneOptions(color_overrides=PEG_TASK_COLORS)
    )
    poses = [PoseReader(r) for r in robots]

    def run(seconds: float) -> dict:
        n_updates = 0
        ms = []
        t0 = time.perf_counter()
        next_at = t0
        while time.perf_counter() - t0 < seconds:
            datas = [p if p.refresh() else None for p in poses]
            if any(x is not None for x in datas):
                ms.append(1000 * scene.update(datas))
                n_updates += 1
            next_at += 0.05
            delay = next_at - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        el = time.perf_counter() - t0
        return {
            "pose_updates_per_s": n_updates / el,
            "update_ms_median": statistics.median(ms) if ms else None,
        }

    return server, run


def latency(robots, presses: int = 40) -> dict:
    from thrifty_core.events import Emitter, ListSink
    from thrifty_core.fleet import Fleet
    from thrifty_core.fleet.realtime import RealtimeDriver

    fleet = Fleet(len(robots), Constant(), Emitter(ListSink()), steps=10**9, human_gated=True)
    d = RealtimeDriver(fleet, robots, speed=1.0)
    d.start()
    time.sleep(2.0)
    d.submit(lambda f: f.take_over(0, "bench"))
    time.sleep(1.0)
    for i in range(presses):
        d.key(0, "s" if i % 2 else "w")
        while fleet.robots[0].busy or fleet.robots[0].pending:
            time.sleep(0.005)
        time.sleep(0.05)
    lat = [1000 * (x.t_first_control - x.t_submit) for x in d.stats.human_latency]
    full = [1000 * (x.t_done - x.t_submit) for x in d.stats.human_latency]
    d.stop()
    d.wait(20)
    return {
        "key_to_first_control_ms_median": statistics.median(lat),
        "key_to_first_control_ms_p95": float(np.percentile(lat, 95)),
        "key_to_step_done_ms_median": statistics.median(full),
        "presses": len(lat),
    }


def retrain_load(seconds: float):
    """Start the app's background retrain (a process) and return a joiner."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from app.live import _retrain
    from thrifty_core.learning.agent import Agent, AgentConfig

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2700, 51))
    act = np.tanh(rng.normal(size=(2700, 5)))
    agent = Agent(AgentConfig(algorithm="thrifty"))
    agent.fit_policy(obs[:200], act[:200], steps=10)
    pool = ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"))
    fut = pool.submit(_retrain, agent.to_bytes(), obs, act, 1)
    return pool, fut


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from thrifty_core.fleet.workers import start_robots

    res: dict = {"robots": args.robots}
    res["bare_control_steps_per_s"] = bare(args.robots, args.seconds)
    print("bare robosuite:", round(res["bare_control_steps_per_s"], 1), "control steps/s", flush=True)
    robots = start_robots("peg", args.robots)
    try:
        un = fleet_run(robots, args.seconds, speed=0.0)
        res["fleet_unpaced"] = un
        res["throughput_ratio"] = un["control_steps_per_s"] / res["bare_control_steps_per_s"]
        print("fleet unpaced:", un, "ratio", round(res["throughput_ratio"], 2), flush=True)
        server, stream = streamer(robots)
        rt = fleet_run(robots, args.seconds, speed=1.0, stream=stream)
        res["fleet_realtime_streaming"] = rt
        print("fleet real time + streaming:", rt, flush=True)
        res["latency"] = latency(robots)
        print("latency:", res["latency"], flush=True)
        pool, fut = retrain_load(args.seconds)
        time.sleep(3.0)  # the child imports torch and starts fitting
        busy = fleet_run(robots, args.seconds, speed=1.0, stream=stream)
        res["fleet_realtime_streaming_during_retrain"] = busy
        res["retrain_finished_during_window"] = fut.done()
        print("during retrain:", busy, "retrain done:", fut.done(), flush=True)
        pool.shutdown(wait=True)
        server.stop()
    finally:
        for r in robots:
            r.close()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
