"""Soak: ``thrifty-study bot`` takes part in a full study (practice + 4 conditions x 350 fleet
steps + the TLX) against one server, in real time, while this script records the server's RSS
over time; afterwards it reads the study file and the bot's report for the pose update rate,
key-to-step latency, queue waits and events written vs expected (docs/RELIABILITY.md).

    nice -n 5 .venv/bin/python bench/soak.py --out runs/soak          # ~25 min on 2 cores
    nice -n 5 .venv/bin/python bench/soak.py --out runs/soak-quick --steps 40   # a few minutes

The server is a child process (``tests/harness.py`` ServerProcess) with the study's default design
(study/default_study.toml, 3 robots, speed 1) and, unless ``--cache`` points at a real prepared
cache, the tiny prepared policy of the tests (2 demos, 60 gradient steps: the robots are poor,
so they ask for help a lot, which is the point of a soak). Results: ``OUT/soak.json`` and
``OUT/soak.md``; the server's log is ``OUT/server.log``, the bot's report ``OUT/bot.json``.
"""

from __future__ import annotations

import argparse
import json
import secrets
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the server child process harness (tests/harness.py)

from harness import ServerProcess, proc_tree_rss_kb  # noqa: E402 - after the sys.path lines

from app.bot import BotConfig, BrowserBot  # noqa: E402 - after the sys.path lines


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, int(round(q / 100 * (len(xs) - 1)))))
    return xs[k]


def summary(xs: list[float]) -> dict:
    return {
        "n": len(xs),
        "mean": statistics.fmean(xs) if xs else None,
        "p50": pct(xs, 50),
        "p95": pct(xs, 95),
        "max": max(xs) if xs else None,
    }


class RssMonitor(threading.Thread):
    """Samples the server process tree's RSS every ``every`` seconds."""

    def __init__(self, pid: int, every: float = 5.0) -> None:
        super().__init__(daemon=True)
        self.pid, self.every = pid, every
        self.samples: list[dict] = []
        self.stop_event = threading.Event()

    def run(self) -> None:
        while not self.stop_event.is_set():
            tree = proc_tree_rss_kb(self.pid)
            if self.pid in tree:
                self.samples.append(
                    {
                        "t_mono": time.monotonic(),
                        "main_kb": tree[self.pid],
                        "tree_kb": sum(tree.values()),
                        "procs": len(tree),
                        "pids": sorted(tree),
                    }
                )
            self.stop_event.wait(self.every)


def study_config(steps: int, robots: int) -> dict:
    from study.config import load_config

    d = load_config().to_dict()
    for c in d["conditions"]:
        c["fleet_steps"] = steps
        c["robots"] = robots
    d["practice"]["robots"] = robots
    return d


