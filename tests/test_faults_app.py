"""The live app under faults, in real headless Chromium (docs/RELIABILITY.md):

* bound to a non-loopback address (0.0.0.0) with an access token: pages without it get
  "Access denied" and no controls, the debug endpoint and the bridge refuse them;
* a reload and a closed tab during an intervention: the robot stays paused, its request keeps
  its place, nothing is lost, the next page picks up where it was;
* a second tab is an observer: it cannot take over, teleoperate, flip cards or answer;
* the database is locked by another program, and the disk fills: the page says so, the
  condition stops cleanly, every event whose write was acknowledged is in the file, and the
  next part runs.

One app (study mode, 2 robots, the tiny cached prepared policy) serves the module. Each
participant's first step is a long condition; ThriftyDAgger is forced to ask at every step and
never cede, so a served robot waits for the person as long as the test needs.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from waiting import (
    client_of,
    free_port,
    headless_chromium,
    new_study,
    policy_cache,
    running_app,
    tiny_prepare,
    wait_for,
)

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
TOKEN = "faults-access-token"
ASK_NEVER_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": -1.0, "beta_r": -1.0}


def _try_tmpfs(folder: Path, size_mb: int) -> bool:
    """A small real filesystem for the disk-full case (root only; else the test uses SQLite's
    max_page_count, the same SQLITE_FULL error path)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    folder.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(folder)],
        capture_output=True,
        timeout=20,
    )
    return r.returncode == 0


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from app.server import ServeConfig

    base = tmp_path_factory.mktemp("faults")
    disk = base / "disk"
    real_disk = _try_tmpfs(disk, 48)
    disk.mkdir(exist_ok=True)
    db = disk / "study.db"
    raw = {
        "study": {"name": "faults", "ordering": "latin"},
        "defaults": {"fleet_steps": 5000, "robots": 2},
        "practice": {
            "concentration": False,
            "operator_demo": False,
            "robot_gated_episode": False,
            "human_gated_exploration": False,
            "robots": 2,
        },
        "concentration": {"study_cards": 12},
        "tlx": {"mode": "paper"},
        "conditions": [
            {"name": "ThriftyDAgger", "algorithm": "thrifty"},
            {"name": "HG-DAgger", "algorithm": "hgdagger"},
        ],
    }
    new_study(db, raw, "P1", "P2", "P3")  # Latin rows: P1 and P3 start with ThriftyDAgger, P2 with HG
    cfg = ServeConfig(
        host="0.0.0.0",
        token=TOKEN,
        study=db,
        participant="P1",
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=2.0,
        robots=2,
        debug_endpoint=True,
        prepare=tiny_prepare(),
        threshold_overrides={"thrifty": ASK_NEVER_CEDE},
    )

    def setup(a):
        acked: list[tuple] = []
        original = a._on_fleet_event

        def hook(ev):  # called after each event's write returned (the acknowledgement)
            acked.append((ev.type, ev.robot, ev.fleet_step, ev.t_mono))
            original(ev)

        a._on_fleet_event = hook
        a.acked = acked
        a.real_disk = real_disk

    try:
        yield from running_app(cfg, setup)
    finally:
        if real_disk:
            subprocess.run(["umount", "-l", str(disk)], capture_output=True, timeout=20)


@pytest.fixture(scope="module")
def browser(app):
    from app.bot import CHROMIUM_ARGS

    yield from headless_chromium(CHROMIUM_ARGS)


def url(app, token: str | None = TOKEN) -> str:
    return f"http://127.0.0.1:{app.cfg.port}/" + (f"?token={token}" if token else "")


def open_page(browser, address: str, small: bool = False):
    # the 3D view renders in software here: side pages get a small window
    pg = browser.new_page(viewport={"width": 900, "height": 560} if small else {"width": 1280, "height": 760})
    pg.goto(address, timeout=60_000)
    return pg


