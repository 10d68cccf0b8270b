"""Bad input, fuzzed, against the live app (docs/RELIABILITY.md): every GUI callback (through
viser's own wire protocol, from raw websocket clients), the key bridge (the page's side channel)
and the CLI get random and malformed input. Expected: clear errors, no crash, no corrupted data.

No browser: the "pages" are raw websocket clients speaking viser's protocol (zstd + msgpack
windows in, msgpack messages out) and the bridge's JSON protocol, so any bytes can be sent.
The app runs in-process (study mode, 1 robot, the tiny cached prepared policy); the study has a
Concentration practice, one ThriftyDAgger condition (forced to ask for help) and the TLX.
"""

from __future__ import annotations

import io
import json
import os
import random
import shutil
import sqlite3
import string
import time
from contextlib import redirect_stderr, redirect_stdout
from typing import Any

import pytest
from waiting import free_port, new_study, policy_cache, running_app, tiny_prepare, wait_for

ASK_NEVER_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": -1.0, "beta_r": -1.0}
SEED = int(os.environ.get("THRIFTY_FUZZ_SEED", "1234"))


class RawViser:
    """A viser client without a browser: sends whatever it is told, reads the GUI it is given."""

    def __init__(self, port: int) -> None:
        import viser
        from websockets.sync.client import connect

        self.ws = connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            open_timeout=30,
        )
        self.gui: dict[str, dict[str, Any]] = {}  # uuid -> the latest add message
        self.closed = False
        self.send(camera())  # viser counts a client as connected after its first camera message

    def send(self, msg: dict) -> None:
        import msgspec

        self.ws.send(msgspec.msgpack.encode(msg))

    def send_raw(self, data: bytes | str) -> None:
        self.ws.send(data)

    def pump(self, seconds: float = 0.5) -> None:
        import msgspec
        import zstandard
        from websockets.exceptions import ConnectionClosed

        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                frame = self.ws.recv(timeout=max(0.01, end - time.monotonic()))
            except TimeoutError:
                continue
            except ConnectionClosed:
                self.closed = True
                return
            n = int.from_bytes(frame[:8], "little")
            c = int.from_bytes(frame[8:16], "little")
            inner = msgspec.msgpack.decode(
                zstandard.ZstdDecompressor().decompress(frame[16 : 16 + c], max_output_size=n)
            )
            for m in inner["messages"]:
                t = m.get("type", "")
                if t == "GuiRemoveMessage":
                    self.gui.pop(m.get("uuid"), None)
                elif t.startswith("Gui") and "uuid" in m and "props" in m:
                    self.gui[m["uuid"]] = m
                elif t == "GuiUpdateMessage" and m.get("uuid") in self.gui:
                    self.gui[m["uuid"]].setdefault("props", {}).update(m.get("updates", {}))

    def find(self, kind: str, label: str) -> str:
        for uuid, m in self.gui.items():
            if m["type"] == f"Gui{kind}Message" and str(m["props"].get("label", "")).startswith(label):
                return uuid
        raise LookupError(
            f"no {kind} {label!r} among {[(m['type'], m['props'].get('label')) for m in self.gui.values()]}"
        )

    def html_containing(self, text: str) -> str | None:
        for m in self.gui.values():
            content = m["props"].get("content") or ""
            if text in content:
                return content
        return None

    def markdowns(self) -> str:
        return "\n".join(
            str(m["props"].get("_markdown", ""))
            for m in self.gui.values()
            if m["type"] == "GuiMarkdownMessage"
        )

    def update(self, uuid: str, **updates: Any) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": updates})

    def click(self, uuid: str) -> None:
        self.update(uuid, value=True)

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:  # noqa: BLE001 - the fuzzed socket may already be dead
            pass


def camera(**over: Any) -> dict:
    m = {
        "type": "ViewerCameraMessage",
        "wxyz": [1.0, 0.0, 0.0, 0.0],
        "position": [2.0, 0.0, 1.5],
        "fov": 1.0,
        "near": 0.01,
        "far": 100.0,
        "image_height": 600,
        "image_width": 800,
        "look_at": [0.0, 0.0, 0.8],
        "up_direction": [0.0, 0.0, 1.0],
    }
    m.update(over)
    return m


