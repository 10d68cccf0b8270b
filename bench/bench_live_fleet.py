"""A live condition at fleet scale (issue 14): N robots x M operators in real time.

The app's own live path without the page: :class:`app.live.LiveCondition` (the fleet, its
realtime driver, N simulator worker processes, the robot-gated policy, FIFO over M operators)
at speed 1, the viewer's pose streaming (a viser server, one :class:`app.scene.FleetScene` of N
robots, the shared-memory poses read at 20 Hz as app/ui_loop.py does), and M scripted operators
(the task's scripted supervisor, acting like the simulated participant's timing: the first
action ``--reaction-s`` after the robot is served, then one ``--key-interval-s`` after each
step). Two windows of ``--seconds`` each: no page attached, then (``--page``) one headless
Chromium page on the viser server, rendering the scene (software WebGL on a machine without a
GPU). Per window: the real-time factor (fleet steps x the nominal step / wall time, the app's
definition), pose updates/s (frames in which some body moved), the median and p95 of one
scene update, control steps/s, the mean number of robots stepping on their own, the human
actions per operator, and the load average before and after.

    .venv/bin/python bench/bench_live_fleet.py --robots 10 --operators 2 --seconds 60 --page \
        [--checkpoint DIR] [--json bench/results/live_fleet_n10_m2.json]

Without ``--checkpoint`` the robot policy is fleet-bench's small ThriftyDAgger agent (prepared
once from scripted demos and cached in ``--cache``, app/fleet_bench.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PORT = 8097
STREAM_HZ = 20.0


def start_workers(task: str, n: int, options: dict[str, Any]) -> list[Any]:
    """``n`` workers, one wave per core (robot 0 also sends its MjModel, for the scene)."""
    from thrifty_core.fleet.workers import start_robots

    return start_robots(task, n, options, wave=max(1, os.cpu_count() or 1))


class Operators:
    """M scripted operators on the driver: each acts on the robot it holds (the allocator's
    choice), ``reaction_s`` after it was given the robot, then ``key_interval_s`` after each
    of its steps has finished."""

    def __init__(self, cond: Any, supervisor: Any, reaction_s: float, key_interval_s: float) -> None:
        self.cond = cond
        self.make_supervisor = supervisor
        self.reaction_s = reaction_s
        self.key_interval_s = key_interval_s
        m = cond.fleet.operators
        self.robot: list[int | None] = [None] * m
        self.next_at = [0.0] * m
        self.actions = [0] * m
        self.served: list[set[int]] = [set() for _ in range(m)]
        self.supervisors: dict[int, tuple[int, Any]] = {}  # robot -> (episode, supervisor)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="operators", daemon=True)

    def start(self) -> Operators:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def _act(self, op: int, robot: int):
        from thrifty_core.fleet import Mode

        def apply(fleet: Any):
            r = fleet.robots[robot]
            if (
                fleet.robot_of(op) != robot
                or r.mode is not Mode.HUMAN
                or r.busy
                or r.pending
                or r.obs is None
            ):
                return []
            ep, sup = self.supervisors.get(robot, (-1, None))
            if sup is None or ep != r.episode:
                sup = self.make_supervisor()
                sup.reset()
                self.supervisors[robot] = (r.episode, sup)
            cmds, outcome = fleet.human_action(robot, sup.act(r.obs), operator=op)
            if cmds:
                self.actions[op] += 1
            return cmds

        return apply

    def _run(self) -> None:
        from thrifty_core.fleet import Mode

        driver = self.cond.driver
        while not self._stop.wait(0.01):
            now = time.monotonic()
            todo = []
            with driver.lock:
                fleet = self.cond.fleet
                for op in range(len(self.robot)):
                    robot = fleet.robot_of(op)
                    if robot != self.robot[op]:
                        self.robot[op] = robot
                        self.next_at[op] = now + self.reaction_s
                        if robot is not None:
                            self.served[op].add(robot)
                    if robot is None:
                        continue
                    r = fleet.robots[robot]
                    if r.mode is not Mode.HUMAN or r.obs is None:
                        continue
                    if r.busy or r.pending:
                        self.next_at[op] = max(self.next_at[op], now + self.key_interval_s)
                        continue
                    if now >= self.next_at[op]:
                        self.next_at[op] = now + self.key_interval_s
                        todo.append((op, robot))
            for op, robot in todo:
                driver.submit(self._act(op, robot))


def measure(cond: Any, scene: Any, readers: list[Any], seconds: float) -> dict[str, Any]:
    """Stream poses at 20 Hz for ``seconds`` while the condition runs; the window's figures."""
    from thrifty_core.fleet import Mode

    fleet, driver = cond.fleet, cond.driver
    load0 = os.getloadavg()
    with driver.lock:
        s0, c0 = fleet.fleet_step, driver.stats.control_steps
        h0, a0 = fleet.counters.human_actions, fleet.counters.robot_actions
        succ0 = fleet.counters.robot_successes
    t0 = time.perf_counter()
    next_at = t0
    updates, ms, autonomous, waiting = 0, [], [], []
    while time.perf_counter() - t0 < seconds:
        datas = [p if p.refresh() else None for p in readers]
        if any(d is not None for d in datas):
            ms.append(1000 * scene.update(datas))
            updates += 1
        with driver.lock:
            modes = [r.mode for r in fleet.robots]
        autonomous.append(sum(m is Mode.AUTONOMOUS for m in modes))
        waiting.append(sum(m is Mode.WAITING for m in modes))
        next_at += 1.0 / STREAM_HZ
        delay = next_at - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    wall = time.perf_counter() - t0
    with driver.lock:
        steps = fleet.fleet_step - s0
        ctrl = driver.stats.control_steps - c0
        human = fleet.counters.human_actions - h0
        robot_actions = fleet.counters.robot_actions - a0
        successes = fleet.counters.robot_successes - succ0
    nominal = cond.nominal_step_s
    return {
        "wall_s": round(wall, 2),
        "fleet_steps": steps,
        "realtime_factor": round(steps * nominal / wall, 3),
        "pose_updates_per_s": round(updates / wall, 2),
        "scene_update_ms_median": round(statistics.median(ms), 2) if ms else None,
        "scene_update_ms_p95": round(float(np.percentile(ms, 95)), 2) if ms else None,
        "control_steps_per_s": round(ctrl / wall, 1),
        "robot_env_steps": robot_actions,
        "human_env_steps": human,
        "successes": successes,
        "mean_robots_autonomous": round(statistics.fmean(autonomous), 2),
        "mean_robots_waiting": round(statistics.fmean(waiting), 2),
        "loadavg_before": [round(x, 2) for x in load0],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
    }