def role_of(app, page) -> str | None:
    ui = app.clients.get(client_of(app, page))
    return ui.role if ui is not None else None


def debug(app, token: str | None) -> int:
    q = f"?token={token}" if token is not None else ""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{app.bridge.port}/debug/state{q}", timeout=10) as r:
            json.loads(r.read())
            return r.status
    except urllib.error.HTTPError as exc:
        exc.close()
        return exc.code


def db_events(app, run: int | None = None) -> list[dict]:
    con = sqlite3.connect(f"file:{app.cfg.study}?mode=ro", uri=True, timeout=30)
    try:
        sql = "SELECT id, condition_run, type, robot, fleet_step, t_mono FROM events"
        rows = con.execute(
            sql + (" WHERE condition_run = ?" if run else "") + " ORDER BY id", ([run] if run else [])
        ).fetchall()
    finally:
        con.close()
    return [dict(zip(("id", "run", "type", "robot", "fleet_step", "t_mono"), r)) for r in rows]


def events_of(app, *types):
    return [e for e in db_events(app) if e["type"] in types]


@pytest.fixture(scope="module")
def bot(app, browser):
    from app.bot import BotConfig, BrowserBot

    page = open_page(browser, url(app))
    b = BrowserBot(
        BotConfig(url=url(app), reaction_s=0.0, key_interval_s=0.05, flip_interval_s=5.0),
        page=page,
        say=lambda m: None,
    )
    b._browser = browser
    yield b


# ----------------------------------------------------------------------------- access token
def test_without_the_token_a_page_gets_nothing_and_the_server_refuses_it(app, bot, browser):
    from app.server import ServeConfig
    from thrifty_core.errors import ThriftyError

    with pytest.raises(ThriftyError, match="--token"):
        ServeConfig(host="0.0.0.0", demo=True).validate()
    assert app.server.get_host() == "0.0.0.0" and app.bridge.host == "0.0.0.0"
    assert app.experimenter.server.get_host() == "127.0.0.1"  # never exposed off loopback
    wait_for(
        lambda: role_of(app, bot.page) == "participant", 30, "the page with the token to be the participant"
    )
    refused0 = app.bridge.stats.refused_access
    keys0 = len(events_of(app, "key_press"))
    pages = [
        open_page(browser, url(app, None), small=True),
        open_page(browser, url(app, "wrong-token"), small=True),
    ]
    try:
        for pg in pages:
            pg.get_by_text("Access denied", exact=True).wait_for(timeout=90_000)
            assert role_of(app, pg) == "denied"
            assert pg.locator("[data-testid=teleop-banner]").count() == 0
            assert pg.get_by_role("button").filter(has_text="Take over").count() == 0
            assert pg.evaluate("window.__thriftyBridge.state.connected") is False
            pg.keyboard.press("1")
            pg.keyboard.press("w")
        assert app.bridge.stats.refused_access >= refused0 + 2
        assert app.participant is not None and app.clients[app.participant].role == "participant"
        time.sleep(1.0)
        assert len(events_of(app, "key_press")) == keys0  # their keys never reached the app
        # the debug endpoint wants the access token (a refused page's own page token is not enough)
        page_token = pages[0].evaluate("window.__thriftyBridge.token")
        assert [debug(app, t) for t in (None, "", "wrong", page_token)] == [403] * 4
        assert debug(app, TOKEN) == 200
    finally:
        for pg in pages:
            pg.close()


# ----------------------------------------------------------------------------- reload / close
def _served(app):
    snap = app.controller.activity.condition.snapshot()
    return snap.serving, snap.queue


def _settle(r) -> None:
    """Until the robot runs no command and has no key waiting."""
    wait_for(lambda: not r.busy and not r.pending, 20, "the robot to be idle")
    time.sleep(0.5)
    wait_for(lambda: not r.busy and not r.pending, 20, "the robot to be idle")