def analyse(db: Path, rep: dict, rss: list[dict], robots: int) -> dict:
    from study.protocol import Study

    out: dict = {}
    with Study.open(db, readonly=True) as st:
        q = st.store.query
        steps = st.steps("S1")
        out["steps"] = [
            {
                "kind": s.kind,
                "condition": s.condition,
                "status": s.status,
                "attempt": s.attempt,
                "seconds": (s.ended_wall - s.started_wall) if s.ended_wall and s.started_wall else None,
            }
            for s in steps
        ]
        conds = []
        lost_total = 0
        for s in steps:
            if s.kind != "condition":
                continue
            rows = q(
                "SELECT id, type, robot, t_mono, data FROM events WHERE condition_run = ? ORDER BY id",
                [s.run_id],
            )
            end = [r for r in rows if r["type"] == "condition_end"]
            info = {"condition": s.condition, "status": s.status, "events": len(rows)}
            if end:
                d = json.loads(end[0]["data"])
                end_id = end[0]["id"]
                written, after, expected = {}, {}, {}
                for kind, key in (
                    ("robot_action", "total_robot_actions"),
                    ("human_action", "total_human_actions"),
                ):
                    written[kind] = sum(r["type"] == kind and r["id"] < end_id for r in rows)
                    after[kind] = sum(r["type"] == kind and r["id"] > end_id for r in rows)
                    expected[kind] = d[key]
                written["requests"] = sum(r["type"] == "help_request" and r["id"] < end_id for r in rows)
                expected["requests"] = d["total_help_requests"]
                lost = {k: max(0, expected[k] - written[k]) for k in expected}
                lost_total += sum(lost.values())
                info.update(
                    steps=d["steps"],
                    reason=d["reason"],
                    written=written,
                    expected=expected,
                    in_flight_after_end=after,
                    lost=lost,
                )
            # queue waits (robot-gated: from the request to the person taking control)
            info["queue_wait_s"] = summary(
                [json.loads(r["data"])["wait_s"] for r in rows if r["type"] == "help_served"]
            )
            # key -> step: the server's key_press (accepted, not queued) -> that robot's next human_action
            lat, pending = [], {}
            for r in rows:
                if r["type"] == "key_press":
                    dd = json.loads(r["data"])
                    if dd.get("accepted") and not dd.get("queued"):
                        pending[r["robot"]] = r["t_mono"]
                elif r["type"] == "human_action" and r["robot"] in pending:
                    lat.append(1000 * (r["t_mono"] - pending.pop(r["robot"])))
            info["key_to_step_ms"] = summary(lat)
            info["robot_actions_per_s"] = None
            acts = [r["t_mono"] for r in rows if r["type"] == "robot_action"]
            if len(acts) > 1:
                info["robot_actions_per_s"] = (len(acts) - 1) / (acts[-1] - acts[0])
            conds.append(info)
        out["conditions"] = conds
        out["events_lost"] = lost_total
        out["error_events"] = q("SELECT COUNT(*) AS n FROM events WHERE type = 'error'")[0]["n"]
        out["events_total"] = st.store.event_count()
        out["tlx_rows"] = q("SELECT COUNT(*) AS n FROM tlx")[0]["n"]
        out["game_flips"] = q("SELECT COUNT(*) AS n FROM events WHERE type = 'game_flip'")[0]["n"]
        # the bot's presses -> the server's key_press events (same machine: one monotonic clock)
        kp = [
            (r["t_mono"], r["robot"], json.loads(r["data"]).get("key"))
            for r in q("SELECT t_mono, robot, data FROM events WHERE type = 'key_press' ORDER BY id")
        ]
        lat, j = [], 0
        for p in rep["presses"]:
            while j < len(kp) and kp[j][0] < p["t_mono"]:
                j += 1
            if j < len(kp) and kp[j][1] == p["robot"] and kp[j][2] == p["key"] and kp[j][0] - p["t_mono"] < 5:
                lat.append(1000 * (kp[j][0] - p["t_mono"]))
                j += 1
        out["page_key_to_server_ms"] = summary(lat)
        out["bot_presses"] = len(rep["presses"])
        out["bot_presses_stepped"] = rep["presses_acknowledged"]
        out["human_actions_written"] = q("SELECT COUNT(*) AS n FROM events WHERE type = 'human_action'")[0][
            "n"
        ]
    # RSS: from the start of the first condition to the end
    parts = rep["parts"]
    t0 = rep["samples"][0]["t_mono"] - rep["samples"][0]["t"] if rep["samples"] else None
    first_cond = next((p["t_start"] for p in parts if p["step_kind"] == "condition"), None)
    if rss:
        base = [s for s in rss if t0 is None or first_cond is None or s["t_mono"] >= t0 + first_cond] or rss
        b, e = base[0], rss[-1]
        out["rss"] = {
            "main_start_kb": b["main_kb"],
            "main_end_kb": e["main_kb"],
            "main_max_kb": max(s["main_kb"] for s in rss),
            "main_growth_pct": 100.0 * (e["main_kb"] - b["main_kb"]) / b["main_kb"],
            "tree_start_kb": b["tree_kb"],
            "tree_end_kb": e["tree_kb"],
            "tree_growth_pct": 100.0 * (e["tree_kb"] - b["tree_kb"]) / b["tree_kb"],
            "procs_start": b["procs"],
            "procs_end": e["procs"],
            "worker_pids_constant": b["pids"] == e["pids"],
            "samples": len(rss),
        }
    # pose update rate: scene updates per second while a condition ran (server UI-loop counters)
    rates = []
    sm = rep["samples"]
    for a, b2 in zip(sm, sm[1:]):
        if a["activity"] == "condition" and b2["activity"] == "condition" and a["stats"] and b2["stats"]:
            dt = b2["t"] - a["t"]
            if dt > 0:
                rates.append((b2["stats"]["scene_updates"] - a["stats"]["scene_updates"]) / dt)
    out["pose_updates_per_s"] = summary(rates)
    out["ui_ticks_per_s"] = summary(
        [
            (b2["stats"]["ui_ticks"] - a["stats"]["ui_ticks"]) / (b2["t"] - a["t"])
            for a, b2 in zip(sm, sm[1:])
            if a["stats"] and b2["stats"] and b2["t"] > a["t"]
        ]
    )
    out["bot"] = {
        "finished": rep["finished"],
        "seconds": rep["seconds"],
        "requests_seen": rep["requests_seen"],
        "reaction_s": summary(rep["reaction_s"]),
        "takeovers": rep["takeovers"],
        "handbacks": rep["handbacks"],
        "flips": rep["flips"],
        "flips_seen": rep["flips_seen"],
        "tlx_submitted": rep["tlx_submitted"],
        "page_errors": len(rep["errors"]),
        "outages": rep["outages"],
        "loop_s": rep.get("loop_summary_s"),
    }
    return out


