"""SIGKILL the server at a random moment of a condition while the bot takes part through the page,
restart it: no acknowledged event is lost and the session resumes (docs/RELIABILITY.md).

The server is a child process (``tests/harness.py`` ServerProcess: ``ThriftyApp`` with the tiny cached
prepared policy, 2 robots, speed 2; ThriftyDAgger forced to ask at every step and cede after one
human step, so the bot's key presses are part of what must survive). Acknowledgement evidence:

* the study file read (read-only, by this process) just before the kill: every event committed
  then must be there, unchanged, after the kill and after the restart;
* what the bot saw: the fleet counters the server reported through the debug endpoint (they
  count events only after their write returned) and the bot's key presses that the robot
  executed; all must be covered by rows in the file.

The kill moment is random (``THRIFTY_KILL_SEED`` fixes it; it is printed on failure).
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import sqlite3
import time
from pathlib import Path

import pytest
from waiting import free_port, new_study, policy_cache, tiny_prepare

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
TOKEN = "crash-test-token"
ALWAYS_ASK_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": 1e9, "beta_r": 2.0}
STEPS = 300  # long enough that the page (slow to confirm its first view under load) gets keys in


def read_events(db: Path) -> dict[int, tuple]:
    """Every committed event: id -> (run, type, robot, fleet_step, t_mono, data)."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        rows = con.execute(
            "SELECT id, condition_run, type, robot, fleet_step, t_mono, data FROM events"
        ).fetchall()
    finally:
        con.close()
    return {r[0]: tuple(r[1:]) for r in rows}


def active_run(db: Path) -> int | None:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        row = con.execute(
            "SELECT id FROM condition_run WHERE status = 'active' AND kind = 'condition'"
        ).fetchone()
    finally:
        con.close()
    return row[0] if row else None