def attach_page(port: int) -> tuple[Any, Any, Any]:
    """One headless Chromium page on the viser server (the app's page flags and viewport)."""
    from playwright.sync_api import sync_playwright

    from app.bot import CHROMIUM_ARGS, VIEWPORT

    exe = shutil.which("chromium")
    if exe is None:
        raise SystemExit("--page needs chromium on PATH")
    pw = sync_playwright().start()
    browser: Any = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(f"http://127.0.0.1:{port}/", wait_until="load", timeout=120_000)
    page.wait_for_selector("canvas", timeout=120_000)
    page.evaluate("window.__frames = 0; (function f() { window.__frames++; requestAnimationFrame(f); })()")
    return pw, browser, page


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--operators", type=int, default=2)
    ap.add_argument("--allocation", default="fifo")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--warmup-s", type=float, default=10.0, help="run this long before the first window")
    ap.add_argument("--page", action="store_true", help="a second window with one Chromium page attached")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument(
        "--reaction-s", type=float, default=2.0, help="served -> first action (the person model's ~2 s)"
    )
    ap.add_argument("--key-interval-s", type=float, default=0.28, help="step done -> next action (KLM K)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import viser

    from app.fleet_bench import STUDY_TASK_OPTIONS, prepare_small_agent
    from app.live import LiveCondition
    from app.scene import PEG_TASK_COLORS, FleetScene, SceneOptions
    from app.ui_loop import PoseReader
    from thrifty_core.events import Emitter, ListSink
    from thrifty_core.learning.checkpoint import load_agent
    from thrifty_core.supervisors import default_spec, make_supervisor

    ckpt = args.checkpoint or prepare_small_agent("peg", 0, args.cache, print)
    agent = load_agent(ckpt)
    t0 = time.perf_counter()
    robots = start_workers("peg", args.robots, dict(STUDY_TASK_OPTIONS))
    ready_s = time.perf_counter() - t0
    print(f"{args.robots} workers ready in {ready_s:.1f} s", flush=True)
    res: dict[str, Any] = {
        "robots": args.robots,
        "operators": args.operators,
        "allocation": args.allocation,
        "seconds": args.seconds,
        "checkpoint": str(ckpt),
        "reaction_s": args.reaction_s,
        "key_interval_s": args.key_interval_s,
        "workers_ready_s": round(ready_s, 1),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    server = viser.ViserServer(host="127.0.0.1", port=PORT, verbose=False)
    sink = ListSink()
    cond = None
    ops = None
    page_handles = None
    try:
        t1 = time.perf_counter()
        scene = FleetScene(
            server, [robots[0].model] * args.robots, options=SceneOptions(color_overrides=PEG_TASK_COLORS)
        )
        res["scene_build_s"] = round(time.perf_counter() - t1, 2)
        readers = [PoseReader(r) for r in robots]
        spec = default_spec("peg", action_scale=float(STUDY_TASK_OPTIONS["action_scale"]))
        cond = LiveCondition(
            name="bench-live-fleet",
            algorithm="thrifty",
            agent=agent,
            robots=robots,
            emitter=Emitter(sink),
            steps=10**6,
            speed=1.0,
            operators=args.operators,
            allocation=args.allocation,
        )
        cond.start()
        ops = Operators(cond, lambda: make_supervisor(spec), args.reaction_s, args.key_interval_s).start()
        time.sleep(args.warmup_s)
        res["no_page"] = measure(cond, scene, readers, args.seconds)
        print("no page:", res["no_page"], flush=True)
        if args.page:
            t2 = time.perf_counter()
            page_handles = attach_page(PORT)
            res["page_load_s"] = round(time.perf_counter() - t2, 1)
            page = page_handles[2]
            f0 = page.evaluate("window.__frames")
            res["one_page"] = measure(cond, scene, readers, args.seconds)
            res["one_page"]["page_frames_per_s"] = round(
                (page.evaluate("window.__frames") - f0) / res["one_page"]["wall_s"], 1
            )
            print("one page:", res["one_page"], flush=True)
        ops.stop()
        ops_stats = {
            "human_actions_by_operator": list(ops.actions),
            "robots_served_by_operator": [sorted(s) for s in ops.served],
        }
        res.update(ops_stats)
        ops_seen = {e.data.get("operator") for e in sink.events if e.type == "help_served"}
        served_ops = sorted(int(o) for o in ops_seen if o is not None)
        res["operators_in_help_served_events"] = served_ops
        snap = cond.snapshot()
        res["condition_realtime_factor"] = snap.realtime_factor
        res["condition_fleet_steps"] = snap.fleet_step
    finally:
        if ops is not None:
            ops.stop()
        if page_handles is not None:
            pw, browser, _ = page_handles
            browser.close()
            pw.stop()
        if cond is not None:
            cond.stop()
            cond.wait(20)
        server.stop()
        for r in robots:
            r.close()
    print(json.dumps(res, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
