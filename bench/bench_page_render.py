"""What one open participant page costs in headless Chromium, by the 3D view's resolution scale.

Headless Chromium here draws WebGL in software (SwiftShader, in its GPU process). The bot and
the browser tests render the view at a lower resolution (viser's own ``?fixedDpr=`` URL
setting, ``app.bot.render_dpr_script``); this measures what that saves. One demo app (three
robots, the tiny preparation of the tests, cached), then for each scale in turn one page at
1280x760:

* the CPU share of Chromium's GPU process and of its renderers over ``--seconds`` s;
* WebGL frames drawn (``gl.clear`` calls, counted by an init script) and draw calls per second;
* seconds from ``goto`` to the page's teleop banner and its key bridge connected;
* the fleet's steps per second meanwhile, and with no page open (the baseline; by default
  nobody is asked for help, the robots keep moving and the page gets pose updates at the UI
  loop's 20 Hz; at ``speed=2`` the fleet clock asks for one step per 0.3 s, an env step being
  a command and its settle steps);
* the canvas's pixel width against its width on the page (without ``fixedDpr`` viser's own
  adaptive resolution may lower it on a slow machine).

``--fps-cap F`` adds the smallest scale with ``requestAnimationFrame`` held to F per second.

The scales are alternated over ``--rounds`` rounds in one run (timings on this machine are noisy:
compare the ratios within one run).

With ``--robots waiting`` every robot asks for help at once and waits (nothing moves: the page
draws on viser's 1 s heartbeat and its short settle windows), as in most browser tests.

Run: ``nice -n 5 .venv/bin/python bench/bench_page_render.py --fps-cap 5 --json
bench/results/page_render.json`` and ``... --robots waiting --json
bench/results/page_render_waiting.json``
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

COUNT = """(() => {
  window.__cnt = {clear: 0, draw: 0};
  for (const C of [window.WebGLRenderingContext, window.WebGL2RenderingContext]) {
    if (!C) continue;
    for (const m of ["drawElements", "drawArrays", "drawElementsInstanced", "drawArraysInstanced"]) {
      const f = C.prototype[m];
      if (f) C.prototype[m] = function (...a) { window.__cnt.draw++; return f.apply(this, a); };
    }
    const c = C.prototype.clear;
    C.prototype.clear = function (...a) { window.__cnt.clear++; return c.apply(this, a); };
  }
})();"""


MOVING = {"delta_h": 1e9, "beta_h": 2.0}  # never asks
WAITING = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": -1.0, "beta_r": -1.0}  # asks, never cedes


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _chromium_cpu() -> dict[str, int]:
    """CPU ticks (utime + stime, 1/100 s) of each Chromium process, by pid, with its type."""
    out = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            raw = Path(f"/proc/{pid}/cmdline").read_bytes()
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        # Chromium rewrites its children's command lines into one space-separated string
        cmd = [a for a in raw.replace(b"\0", b" ").split(b" ") if a]
        if not cmd or b"chrom" not in cmd[0].rsplit(b"/", 1)[-1]:
            continue
        kind = next((a.decode()[7:] for a in cmd if a.startswith(b"--type=")), "browser")
        f = stat[stat.rindex(")") + 2 :].split()
        out[f"{pid}:{kind}"] = int(f[11]) + int(f[12])
    return out


def _share(before: dict[str, int], after: dict[str, int], kind: str, seconds: float) -> float:
    ticks = sum(v - before.get(k, v) for k, v in after.items() if k.split(":", 1)[1] == kind)
    return ticks / 100 / seconds


FPS_CAP = """(() => {
  const raf = window.requestAnimationFrame.bind(window), caf = window.cancelAnimationFrame.bind(window);
  const live = new Map();
  let next = 1;
  window.requestAnimationFrame = (cb) => {
    const id = next++;
    live.set(id, -setTimeout(() => live.set(id, raf((t) => { live.delete(id); cb(t); })), %s));
    return id;
  };
  window.cancelAnimationFrame = (id) => {
    const v = live.get(id);
    live.delete(id);
    if (v < 0) clearTimeout(-v); else if (v !== undefined) caf(v);
  };
})();"""


def measure(app, browser, dpr: float, seconds: float, fps_cap: float | None = None) -> dict:
    from app.bot import render_dpr_script

    page = browser.new_page(viewport={"width": 1280, "height": 760})
    page.add_init_script(COUNT)
    if dpr != 1.0:
        page.add_init_script(render_dpr_script(dpr))
    if fps_cap:
        page.add_init_script(FPS_CAP % round(1000 / fps_cap))
    t0 = time.monotonic()
    page.goto(f"http://127.0.0.1:{app.cfg.port}/", timeout=120_000)
    page.wait_for_selector("[data-testid=teleop-banner]", timeout=120_000)
    end = time.monotonic() + 60
    while not (app.bridge.page(app.participant) and app.bridge.page(app.participant).connected):
        if time.monotonic() > end:
            raise RuntimeError("the page's bridge did not connect")
        time.sleep(0.1)
    ready_s = time.monotonic() - t0
    time.sleep(3.0)
    fleet = app.controller.activity.condition.fleet
    steps0 = fleet.fleet_step
    c0, p0, w0 = page.evaluate("JSON.stringify(window.__cnt)"), _chromium_cpu(), time.monotonic()
    time.sleep(seconds)
    c1, p1, dt = page.evaluate("JSON.stringify(window.__cnt)"), _chromium_cpu(), time.monotonic() - w0
    fleet_steps = fleet.fleet_step - steps0
    width, css = page.evaluate(
        "() => { const c = [...document.querySelectorAll('canvas')].find((c) => c.width > 0);"
        " return [c.width, c.clientWidth]; }"
    )
    page.close()
    a, b = json.loads(c0), json.loads(c1)
    return {
        "dpr": dpr if not fps_cap else f"{dpr} + {fps_cap:g} fps cap",
        "ready_s": round(ready_s, 2),
        "gpu_process_cores": round(_share(p0, p1, "gpu-process", dt), 3),
        "renderer_cores": round(_share(p0, p1, "renderer", dt), 3),
        "frames_per_s": round((b["clear"] - a["clear"]) / dt, 2),
        "draw_calls_per_s": round((b["draw"] - a["draw"]) / dt, 1),
        "fleet_steps_per_s": round(fleet_steps / dt, 1),
        "canvas_px": width,
        "canvas_css_px": css,
    }


def measure_no_page(app, seconds: float) -> dict:
    """The fleet's steps per second with no page open (the baseline)."""
    fleet = app.controller.activity.condition.fleet
    s0, w0 = fleet.fleet_step, time.monotonic()
    time.sleep(seconds)
    return {
        "dpr": "no page",
        "fleet_steps_per_s": round((fleet.fleet_step - s0) / (time.monotonic() - w0), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dpr", type=float, nargs="+", default=[1.0, 0.5, 0.25])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument(
        "--fps-cap", type=float, default=None, help="also measure the last --dpr with frames capped so"
    )
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "thrifty-test-cache")
    ap.add_argument("--robots", choices=["moving", "waiting"], default="moving")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if shutil.which("chromium") is None:
        sys.exit("bench_page_render: needs Debian's chromium on PATH")

    from playwright.sync_api import sync_playwright

    from app.bot import CHROMIUM_ARGS
    from app.prepare import PrepareConfig
    from app.server import ServeConfig, ThriftyApp

    cfg = ServeConfig(
        demo=True,
        port=_free_port(),
        experimenter_port=_free_port(),
        bridge_port=_free_port(),
        cache=args.cache,
        speed=2.0,
        prepare=PrepareConfig(demos=2, q_rollouts=1, policy_steps=60, q_steps=60, workers=1),
        # moving: nobody asks for help, the three robots keep moving, poses stream at the UI's
        # 20 Hz; waiting: every robot asks at once and waits for a person (nothing moves, as
        # in most browser tests, which step the robots by key presses)
        threshold_overrides={"thrifty": WAITING if args.robots == "waiting" else MOVING},
    )
    app = ThriftyApp(cfg)
    app.start()
    rows = []
    try:
        if not app.ready.wait(1800) or app.message:
            sys.exit(f"bench_page_render: the app did not start: {app.message}")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_ARGS)
            try:
                for r in range(args.rounds):
                    row = measure_no_page(app, args.seconds) | {"round": r}
                    print(json.dumps(row), flush=True)
                    rows.append(row)
                    variants = [(d, None) for d in args.dpr] + (
                        [(args.dpr[-1], args.fps_cap)] if args.fps_cap else []
                    )
                    for dpr, cap in variants:
                        row = measure(app, browser, dpr, args.seconds, cap) | {"round": r}
                        print(json.dumps(row), flush=True)
                        rows.append(row)
            finally:
                browser.close()
    finally:
        app.stop()
    summary: dict[str, dict] = {
        "no page": {
            "fleet_steps_per_s": statistics.median(
                x["fleet_steps_per_s"] for x in rows if x["dpr"] == "no page"
            )
        }
    }
    for key in dict.fromkeys(x["dpr"] for x in rows if x["dpr"] != "no page"):
        mine = [x for x in rows if x["dpr"] == key]
        summary[str(key)] = {
            k: round(statistics.median(x[k] for x in mine), 3)
            for k in (
                "ready_s",
                "gpu_process_cores",
                "renderer_cores",
                "frames_per_s",
                "draw_calls_per_s",
                "fleet_steps_per_s",
            )
        } | {"canvas_px": mine[0]["canvas_px"], "canvas_css_px": mine[0]["canvas_css_px"]}
    out = {
        "rows": rows,
        "median_by_dpr": summary,
        "robots": args.robots,
        "load_avg": os.getloadavg(),
        "cpu": os.cpu_count(),
    }
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