def test_sigkill_mid_condition_then_restart_loses_no_acknowledged_event(tmp_path):
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from harness import ServerProcess, proc_tree_rss_kb

    from app.bot import BotConfig, BrowserBot
    from app.server import ServeConfig
    from study.protocol import Study

    seed = int(os.environ.get("THRIFTY_KILL_SEED", random.SystemRandom().randrange(10**6)))
    rng = random.Random(seed)
    kill_after_events = rng.randint(25, 70)
    kill_delay = rng.uniform(0.0, 1.0)
    note = f"(THRIFTY_KILL_SEED={seed}: kill after {kill_after_events} events + {kill_delay:.2f} s)"

    db = tmp_path / "crash.db"
    raw = {
        "study": {"name": "crash"},
        "defaults": {"fleet_steps": STEPS, "robots": 2},
        "practice": {
            "concentration": False,
            "operator_demo": False,
            "robot_gated_episode": False,
            "human_gated_exploration": False,
            "robots": 2,
        },
        "concentration": {"study_cards": 12},
        "tlx": {"mode": "paper"},
        "conditions": [{"name": "ThriftyDAgger", "algorithm": "thrifty"}],
    }
    new_study(db, raw, "K1")
    cfg = ServeConfig(
        study=db,
        participant="K1",
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=4.0,
        robots=2,
        debug_endpoint=True,
        token=TOKEN,
        prepare=tiny_prepare(),
        threshold_overrides={"thrifty": ALWAYS_ASK_CEDE},
    )
    log_path = tmp_path / "server.log"
    servers = [ServerProcess(cfg, log_path).start()]
    bot = None
    try:
        servers[0].wait_ready(600)
        bot = BrowserBot(
            BotConfig(
                url=f"http://127.0.0.1:{cfg.port}/?token={TOKEN}",
                experimenter_url=f"http://127.0.0.1:{cfg.experimenter_port}",
                reaction_s=0.1,
                key_interval_s=0.05,
                flip_interval_s=0.5,
                next_delay_s=0.3,
                outage_timeout_s=600,
                seed=seed,
            ),
            say=lambda m: None,
        ).open()
        run1 = None
        while run1 is None:
            bot.step()
            run1 = active_run(db)
        end = time.monotonic() + 300

        def late() -> bool:
            """Past 3/4 of the condition's fleet steps: kill now, while it still runs (on a loaded
            machine the bot acts less and a condition can end with fewer events than drawn)."""
            c = bot.state.condition if bot.state is not None else None
            return c is not None and c.fleet_step >= 0.75 * c.steps

        while (
            n := sum(1 for e in read_events(db).values() if e[0] == run1)
        ) < kill_after_events and not late():
            assert time.monotonic() < end and active_run(db) == run1, (
                f"only {n} events in the condition {note}"
            )
            bot.step()
        killed_late = n < kill_after_events  # the condition neared its end first
        note += " (killed at 3/4 of the condition's steps)" if killed_late else ""
        t_end = time.monotonic() + kill_delay
        while time.monotonic() < t_end:
            bot.step()
        # --- what was acknowledged, just before the kill
        # a fresh look (the bot's last one may be a failed fetch on a loaded machine)
        fresh, end = None, time.monotonic() + 20
        while not (fresh and fresh.condition) and time.monotonic() < end:
            fresh = bot.fetch_state(fresh=True)
        seen = fresh or bot.state
        seen_counters = dict(seen.condition.counters) if seen is not None and seen.condition else {}
        acked_presses = bot.report.presses_acknowledged
        pids = set(proc_tree_rss_kb(servers[0].pid)) - {servers[0].pid}  # the simulator workers
        committed = read_events(db)
        servers[0].kill(signal.SIGKILL)
        assert servers[0].proc.returncode == -signal.SIGKILL
        after_kill = read_events(db)

        # --- nothing committed was lost; at most the writes in flight were added
        in_run = {i: e for i, e in committed.items() if e[0] == run1}
        assert len(in_run) >= (10 if killed_late else kill_after_events), note
        assert all(after_kill.get(i) == e for i, e in committed.items()), "committed events changed " + note
        assert len(after_kill) - len(committed) <= 3, note
        # what the bot saw was read before this snapshot. The page's counters are folded as
        # each event is written (Fleet.stored_counters), so every one of them is in the file. A
        # press the bot saw executed is read from the robot's own state, which the driver
        # updates before it commits that loop's events just after releasing its lock
        # (docs/RELIABILITY.md): those may lead the file by one loop, at most one per robot
        # here (one tick, one key at a time).
        rows = list(in_run.values())
        for kind, counter in (
            ("human_action", "human_actions"),
            ("robot_action", "robot_actions"),
            ("help_request", "help_requests"),
        ):
            assert sum(e[1] == kind for e in rows) >= seen_counters.get(counter, 0), (counter, note)
        assert sum(e[1] == "human_action" for e in rows) >= acked_presses - cfg.robots, note
        assert acked_presses >= 1 and seen_counters.get("human_actions", 0) >= 1, note
        print(
            f"SIGKILL after {len(in_run)} committed events of the condition ({len(committed)} in the file); "
            f"{len(after_kill) - len(committed)} more were in flight; the bot saw {seen_counters} and had "
            f"{acked_presses} presses executed; all {len(committed)} committed events survived"
        )
        # the workers notice their parent is gone and exit
        end = time.monotonic() + 30
        while any(Path(f"/proc/{p}").exists() for p in pids) and time.monotonic() < end:
            time.sleep(0.2)
        assert not [
            p
            for p in pids
            if Path(f"/proc/{p}/status").exists() and "State:\tZ" not in Path(f"/proc/{p}/status").read_text()
        ], "orphaned workers " + note

        # --- restart: the session resumes (the condition restarts as attempt 2) and finishes
        down_at = time.monotonic()
        servers.append(ServerProcess(cfg, log_path).start())
        rep = bot.run()  # the bot waits for the server (an outage), then goes on
        assert rep.finished, (rep.errors, note)
        outages = [o for o in rep.outages if o["start"] + bot._t0 >= down_at - 1]
        assert len(outages) == 1 and outages[0]["seconds"] > 1.0, rep.outages
        print(
            f"restart: the bot saw the server gone for {outages[0]['seconds']:.1f} s, then finished the session"
        )
    finally:
        if bot is not None:
            bot.close()
            bot.report.write(tmp_path / "bot.json")
        for s in servers:
            s.stop()
        print(note)

    final = read_events(db)
    assert all(final.get(i) == e for i, e in committed.items()), "committed events changed " + note
    with Study.open(db, readonly=True) as st:
        steps = st.steps("K1")
        assert [s.status for s in steps] == ["completed", "completed"]
        runs = st.store.query(
            "SELECT id, attempt, status, flags FROM condition_run WHERE kind = 'condition' ORDER BY attempt"
        )
        assert [(r["attempt"], r["status"]) for r in runs] == [(1, "interrupted"), (2, "completed")], runs
        assert runs[0]["id"] == run1 and "interrupted" in runs[0]["flags"] and "restarted" in runs[1]["flags"]
        assert st.store.event_count(run1) == sum(e[0] == run1 for e in after_kill.values())  # kept as it was
        end2 = st.store.query(
            "SELECT data FROM events WHERE type = 'condition_end' AND condition_run = ?", [runs[1]["id"]]
        )
        assert len(end2) == 1 and json.loads(end2[0]["data"])["reason"] == "done"
        assert len(st.store.query("SELECT * FROM tlx")) == 2
        assert st.store.query("PRAGMA quick_check")[0]["quick_check"] == "ok"
