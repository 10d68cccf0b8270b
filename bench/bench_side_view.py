"""Benchmark the teleop view's second viewpoint (app/scene.py ``FleetScene(side_view=True)``).

The side view is one more copy of the robot model in the viser scene, turned so that the teleop
camera sees the served robot from its side, mirroring that robot's poses. Its cost is what the
server sends for it (the served robot's moving bodies once more) and what the browser draws.

Measured, in one run, alternating side view off / on (``--rounds`` of each):

* ``FleetScene.update`` per tick (ms, median) with all robots moving (prepared poses, no
  physics) and robot 1 in the teleop view;
* the CPU share of this process (viser's event loop included) for a steady 20 Hz update loop;
* frames per second the page draws (``requestAnimationFrame`` count; headless Chromium renders
  WebGL in software here, so this is a worst case for the browser).

With ``--offscreen`` it also times the alternative: a server-side MuJoCo offscreen render of a
side camera (``mujoco.Renderer``, ``MUJOCO_GL=egl``, 320x240) per frame, wall and CPU.

Run: ``nice -n 5 .venv/bin/python bench/bench_side_view.py --offscreen --json
bench/results/side_view.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

OFFSCREEN = r"""
import os, time, json
os.environ["MUJOCO_GL"] = "egl"
import numpy as np, mujoco
from thrifty_core.tasks import make_task
t = make_task("peg"); t.reset(seed=0)
r = mujoco.Renderer(t.model, 240, 320)
opt = mujoco.MjvOption(); opt.geomgroup[:] = 0; opt.geomgroup[1] = 1
cam = mujoco.MjvCamera(); cam.type = mujoco.mjtCamera.mjCAMERA_FREE
cam.lookat[:] = (0, 0, 0.9); cam.distance = 1.6; cam.azimuth = 90; cam.elevation = -15
r.update_scene(t.data, cam, scene_option=opt); r.render()
walls = []; c0 = time.process_time()
for _ in range(30):
    w0 = time.perf_counter(); r.update_scene(t.data, cam, scene_option=opt); r.render()
    walls.append(time.perf_counter() - w0)
cpu = (time.process_time() - c0) / 30
print(json.dumps({"wall_ms_median": round(1000 * float(np.median(walls)), 1), "cpu_ms_per_frame": round(1000 * cpu, 1)}))
os._exit(0)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=6.0, help="each measured phase")
    ap.add_argument("--rounds", type=int, default=2, help="off/on pairs")
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--offscreen", action="store_true", help="also time a MuJoCo offscreen render")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import mujoco
    import viser
    from playwright.sync_api import sync_playwright

    from app.scene import PEG_TASK_COLORS, FleetScene, SceneOptions
    from thrifty_core.tasks import make_task

    tasks = [make_task("peg", seed=i) for i in range(3)]
    for i, t in enumerate(tasks):
        t.reset(seed=i)
    port = _free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    fleet = FleetScene(
        server,
        [t.model for t in tasks],
        options=SceneOptions(color_overrides=PEG_TASK_COLORS),
        datas=[t.data for t in tasks],
        side_view=True,
    )
    rng = np.random.default_rng(0)
    k = 40
    variants = []
    for t in tasks:
        m = t.model
        hinge = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] in (2, 3)]
        row = []
        for _ in range(k):
            d = mujoco.MjData(m)
            d.qpos[:] = t.data.qpos
            d.qpos[hinge] += rng.normal(0.0, 0.05, len(hinge))
            mujoco.mj_kinematics(m, d)
            row.append(d)
        variants.append(row)
    for i in (1, 2):  # the teleop view: robot 1 only
        fleet.robots[i].root_frame.visible = False

    pw = sync_playwright().start()
    browser = pw.chromium.launch(
        executable_path=shutil.which("chromium"),
        args=["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run"],
    )
    page = browser.new_page(viewport={"width": 1400, "height": 850})
    page.goto(f"http://127.0.0.1:{port}/")
    page.wait_for_selector("text=Connected", timeout=60000)
    time.sleep(3.0)
    client = next(iter(server.get_clients().values()))
    aspect = float(client.camera.aspect)
    fleet.focus_client(client, 0)
    page.evaluate("window.__frames = 0; (function f(){ window.__frames++; requestAnimationFrame(f); })()")

    def phase(side: bool) -> dict:
        fleet.show_side(0 if side else None, aspect=aspect)
        times, period, n = [], 1.0 / args.rate, int(args.seconds * args.rate)
        f0 = page.evaluate("window.__frames")
        cpu0, wall0 = time.process_time(), time.perf_counter()
        next_t = wall0
        for i in range(n):
            times.append(fleet.update([variants[r][i % k] for r in range(3)]))
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        frames = page.evaluate("window.__frames") - f0
        return {
            "update_ms_median": round(1000 * statistics.median(times), 2),
            "server_cpu_percent_of_one_core": round(100 * cpu / wall, 1),
            "page_fps": round(frames / wall, 1),
        }

    results: dict[str, list[dict]] = {"off": [], "on": []}
    for _ in range(args.rounds):
        results["off"].append(phase(False))
        results["on"].append(phase(True))
    page.screenshot(path="/tmp/bench_side_view.png")
    browser.close()
    pw.stop()
    server.stop()

    def mean(side: str, key: str) -> float:
        return round(statistics.mean(r[key] for r in results[side]), 2)

    out = {
        "phases": results,
        "load_avg_1min": os.getloadavg()[0],
        "summary": {side: {key: mean(side, key) for key in results[side][0]} for side in results},
    }
    if args.offscreen:
        proc = subprocess.run(
            [sys.executable, "-c", OFFSCREEN],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=str(Path(__file__).resolve().parent.parent),
        )
        line = [x for x in proc.stdout.splitlines() if x.startswith("{")]
        out["offscreen_egl_320x240"] = json.loads(line[-1]) if line else {"error": proc.stderr[-500:]}
    print(json.dumps(out, indent=2))
    if args.json is not None:
        tmp = args.json.with_suffix(args.json.suffix + ".tmp")
        tmp.write_text(json.dumps(out, indent=2) + "\n")
        tmp.replace(args.json)
    for t in tasks:
        t.close()


if __name__ == "__main__":
    main()