def markdown(res: dict) -> str:
    r = res
    lines = [
        f"# Soak ({time.strftime('%Y-%m-%d %H:%M', time.localtime(res['started_wall']))})",
        "",
        f"- finished: **{r['bot']['finished']}** in {r['bot']['seconds'] / 60:.1f} min; server exit code "
        f"{r['server_exit_code']}; crashes: **{r['crashes']}**; error events: {r['error_events']}",
        f"- events written: {r['events_total']}; events lost (expected - written): **{r['events_lost']}**",
        f"- RSS (server process) {r['rss']['main_start_kb'] / 1024:.0f} -> {r['rss']['main_end_kb'] / 1024:.0f} MiB "
        f"(**{r['rss']['main_growth_pct']:+.1f}%**, max {r['rss']['main_max_kb'] / 1024:.0f}); with workers "
        f"{r['rss']['tree_start_kb'] / 1024:.0f} -> {r['rss']['tree_end_kb'] / 1024:.0f} MiB "
        f"({r['rss']['tree_growth_pct']:+.1f}%); worker pids unchanged: {r['rss']['worker_pids_constant']}",
        f"- pose updates/s during conditions: p50 {r['pose_updates_per_s']['p50']}, "
        f"mean {r['pose_updates_per_s']['mean']}; UI ticks/s mean {r['ui_ticks_per_s']['mean']}",
        f"- page key -> server key_press: {r['page_key_to_server_ms']}",
        f"- bot: {r['bot']['requests_seen']} requests seen, {r['bot_presses']} presses "
        f"({r['bot_presses_stepped']} stepped; human_action rows {r['human_actions_written']}), "
        f"{r['bot']['takeovers']} take-overs, {r['bot']['flips']} flips ({r['game_flips']} game_flip rows), "
        f"TLX rows {r['tlx_rows']}, {r['bot']['page_errors']} page errors",
        "",
        "| condition | status | steps | events | robot actions written/expected | human actions written/expected "
        "| requests written/expected | queue wait p50/p95 (s) | key->step p50/p95 (ms) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in r["conditions"]:
        w, e = c.get("written", {}), c.get("expected", {})
        qw, ks = c["queue_wait_s"], c["key_to_step_ms"]

        def f(x, d=2):
            return "-" if x is None else f"{x:.{d}f}"

        lines.append(
            f"| {c['condition']} | {c['status']} | {c.get('steps')} | {c['events']} | "
            f"{w.get('robot_action')}/{e.get('robot_action')} | {w.get('human_action')}/{e.get('human_action')} | "
            f"{w.get('requests')}/{e.get('requests')} | {f(qw['p50'])}/{f(qw['p95'])} | "
            f"{f(ks['p50'], 0)}/{f(ks['p95'], 0)} |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=350, help="fleet steps per condition (the paper: 350)")
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument(
        "--cache", type=Path, default=None, help="a prepared cache (default: the tests' tiny one)"
    )
    ap.add_argument("--reaction-s", type=float, default=0.8)
    ap.add_argument("--key-interval-s", type=float, default=0.15)
    ap.add_argument("--exploration-s", type=float, default=60.0)
    ap.add_argument("--practice-timeout-s", type=float, default=90.0)
    args = ap.parse_args()
    import tempfile

    from app.prepare import PrepareConfig
    from app.server import ServeConfig
    from study.config import config_from_dict
    from study.protocol import Study

    args.out.mkdir(parents=True, exist_ok=True)
    db = args.out / "soak.db"
    if db.exists():
        raise SystemExit(f"{db} exists: choose a new --out folder")
    with Study.create(db, config_from_dict(study_config(args.steps, args.robots))) as st:
        st.add_participant("S1")
    token = secrets.token_urlsafe(12)
    tiny = args.cache is None
    cache = args.cache or Path(tempfile.gettempdir()) / "thrifty-test-cache"
    prep = (
        PrepareConfig(demos=2, q_rollouts=1, policy_steps=60, q_steps=60, workers=1)
        if tiny
        else PrepareConfig()
    )
    cfg = ServeConfig(
        study=db,
        participant="S1",
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=cache,
        speed=args.speed,
        robots=args.robots,
        debug_endpoint=True,
        token=token,
        prepare=prep,
    )
    started = time.time()
    server = ServerProcess(cfg, args.out / "server.log").start()
    mon = None
    bot = None
    try:
        server.wait_ready(1800)
        mon = RssMonitor(server.pid)
        mon.start()
        bot = BrowserBot(
            BotConfig(
                url=f"http://127.0.0.1:{cfg.port}/?token={token}",
                experimenter_url=f"http://127.0.0.1:{cfg.experimenter_port}",
                reaction_s=args.reaction_s,
                key_interval_s=args.key_interval_s,
                practice_timeout_s=args.practice_timeout_s,
                exploration_s=args.exploration_s,
                max_minutes=120,
                sample_s=5.0,
            )
        )
        bot.open()
        rep = bot.run()
    finally:
        if bot is not None:
            bot.close()
            bot.report.write(args.out / "bot.json")
        if mon is not None:
            time.sleep(6)  # one more sample after the end
            mon.stop_event.set()
            mon.join(10)
        alive_at_end = server.proc is not None and server.proc.poll() is None
        code = server.stop()
    rep_d = json.loads((args.out / "bot.json").read_text())
    res = analyse(db, rep_d, mon.samples if mon else [], args.robots)
    res.update(
        started_wall=started,
        server_exit_code=code,
        server_alive_at_end=alive_at_end,
        crashes=int(not alive_at_end)
        + res["error_events"]
        + int(not res.get("rss", {}).get("worker_pids_constant", True)),
        config={"steps": args.steps, "robots": args.robots, "speed": args.speed, "tiny_policy": tiny},
        rss_samples=mon.samples if mon else [],
    )
    (args.out / "soak.json").write_text(json.dumps(res, indent=1))
    md = markdown(res)
    (args.out / "soak.md").write_text(md)
    print(md)
    return 0 if rep.finished and res["events_lost"] == 0 and res["crashes"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