def _press_and_wait(app, bot, robot: int) -> None:
    r = app.controller.activity.condition.fleet.robots[robot]
    _settle(r)
    n = r.human_actions
    wait_for(bot.armed, 15, "the page to arm")
    bot.page.keyboard.press("r")
    wait_for(lambda: r.human_actions > n and not r.busy, 20, "the key's step")
    _settle(r)


@pytest.mark.parametrize("how", ["reload", "close"])
def test_reload_or_closed_tab_during_an_intervention_loses_nothing(app, bot, browser, how):
    cond = app.controller.activity.condition
    assert cond is not None and cond.algorithm == "thrifty"
    bot.run_until(
        lambda st: st.condition is not None and st.condition.serving is not None, 60, "a served robot"
    )
    wait_for(lambda: role_of(app, bot.page) == "participant", 20, "the participant role")
    serving, queue = _served(app)
    _press_and_wait(app, bot, serving)  # the person is helping this robot
    fleet = cond.fleet
    r = fleet.robots[serving]
    t0, ep0, acts0 = r.t, r.episode, r.human_actions
    before = db_events(app)
    ended0 = len(events_of(app, "help_ended"))
    # the fault, then 3 s with no participant page at all
    if how == "reload":
        bot.page.reload()
    else:
        bot.page.close()
    samples = []
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        snap = cond.snapshot()
        samples.append(
            (snap.serving, tuple(snap.queue), fleet.robots[serving].t, fleet.robots[serving].mode.value)
        )
        time.sleep(0.1)
    if how == "close":
        assert app.participant is None  # the seat is free; nobody answers for the participant
        bot.page = open_page(browser, url(app))
    wait_for(lambda: role_of(app, bot.page) == "participant", 30, "the new page to be the participant")
    # the robot stayed paused under human control, its place kept, the queue as it was
    assert {s[0] for s in samples} == {serving}
    assert {s[1] for s in samples} == {tuple(queue)}
    assert {s[2] for s in samples} == {t0} and {s[3] for s in samples} == {"human"}
    assert (r.t, r.episode, r.human_actions) == (t0, ep0, acts0)
    assert len(events_of(app, "help_ended")) == ended0
    # the new page picks up where the old one was: the same robot asks for help, keys drive it
    bot.page.locator("[data-testid=teleop-banner][data-state=help]").wait_for(timeout=30_000)
    assert f"Robot {serving + 1} needs your help" in bot.page.inner_text("[data-testid=teleop-banner]")
    bot.relink()
    _press_and_wait(app, bot, serving)
    assert r.human_actions == acts0 + 1 and r.t == t0 + 1
    # nothing lost: every event written before the fault is still there, unchanged
    after = {e["id"]: e for e in db_events(app)}
    assert all(after.get(e["id"]) == e for e in before)
    assert not events_of(app, "error")


