"""Benchmark the viser scene streaming of app/scene.py.

Measures, for N peg-task robots in one viser server:

* geometry per scene: raw visual vertices/faces in the model vs what is sent after welding and
  vertex-clustering decimation, and the build time;
* ``FleetScene.update`` cost (ms per update, median / p95) with every moving body changed, and
  with the robots at rest (nothing to send);
* the CPU share of a steady 20 Hz update loop (this process, all threads: includes viser's
  event loop serialising and sending to the connected page when ``--browser`` is given).

Poses are varied without physics (random joint offsets + ``mj_kinematics`` on spare MjData
objects, prepared before timing) so the numbers are the viewer's cost only.

Run: ``nice -n 5 .venv/bin/python bench/bench_scene.py --browser`` (add ``--json out.json``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--updates", type=int, default=300, help="timed back-to-back updates")
    ap.add_argument("--rate", type=float, default=20.0, help="steady loop rate (Hz)")
    ap.add_argument("--seconds", type=float, default=5.0, help="steady loop duration")
    ap.add_argument("--browser", action="store_true", help="attach a headless Chromium page")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args()

    import mujoco
    import viser

    from app.scene import PEG_TASK_COLORS, FleetScene, SceneOptions
    from thrifty_core.tasks import make_task

    t0 = time.perf_counter()
    tasks = [make_task("peg", seed=i) for i in range(args.robots)]
    for i, t in enumerate(tasks):
        t.reset(seed=i)
    t_tasks = time.perf_counter() - t0

    port = _free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    t0 = time.perf_counter()
    fleet = FleetScene(
        server,
        [t.model for t in tasks],
        options=SceneOptions(color_overrides=PEG_TASK_COLORS),
        datas=[t.data for t in tasks],
    )
    t_build = time.perf_counter() - t0
    fleet.set_initial_camera()
    per_scene = fleet.robots[0].stats

    # Prepared pose variations: K spare MjData per robot.
    rng = np.random.default_rng(0)
    k = 40
    variants: list[list[object]] = []
    for t in tasks:
        m = t.model
        hinge = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] in (2, 3)]
        free = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] == 0]
        row = []
        for _ in range(k):
            d = mujoco.MjData(m)
            d.qpos[:] = t.data.qpos
            d.qpos[hinge] += rng.normal(0.0, 0.05, len(hinge))  # arm and gripper joints
            for a in free:  # nuts: shift position, keep the quaternion
                d.qpos[a : a + 3] += rng.normal(0.0, 0.01, 3)
            mujoco.mj_kinematics(m, d)
            row.append(d)
        variants.append(row)

    pw = browser = page = None
    if args.browser:
        from playwright.sync_api import sync_playwright

        pw = sync_playwright().start()
        browser = pw.chromium.launch(
            executable_path=shutil.which("chromium"),
            args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"],
        )  # fmt: skip
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        page.goto(f"http://127.0.0.1:{port}/")
        page.wait_for_selector("text=Connected", timeout=60000)
        time.sleep(3.0)  # let the meshes arrive

    # Back-to-back updates, in blocks alternating the scene's pose writer (viser internals, the
    # app's path) with viser's public setters (the baseline, same run: a ratio, not a timing).
    writers = [(r._poses, r._poses._impls) for r in fleet.robots]
    times: list[float] = []
    public: list[float] = []
    block = max(1, args.updates // 6)
    i = 0
    while len(times) < args.updates:
        for use_public in (False, True):
            for w, impls in writers:
                w._impls = None if use_public else impls
            for _ in range(block):
                dt = fleet.update([variants[r][i % k] for r in range(args.robots)])
                (public if use_public else times).append(dt)
                i += 1
    for w, impls in writers:
        w._impls = impls
    times_ms = sorted(1000.0 * x for x in times)
    public_median = statistics.median(1000.0 * x for x in public)
    median = statistics.median(times_ms)
    p95 = times_ms[int(0.95 * (len(times_ms) - 1))]
    # Robots at rest: the same poses again (nothing to send).
    at_rest = [variants[r][0] for r in range(args.robots)]
    fleet.update(at_rest)
    rest_ms = sorted(1000.0 * fleet.update(at_rest) for _ in range(args.updates))

    # Steady loop at --rate Hz: CPU share of this process (all threads).
    period = 1.0 / args.rate
    n = int(args.seconds * args.rate)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    late = 0
    next_t = wall0
    for i in range(n):
        fleet.update([variants[r][i % k] for r in range(args.robots)])
        next_t += period
        delay = next_t - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        else:
            late += 1
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0

    result = {
        "robots": args.robots,
        "browser_attached": bool(args.browser),
        "task_creation_s": round(t_tasks, 2),
        "scene_build_s": round(t_build, 2),
        "per_scene": {
            "visual_geoms": per_scene.geoms,
            "mesh_nodes": per_scene.meshes,
            "body_frames": per_scene.bodies,
            "moving_frames": per_scene.moving_bodies,
            "vertices_raw": per_scene.vertices_raw,
            "faces_raw": per_scene.faces_raw,
            "vertices_sent": per_scene.vertices_sent,
            "faces_sent": per_scene.faces_sent,
        },
        "update_ms": {"median": round(median, 3), "p95": round(p95, 3), "n": args.updates},
        "update_ms_public_setters": {"median": round(public_median, 3), "n": len(public)},
        "public_setters_over_app_path": round(public_median / median, 2),
        "max_update_rate_hz": round(1000.0 / median, 1),
        "update_at_rest_ms": {"median": round(statistics.median(rest_ms), 3)},
        "steady_loop": {
            "rate_hz": args.rate,
            "seconds": round(wall, 2),
            "cpu_percent_of_one_core": round(100.0 * cpu / wall, 1),
            "late_ticks": late,
        },
    }
    print(json.dumps(result, indent=2))
    if args.json is not None:
        tmp = args.json.with_suffix(args.json.suffix + ".tmp")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(args.json)

    if browser is not None:
        browser.close()
    if pw is not None:
        pw.stop()
    server.stop()
    for t in tasks:
        t.close()


if __name__ == "__main__":
    main()