def closes(ws, timeout: float = 15.0) -> bool:
    """True if the server closes ``ws`` within ``timeout``."""
    from websockets.exceptions import ConnectionClosed

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            ws.recv(timeout=0.5)
        except TimeoutError:
            continue
        except ConnectionClosed:
            return True
    return False


def junk_values(rng: random.Random) -> list[Any]:
    return [
        None,
        "",
        "abc",
        "\x00\xff",
        "é" * 5000,
        -1,
        0,
        2**63 - 1,
        -(2**63),
        1e308,
        -1e308,
        float("nan"),
        float("inf"),
        [],
        [1, 2],
        {"a": 1},
        True,
        b"\x00\x01",
        "".join(rng.choice(string.printable) for _ in range(300)),
    ]


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from app.server import ServeConfig

    db = tmp_path_factory.mktemp("fuzz") / "study.db"
    raw = {
        "study": {"name": "fuzz"},
        "defaults": {"fleet_steps": 5000, "robots": 1},
        "practice": {
            "concentration": True,
            "operator_demo": False,
            "robot_gated_episode": False,
            "human_gated_exploration": False,
            "robots": 1,
        },
        # the condition is ended early below: ask_incomplete = true still asks its questionnaire
        "concentration": {"practice_cards": 12, "study_cards": 12},
        "tlx": {"mode": "paper", "ask_incomplete": True},
        "conditions": [{"name": "ThriftyDAgger", "algorithm": "thrifty"}],
    }
    new_study(db, raw, "F1")
    cfg = ServeConfig(
        study=db,
        participant="F1",
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=2.0,
        robots=1,
        debug_endpoint=True,
        prepare=tiny_prepare(),
        threshold_overrides={"thrifty": ASK_NEVER_CEDE},
    )
    yield from running_app(cfg)


@pytest.fixture(scope="module")
def pages(app):
    """The participant page and the experimenter page, as raw viser clients."""
    p = RawViser(app.server.get_port())
    e = RawViser(app.experimenter.server.get_port())
    wait_for(lambda: (p.pump(0.2), app.participant is not None)[1], 30, "the participant")
    yield p, e
    p.close()
    e.close()


def alive(app) -> None:
    """The app still works: its UI loop ticks and a new page gets served."""
    t0 = app.stats["ui_ticks"]
    wait_for(lambda: app.stats["ui_ticks"] > t0 + 5, 20, "the UI loop")
    probe = RawViser(app.server.get_port())
    try:
        wait_for(
            lambda: (probe.pump(0.2), any(m["type"] == "GuiMarkdownMessage" for m in probe.gui.values()))[1],
            20,
            "a new page to get its GUI",
        )
    finally:
        probe.close()


def db_rows(app, sql: str, args: tuple = ()) -> list[tuple]:
    con = sqlite3.connect(f"file:{app.cfg.study}?mode=ro", uri=True, timeout=30)
    try:
        return con.execute(sql, args).fetchall()
    finally:
        con.close()


def bridge_socket(app, page: RawViser):
    """A second socket on the participant page's bridge token: it replaces the page's own."""
    from websockets.sync.client import connect

    html = wait_for(lambda: (page.pump(0.2), page.html_containing("data-thrifty-token"))[1], 20, "the loader")
    token = html.split('data-thrifty-token="', 1)[1].split('"', 1)[0]
    ws = connect(f"ws://127.0.0.1:{app.bridge.port}/ws?token={token}", max_size=None, open_timeout=20)
    hello = json.loads(ws.recv(timeout=10))
    assert hello["t"] == "hello" and hello["client_id"] == app.participant
    return ws