def test_a_second_tab_is_an_observer_that_cannot_act(app, bot, browser):
    ctrl = app.controller
    obs = open_page(browser, url(app), small=True)
    try:
        wait_for(lambda: role_of(app, obs) == "observer", 30, "the observer role")
        obs_id = client_of(app, obs)
        obs.get_by_text("Observer view", exact=False).wait_for(timeout=30_000)
        # robot-gated part (a robot is served, cards on the table): keys and card clicks are refused
        game = ctrl.activity.game
        assert game is not None and ctrl.activity.condition.snapshot().serving is not None
        assert (
            obs.locator("[data-testid=concentration] img[onclick*=flip]").count() == 0
        )  # no clickable cards
        flips0, keys0, moves0 = (
            game.stats.total_flips,
            len(events_of(app, "key_press")),
            len(events_of(app, "human_action")),
        )
        ui0 = app.bridge.stats.ui_events
        obs.keyboard.press("s")
        obs.evaluate("window.__thriftyBridge.ui('flip', 0)")  # a crafted card click
        wait_for(lambda: app.bridge.stats.ui_events > ui0, 10, "the crafted click at the bridge")
        time.sleep(1.5)
        assert game.stats.total_flips == flips0
        assert len(events_of(app, "key_press")) == keys0 and len(events_of(app, "human_action")) == moves0
        with pytest.raises(Exception, match="only the participant"):
            app.submit_tlx(obs_id, {"ThriftyDAgger": {"mental_demand": 1, "frustration": 1}})
        # human-gated part: the observer has no take-over buttons, and its number keys do nothing
        ctrl.complete()  # ThriftyDAgger done: the experimenter starts HG-DAgger
        ctrl.next()
        cond = wait_for(
            lambda: (
                ctrl.activity.condition
                if ctrl.activity.condition is not None and ctrl.activity.condition.fleet.human_gated
                else None
            ),
            30,
            "the HG-DAgger part",
        )
        wait_for(lambda: all(r.mode.value == "autonomous" for r in cond.fleet.robots), 60, "robots running")
        bot.page.get_by_role("button").filter(has_text="Take over").first.wait_for(timeout=30_000)
        obs.get_by_text("Observer view", exact=False).wait_for(timeout=30_000)
        assert obs.get_by_role("button").filter(has_text="Take over").count() == 0
        assert obs.get_by_role("button").filter(has_text="Hand back").count() == 0
        n_take = len(events_of(app, "takeover"))
        keys0 = app.bridge.stats.key_events
        obs.keyboard.press("1")  # the take-over key: it reaches the bridge, the app ignores it
        wait_for(lambda: app.bridge.stats.key_events > keys0, 10, "the observer's digit at the bridge")
        time.sleep(1.5)
        assert cond.snapshot().serving is None
        assert len(events_of(app, "takeover")) == n_take
        # the participant's page can (the same kind of key)
        bot.page.keyboard.press("2")
        wait_for(lambda: cond.snapshot().serving == 1, 20, "the participant's take-over")
        assert len(events_of(app, "takeover")) == n_take + 1
        assert cond.snapshot().serving == 1
    finally:
        obs.close()
    ctrl.complete()
    assert ctrl.activity.kind == "waiting"


# ----------------------------------------------------------------------------- store faults
def _start(app, bot, pid: str):
    app.start_participant(pid)
    ctrl = app.controller
    cond = wait_for(lambda: ctrl.activity.condition, 30, f"{pid}'s condition")
    run = app.study.current_step(pid).run_id
    wait_for(lambda: role_of(app, bot.page) == "participant", 20, "the participant page")
    # the bot takes part (it answers ThriftyDAgger's requests) until events flow
    wait_for(lambda: bot.step() and len(db_events(app, run)) > 20, 90, "events to flow", every=0)
    return ctrl, cond, run


def _check_stopped_cleanly(app, bot, ctrl, cond, run, words: str, t_fault: float):
    """The page says so, the fleet and its driver stopped, the app and the workers are fine."""
    wait_for(lambda: cond.finished, 60, "the condition to stop")
    banner = bot.page.get_by_text("This part was stopped", exact=False)
    banner.wait_for(timeout=30_000)
    text = bot.page.inner_text("body")
    assert words in text, text[:2000]
    assert not cond.driver.running
    step0 = cond.fleet.fleet_step
    ticks0 = app.stats["ui_ticks"]
    time.sleep(1.5)
    assert cond.fleet.fleet_step == step0  # nothing moves any more
    assert app.stats["ui_ticks"] > ticks0  # the app itself goes on
    assert all(w.alive and not w.busy for w in app.robots)  # workers free for the next part
    # every acknowledged event is in the file, and nothing that was not acknowledged
    key = lambda e: (e["type"], e["robot"], e["fleet_step"], e["t_mono"])  # noqa: E731 - a one-line local helper
    in_run = {key(e) for e in db_events(app, run)}
    everything = {key(e) for e in db_events(app)}
    start = min(k[3] for k in in_run)  # the part's first event (condition_start)
    acked = {k for k in app.acked if k[3] >= start}
    lost = acked - everything
    assert lost == set(), sorted(lost)[:5]
    assert in_run - acked == set()
    assert len(acked) > 20
    return len(acked)