# ----------------------------------------------------------------------------- the side channel
def test_the_key_bridge_survives_junk_floods_and_huge_frames(app, pages):
    rng = random.Random(SEED)
    page, _ = pages
    ctrl = app.controller
    game = ctrl.activity.game
    assert ctrl.activity.kind == "concentration" and game is not None
    ws = bridge_socket(app, page)
    st0 = dict(vars(app.bridge.stats))
    flips0 = game.stats.total_flips
    # junk of every shape; the valid card clicks among it are counted exactly
    valid_flips = 0
    frames: list[Any] = []
    for v in junk_values(rng):
        frames.append(json.dumps({"t": "ui", "n": "flip", "v": v}, default=str))
        frames.append(json.dumps({"t": "key", "k": str(v)[:20], "d": 1, "s": 1, "ts": 1.0}, default=str))
        frames.append(json.dumps({"t": str(v)[:20]}, default=str))
    frames += [
        "",
        "{",
        "[]",
        "null",
        "1e999",
        '{"t": "key"}',
        '{"t":"ui","n":"","v":1}',
        "\ud800".encode("utf-8", "surrogatepass").decode("utf-8", "replace"),
        json.dumps({"t": "ui", "n": "flip" * 20, "v": 1}),
        json.dumps({"t": "ui", "n": "unknown_action", "v": 3}),
        json.dumps([{"t": "key"}] * 50),
        "{" * 500 + "}" * 500,
    ]
    for _ in range(30):
        frames.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))))  # binary frames
        frames.append("".join(rng.choice(string.printable) for _ in range(rng.randrange(1, 300))))
    frames = [f for f in frames if len(f) < 2000]  # bigger frames close the socket (tested below)
    rng.shuffle(frames)
    for i, f in enumerate(frames):
        if i % 25 == 0:
            ws.send(json.dumps({"t": "ui", "n": "flip", "v": rng.randrange(12)}))
            valid_flips += 1
        ws.send(f)
        time.sleep(0.02)  # under the page rate limit (60/s): every frame is looked at
    wait_for(lambda: app.bridge.stats.ui_events - st0["ui_events"] >= valid_flips, 20, "the valid clicks")
    stats = vars(app.bridge.stats)
    assert stats["dropped_binary"] - st0["dropped_binary"] == 30
    assert stats["dropped_invalid"] - st0["dropped_invalid"] >= 60
    assert stats["dropped_rate"] == st0["dropped_rate"]  # every frame was looked at
    assert stats["closed_junk"] == st0["closed_junk"]  # valid frames in between: never "too much junk"
    assert stats["callback_errors"] == st0["callback_errors"]  # the app's callbacks took every value
    # only well-formed card numbers flipped cards; every flip that counted is in the file
    time.sleep(1.0)
    n_flips = game.stats.total_flips - flips0
    assert (
        0
        < n_flips
        <= valid_flips
        + sum(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 12 for v in junk_values(rng))
    )
    recorded = db_rows(app, "SELECT COUNT(*) FROM events WHERE type = 'game_flip'")[0][0]
    assert recorded == game.stats.total_flips
    # a flood of key presses is rate-limited, never queued up without bound
    rate0 = app.bridge.stats.dropped_rate
    for i in range(3000):
        ws.send(json.dumps({"t": "key", "k": "w", "d": 1, "r": 0, "y": 0, "s": 10_000 + i, "ts": 1.0}))
    wait_for(lambda: app.bridge.stats.dropped_rate - rate0 > 2000, 20, "the rate limit")
    # a frame over the size limit closes the socket (the page reconnects); the bridge goes on
    oversize0 = app.bridge.stats.closed_oversize
    ws.send("x" * 1_000_000)
    assert closes(ws)
    wait_for(lambda: app.bridge.stats.closed_oversize == oversize0 + 1, 10, "the oversize count")
    ws2 = bridge_socket(app, page)
    ws2.send(json.dumps({"t": "ui", "n": "flip", "v": 3}))
    ws2.close()
    alive(app)


# ----------------------------------------------------------------------------- GUI callbacks
def test_gui_callbacks_take_malformed_messages_without_harm(app, pages):
    rng = random.Random(SEED + 1)
    page, exp = pages
    exp.pump(1.0)
    ctrl = app.controller
    n_participants = db_rows(app, "SELECT COUNT(*) FROM participant")[0][0]
    # the experimenter page: junk participant IDs are refused with a message, nothing is added
    pid_box = exp.find("Text", "New participant ID")
    add = exp.find("Button", "Add participant")
    for v in ["../../etc", "'; DROP TABLE participant; --", "x" * 5000, "P\x00", "é", "F1", "f1"]:
        exp.update(pid_box, value=v)
        exp.click(add)
        exp.pump(0.3)
    wait_for(lambda: (exp.pump(0.2), "⚠️" in exp.markdowns())[1], 10, "the refusal on the page")
    assert db_rows(app, "SELECT COUNT(*) FROM participant")[0][0] == n_participants
    # every input of the experimenter page gets junk values (type-cast failures stay in viser)
    for uuid, m in list(exp.gui.items()):
        if m["type"] in ("GuiTextMessage", "GuiDropdownMessage"):
            for v in junk_values(rng):
                exp.update(uuid, value=v)
    exp.update(exp.find("Dropdown", "Participant"), value="NOBODY")
    exp.click(exp.find("Button", "Start / resume"))
    exp.click(exp.find("Button", "Start next part"))  # refused: a part is running
    for junk in (
        {"type": "GuiUpdateMessage", "uuid": "no-such-uuid", "updates": {"value": 1}},
        {"type": "GuiUpdateMessage", "uuid": add, "updates": {"no_such_prop": 1}},
        camera(position=[float("nan")] * 3, fov=-1.0, image_width=0),
    ):
        exp.send(junk)
    exp.pump(1.0)
    assert not exp.closed
    assert ctrl is app.controller and ctrl.activity.kind == "concentration"  # nothing changed
    # the participant page: junk camera, unknown message types and undecodable bytes
    page.send(camera(wxyz=[float("nan")] * 4, position=[1e308] * 3, far=-5.0))
    page.pump(0.5)
    for bad in ({"type": "NoSuchMessage", "x": 1}, {"no_type": 1}):
        probe = RawViser(app.server.get_port())
        probe.send(bad)
        probe.pump(1.0)
        probe.close()
    junk = RawViser(app.server.get_port())
    junk.send_raw(bytes(rng.randrange(256) for _ in range(500)))
    assert closes(junk.ws)  # viser closes a connection that sends undecodable bytes
    alive(app)
    # on to the condition, then the questionnaire
    ctrl.complete()
    ctrl.next()
    cond = wait_for(lambda: ctrl.activity.condition, 30, "the condition")
    wait_for(lambda: cond.snapshot().serving is not None, 60, "a help request")
    ctrl.complete()
    ctrl.next()
    assert ctrl.activity.kind == "tlx"
    form = wait_for(
        lambda: (page.pump(0.2), page.html_containing("data-testid='tlx-form'"))[1],
        30,
        "the questionnaire on the page",
    )
    assert " checked" not in form and form.count("type='radio'") == 2 * 5  # nothing pre-set
    # the form's marks and its Submit come over the bridge (ui 'tlx'): junk marks are ignored,
    # and every Submit before both scales are marked is refused (the page says what is missing)
    ws = bridge_socket(app, page)
    errors0 = app.bridge.stats.callback_errors
    junk = [v for v in junk_values(rng)] + [
        "r:0:mental_demand:0",
        "r:0:mental_demand:6",
        "r:1:frustration:3",
        "r:0:effort:3",
        "p:0:effort",
        "r:0:frustration:2.5",
        "r:-1:frustration:3",
        "r::frustration:3",
        "r:0:frustration:" + "9" * 40,
        "submit ",
    ]
    for v in junk:
        frame = json.dumps({"t": "ui", "n": "tlx", "v": v}, default=str)
        if len(frame) >= 2000:
            continue  # bigger frames close the socket (the other test shows it)
        ws.send(frame)
        ws.send(json.dumps({"t": "ui", "n": "tlx", "v": "submit"}))
        time.sleep(0.05)  # under the page rate limit
    ws.send(json.dumps({"t": "ui", "n": "tlx", "v": "r:0:mental_demand:2"}))
    ws.send(json.dumps({"t": "ui", "n": "tlx", "v": "submit"}))  # frustration is still missing
    wait_for(
        lambda: (page.pump(0.2), page.html_containing("Not answered yet: Part 1 of 1: Frustration"))[1],
        20,
        "the refusal naming the missing scale",
    )
    page.pump(1.0)
    assert ctrl.activity.kind == "tlx"  # no junk answer was stored
    assert db_rows(app, "SELECT COUNT(*) FROM tlx") == [(0,)]
    assert ctrl.activity.questionnaire.ratings == {0: {"mental_demand": 2}}
    assert app.bridge.stats.callback_errors == errors0
    # a viser-side click cannot answer either (no slider, no viser Submit button)
    assert not [m for m in page.gui.values() if m["type"] == "GuiSliderMessage"]
    # and valid answers are stored exactly
    ws.send(json.dumps({"t": "ui", "n": "tlx", "v": "r:0:frustration:5"}))
    ws.send(json.dumps({"t": "ui", "n": "tlx", "v": "submit"}))
    wait_for(lambda: ctrl.activity.kind == "done", 20, "the answers to be stored")
    ws.close()
    assert sorted(r[0] for r in db_rows(app, "SELECT value FROM tlx")) == [2, 5]
    with sqlite3.connect(str(app.cfg.study)) as con:
        assert con.execute("PRAGMA quick_check").fetchone()[0] == "ok"
    alive(app)