def _next_part_runs(app, pid: str) -> None:
    ctrl = app.controller
    step = app.study.current_step(pid)
    if step is not None:  # the abort could not be written during the fault: the experimenter does it
        ctrl.abort("store fault")
    assert app.study.current_step(pid) is None
    ctrl.next()
    cond = wait_for(lambda: ctrl.activity.condition, 30, "the next part")
    run = app.study.current_step(pid).run_id
    wait_for(
        lambda: (
            len(
                [
                    e
                    for e in db_events(app, run)
                    if e["type"] in ("robot_action", "human_action", "help_request")
                ]
            )
            >= 2
        ),
        60,
        "the next part's robots to step",
    )
    assert cond.error is None
    ctrl.complete()


def test_a_locked_database_stops_the_condition_cleanly_and_says_so(app, bot):
    ctrl, cond, run = _start(app, bot, "P2")
    blocker = sqlite3.connect(str(app.cfg.study), timeout=1, isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")  # another program holds the write lock (busy timeout: 5 s)
    t_fault = time.monotonic()
    try:
        wait_for(lambda: bot.step() and cond.error is not None, 30, "the store error", every=0)
    finally:
        time.sleep(1.0)
        blocker.execute("ROLLBACK")
        blocker.close()
    assert "locked" in cond.error
    n = _check_stopped_cleanly(app, bot, ctrl, cond, run, "locked", t_fault)
    st = app.study.steps("P2")[0]
    assert st.status == "aborted" and "locked" in st.reason  # written once the lock was gone
    print(f"locked DB: stopped after {n} acknowledged events, 0 lost")
    _next_part_runs(app, "P2")


def test_a_full_disk_stops_the_condition_cleanly_and_says_so(app, bot):
    ctrl, cond, run = _start(app, bot, "P3")
    store = app.study.store
    folder = Path(app.cfg.study).parent
    filler = folder / "filler.bin"
    t_fault = time.monotonic()
    if app.real_disk:
        # a real full filesystem: empty the WAL so the next commit must grow it, fill the rest
        con = sqlite3.connect(str(app.cfg.study), timeout=10, isolation_level=None)
        for _ in range(20):
            if con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0] == 0:
                break
            time.sleep(0.1)
        con.close()
        vfs = os.statvfs(folder)
        with open(filler, "wb") as f:
            try:
                os.posix_fallocate(f.fileno(), 0, vfs.f_bavail * vfs.f_frsize)
            except OSError:
                pass
            chunk = b"\0" * (1 << 16)
            try:
                while True:  # whatever fallocate left
                    f.write(chunk)
                    f.flush()
            except OSError:
                pass
    else:
        with store._lock:
            pages = store._conn.execute("PRAGMA page_count").fetchone()[0]
            store._conn.execute(f"PRAGMA max_page_count = {pages}")
    try:
        wait_for(lambda: bot.step() and cond.error is not None, 60, "the store error", every=0)
        assert "full" in cond.error, cond.error
        n = _check_stopped_cleanly(app, bot, ctrl, cond, run, "full", t_fault)
    finally:  # free the space
        filler.unlink(missing_ok=True)
        with store._lock:
            store._conn.execute("PRAGMA max_page_count = 1073741823")
    print(
        f"full disk ({'tmpfs' if app.real_disk else 'max_page_count'}): stopped after {n} "
        "acknowledged events, 0 lost"
    )
    _next_part_runs(app, "P3")
    with sqlite3.connect(str(app.cfg.study)) as con:
        assert con.execute("PRAGMA quick_check").fetchone()[0] == "ok"