# ----------------------------------------------------------------------------- the CLI
def run_cli(argv: list[str]) -> tuple[int, str]:
    from app.cli import main

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # tyro's usage errors
            rc = exc.code if isinstance(exc.code, int) else 2
    return rc, out.getvalue() + err.getvalue()


def run_bot_cli(argv: list[str]) -> tuple[int, str]:
    return run_cli(["bot", *argv])  # `thrifty-study bot ...`


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["serve", "--port", "-5", "--demo"], "--port must be 0..65535"),
        (["serve", "--port", "99999", "--demo"], "--port must be 0..65535"),
        (["serve", "--port", "abc", "--demo"], ""),
        (["serve", "--robots", "0", "--demo"], "--robots must be 1..12"),
        (["serve", "--speed", "-1", "--demo"], "--speed must be >= 0"),
        (["serve", "--speed", "nan-ish", "--demo"], ""),
        (["serve", "--host", "0.0.0.0", "--demo"], "--token"),
        (["serve", "--port", "9000", "--bridge-port", "9000", "--demo"], "must differ"),
        (["serve"], "--study"),
        (["study", "add", "--db", "/nonexistent/dir/x.db"], "no study database"),
        (["study", "add", "/nonexistent/dir/x.db"], ""),
        (["export", "--study", "/nonexistent.db", "--out", "/tmp/out-x"], "no study database"),
        (["serve", "--demo", "--no-such-flag"], ""),
        (["\x00junk"], ""),
        (["serve", "--port", "1" * 5000, "--demo"], ""),
    ],
)
def test_cli_flags_with_junk_give_one_clear_error(argv, needle):
    rc, text = run_cli(argv)
    assert rc == 2, text
    assert "Traceback" not in text
    assert needle in text


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--url", "ftp://x"], "--url must be an http"),
        (["--url", "http://"], "has no host"),
        (["--url", "http://127.0.0.1:99999"], "Port out of range"),
        (["--url", "http://127.0.0.1:1", "--memory", "2"], "--memory must be in [0, 1]"),
        (["--url", "http://127.0.0.1:1", "--reaction-s", "-1"], "--reaction-s must be 0..3600"),
        (["--url", "http://127.0.0.1:1", "--tlx-value", "1000"], "--tlx-value must be 0..100"),
        (["--url", "http://127.0.0.1:1", "--max-minutes", "0"], "--max-minutes"),
        (["--url", "http://127.0.0.1:1", "--participant", "../x"], "participant ID"),
        (["--url", "http://127.0.0.1:1", "--participant", "P1"], "--participant needs --experimenter-url"),
        (["--url", "http://127.0.0.1:1", "--chromium", "/no/such/chromium"], "no such file"),
        (["--url", "http://127.0.0.1:1", "--render-dpr", "0"], "--render-dpr must be 0.1..4"),
        (["--url", "http://127.0.0.1:1", "--render-dpr", "nan"], "--render-dpr must be 0.1..4"),
        (["--url", "http://127.0.0.1:1", "--render-dpr", "5"], "--render-dpr must be 0.1..4"),
        (["--url", "http://127.0.0.1:1", "--report", "/proc/version/r.json"], "is not a folder"),
        pytest.param(
            ["--url", "http://127.0.0.1:1"],
            "cannot open http://127.0.0.1:1",
            marks=pytest.mark.skipif(
                shutil.which("chromium") is None,
                reason="Debian chromium is not installed (the bot needs it to try the URL)",
            ),
        ),
        (["--url"], ""),
        (["--url", "http://x", "--key-interval-s", "fast"], ""),
    ],
)
def test_bot_flags_with_junk_give_one_clear_error(argv, needle):
    rc, text = run_bot_cli(argv)
    assert rc == 2, text
    assert "Traceback" not in text
    assert needle in text
