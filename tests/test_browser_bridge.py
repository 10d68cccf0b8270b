"""The key bridge (app/bridge.py + web_assets/bridge.js).

Two parts:

* socket-level tests (no browser): tokens, junk frames, floods, oversize frames, arming;
* ``@pytest.mark.browser`` tests in real headless Chromium (Debian ``chromium`` + Playwright):
  keys typed with ``page.keyboard`` reach Python with the page's viser client id, an armed page
  keeps W from moving viser's camera (and an unarmed one does not), typing into a viser text
  field sends nothing, space on a focused button drives the gripper and not the button, digits
  arrive, a chime plays only after one click, and the keydown -> Python latency.

Run: ``.venv/bin/pytest tests/test_browser_bridge.py -x -q`` (add ``-s`` to see latencies).
"""

from __future__ import annotations

import json
import shutil
import socket
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from waiting import BROWSER_ARGS, headless_chromium

from app.bridge import BRIDGE_KEYS, BridgeError, KeyBridge, KeyEvent, parse_key_message

CHROMIUM = shutil.which("chromium")


class Recorder:
    """Thread-safe sink for on_key callbacks."""

    def __init__(self) -> None:
        self.events: list[KeyEvent] = []
        self.pages: list[tuple[int, bool]] = []
        self._cond = threading.Condition()

    def on_key(self, client_id: int, event: KeyEvent) -> None:
        assert client_id == event.client_id
        with self._cond:
            self.events.append(event)
            self._cond.notify_all()

    def on_page(self, client_id: int, connected: bool) -> None:
        with self._cond:
            self.pages.append((client_id, connected))
            self._cond.notify_all()

    def of(self, client_id: int) -> list[KeyEvent]:
        with self._cond:
            return [e for e in self.events if e.client_id == client_id]

    def wait(self, pred: Callable[[], bool], timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def wait_count(self, client_id: int, n: int, timeout: float = 5.0) -> list[KeyEvent]:
        self.wait(lambda: len([e for e in self.events if e.client_id == client_id]) >= n, timeout)
        return self.of(client_id)


def _wait_until(pred: Callable[[], bool], timeout: float = 5.0, step: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


# ---------------------------------------------------------------------------------------------
# Socket-level tests (no browser)
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def bare_bridge() -> Iterator[tuple[KeyBridge, Recorder]]:
    rec = Recorder()
    bridge = KeyBridge(None, on_key=rec.on_key, on_page=rec.on_page, rate_hz=50, burst=40, max_invalid=30)
    try:
        yield bridge, rec
    finally:
        bridge.close()


def _connect(bridge: KeyBridge, token: str | None) -> Any:
    from websockets.sync.client import connect

    query = "" if token is None else f"?token={token}"
    return connect(f"ws://127.0.0.1:{bridge.port}/ws{query}", open_timeout=5, max_size=2**20)


def _key(k: str, down: bool, seq: int, **extra: Any) -> str:
    msg = {"t": "key", "k": k, "d": int(down), "r": 0, "s": seq, "ts": time.time() * 1000}
    msg.update(extra)
    return json.dumps(msg)


def test_parse_key_message_rejects_bad_fields() -> None:
    good = {"t": "key", "k": "w", "d": 1, "r": 0, "s": 3, "ts": 1.0}
    ev = parse_key_message(good, 4, 2.0)
    assert ev is not None and (ev.key, ev.down, ev.seq, ev.client_id) == ("w", True, 3, 4)
    assert BRIDGE_KEYS == frozenset("wasdrfcv") | {"space"} | frozenset("123456789")
    for bad in (
        {**good, "k": "q"},
        {**good, "k": "W"},
        {**good, "k": "0"},
        {**good, "k": ["w"]},
        {**good, "d": 2},
        {**good, "d": "yes"},
        {**good, "s": -1},
        {**good, "s": True},
        {**good, "s": 1.5},
        {**good, "ts": float("nan")},
        {**good, "ts": "now"},
        {k: v for k, v in good.items() if k != "d"},
    ):
        assert parse_key_message(bad, 4, 2.0) is None, bad


def test_unauthenticated_socket_is_refused(bare_bridge: tuple[KeyBridge, Recorder]) -> None:
    from websockets.exceptions import InvalidStatus

    bridge, _ = bare_bridge
    for token in (None, "bogus", ""):
        with pytest.raises(InvalidStatus) as info:
            _connect(bridge, token)
        assert info.value.response.status_code == 403
    assert bridge.stats.refused == 3
    # A revoked token stops working.
    tok = bridge.issue_token(5)
    _connect(bridge, tok).close()
    bridge.revoke(5)
    with pytest.raises(InvalidStatus):
        _connect(bridge, tok)


def test_static_assets_served_and_nothing_else(bare_bridge: tuple[KeyBridge, Recorder]) -> None:
    import urllib.error
    import urllib.request

    bridge, _ = bare_bridge
    with urllib.request.urlopen(f"{bridge.origin}/bridge.js", timeout=5) as resp:
        body = resp.read().decode()
        assert resp.headers["Content-Type"].startswith("text/javascript")
    assert "__thriftyBridge" in body
    for path in ("/../app/bridge.py", "/nope.js", "/%2e%2e/pyproject.toml"):
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(f"{bridge.origin}{path}", timeout=5)
        assert info.value.code == 404
        info.value.close()


def test_keys_junk_and_arming(bare_bridge: tuple[KeyBridge, Recorder]) -> None:
    bridge, rec = bare_bridge
    unarmed: list[KeyEvent] = []
    bridge.on_unarmed_key = lambda cid, ev: unarmed.append(ev)
    tok = bridge.issue_token(7)
    ws = _connect(bridge, tok)
    hello = json.loads(ws.recv(timeout=5))
    assert hello["t"] == "hello" and hello["client_id"] == 7 and hello["armed"] is False
    assert set(hello["keys"]) == set("wasdrfcv") | {"space"}
    assert bridge.wait_for_page(7, 5.0) and bridge.connected_clients() == [7]
    # Unarmed: teleop key downs are dropped here, digits pass.
    ws.send(_key("w", True, 1))
    ws.send(_key("4", True, 2))
    assert [e.key for e in rec.wait_count(7, 1)] == ["4"]
    assert bridge.stats.dropped_unarmed == 1
    # ... and handed to on_unarmed_key instead (the app records it as not applied)
    assert [(e.key, e.down) for e in unarmed] == [("w", True)]
    # Arm: the page is told, keys flow.
    assert bridge.arm(7, True) is True
    assert json.loads(ws.recv(timeout=5)) == {"t": "arm", "armed": True}
    # Junk: binary, bad JSON, JSON that is not an object, unknown type, unknown key.
    ws.send(b"\x00\x01binary")
    ws.send("{not json")
    ws.send("[1, 2, 3]")
    ws.send(json.dumps({"t": "explode", "s": 3}))
    ws.send(_key("q", True, 4))
    ws.send(_key("w", True, 5))
    ws.send(_key("w", False, 6))
    events = rec.wait_count(7, 3)
    assert [(e.key, e.down) for e in events] == [("4", True), ("w", True), ("w", False)]
    assert bridge.stats.dropped_binary == 1
    assert bridge.stats.dropped_invalid == 4
    page = bridge.page(7)
    assert page is not None and page.armed and page.key_events == 3
    ws.close()
    assert _wait_until(lambda: bridge.connected_clients() == [])
    assert rec.wait(lambda: (7, False) in rec.pages)
    with pytest.raises(BridgeError):
        bridge.arm(99, True)


def test_flood_oversize_and_callback_errors_never_kill_the_bridge(
    bare_bridge: tuple[KeyBridge, Recorder],
) -> None:
    from websockets.exceptions import ConnectionClosed

    bridge, rec = bare_bridge
    tok = bridge.issue_token(8)
    bridge.arm(8, True)
    ws = _connect(bridge, tok)
    ws.recv(timeout=5)  # hello
    # Flood: 400 frames at once against a 40-frame burst / 50 Hz bucket.
    for i in range(400):
        ws.send(_key("a", i % 2 == 0, i + 1))
    assert _wait_until(lambda: bridge.stats.dropped_rate + len(rec.of(8)) >= 400, 10.0)
    delivered = len(rec.of(8))
    assert bridge.stats.dropped_rate >= 300 and 40 <= delivered < 100
    # Once the bucket refills, the next frame is accepted and every frame dropped before it
    # shows up as a sequence gap.
    time.sleep(0.5)
    ws.send(_key("a", False, 401))
    assert rec.wait(lambda: rec.of(8)[-1].seq == 401)
    page = bridge.page(8)
    assert page is not None and page.last_seq == 401
    assert page.seq_gaps == bridge.stats.dropped_rate == 401 - page.key_events
    # An oversized frame closes that socket (1009) ...
    ws.send("x" * 5000)
    with pytest.raises(ConnectionClosed):
        for _ in range(10):
            ws.recv(timeout=5)
    assert _wait_until(lambda: bridge.stats.closed_oversize == 1)
    # ... but the bridge lives on: a callback that raises is counted, not fatal.
    bridge.on_key = lambda cid, ev: 1 / 0
    ws2 = _connect(bridge, tok)
    ws2.recv(timeout=5)
    time.sleep(1.0)  # refill the bucket
    ws2.send(_key("d", True, 1))
    assert _wait_until(lambda: bridge.stats.callback_errors == 1)
    bridge.on_key = rec.on_key
    ws2.send(_key("d", False, 2))
    assert rec.wait(lambda: rec.of(8)[-1].key == "d" and not rec.of(8)[-1].down)
    # A page that only sends junk is disconnected (max_invalid=30 in a row).
    time.sleep(1.0)
    for _ in range(35):
        ws2.send("junk")
    with pytest.raises(ConnectionClosed):
        for _ in range(300):
            ws2.recv(timeout=5)
    assert _wait_until(lambda: bridge.stats.closed_junk == 1)


def test_close_is_clean_and_idempotent() -> None:
    before = {t.name for t in threading.enumerate()}
    bridge = KeyBridge(None)
    port = bridge.port
    tok = bridge.issue_token(1)
    ws = _connect(bridge, tok)
    ws.recv(timeout=5)
    bridge.close()
    bridge.close()
    assert json.loads(ws.recv(timeout=5)) == {"t": "close"}
    ws.close()
    assert "thrifty-key-bridge" not in {t.name for t in threading.enumerate()} - before
    with socket.socket() as s:  # nothing listens on the port any more
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()
    with pytest.raises(BridgeError):
        bridge.issue_token(2)


def test_bad_arguments_raise_bridge_error() -> None:
    with pytest.raises(BridgeError, match="port"):
        KeyBridge(None, port=70000)
    with pytest.raises(BridgeError, match="public_origin"):
        KeyBridge(None, public_origin="ftp://x")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(BridgeError, match="cannot listen"):
            KeyBridge(None, port=s.getsockname()[1])


# ---------------------------------------------------------------------------------------------
# Real Chromium
# ---------------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class App:
    """A viser server with a bridge and a small per-client GUI, for the browser tests."""

    def __init__(self) -> None:
        import viser

        self.port = _free_port()
        self.server = viser.ViserServer(host="127.0.0.1", port=self.port, verbose=False)
        self.rec = Recorder()
        self.bridge = KeyBridge(self.server, on_key=self.rec.on_key, on_page=self.rec.on_page)
        self.texts: dict[int, Any] = {}
        self.clicks: dict[int, int] = {}
        self.camera_updates: dict[int, int] = {}

        @self.server.on_client_connect
        def _(client: Any) -> None:
            cid = client.client_id
            self.clicks[cid] = 0
            self.camera_updates[cid] = 0
            self.texts[cid] = client.gui.add_text("Notes", initial_value="note:")
            button = client.gui.add_button("Ping")

            @button.on_click
            def _(_: Any) -> None:
                self.clicks[cid] += 1

            @client.camera.on_update
            def _(_: Any) -> None:
                self.camera_updates[cid] += 1

    def close(self) -> None:
        self.bridge.close()
        self.server.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    pytest.importorskip("playwright.sync_api", reason="playwright (python) is not installed")
    yield from headless_chromium(BROWSER_ARGS)


@pytest.fixture(scope="module")
def app() -> Iterator[App]:
    a = App()
    try:
        yield a
    finally:
        a.close()


@pytest.fixture
def page(browser: Any, app: App) -> Iterator[tuple[Any, int]]:
    """A fresh page (= a fresh viser client) whose bridge socket is up: (page, client id)."""
    context = browser.new_context(viewport={"width": 1100, "height": 700})
    pg = context.new_page()
    try:
        pg.goto(f"http://127.0.0.1:{app.port}/")
        pg.wait_for_selector("text=Connected", timeout=20000)
        pg.wait_for_function(
            "window.__thriftyBridge && window.__thriftyBridge.state.connected"
            " && window.__thriftyBridge.state.clientId !== null",
            timeout=10000,
        )
        cid = int(pg.evaluate("window.__thriftyBridge.state.clientId"))
        assert cid in app.server.get_clients()
        assert app.bridge.wait_for_page(cid, 5.0)
        yield pg, cid
    finally:
        context.close()


@pytest.mark.browser
def test_keys_arrive_with_the_right_client_id(page: tuple[Any, int], app: App) -> None:
    pg, cid = page
    # Disarmed: digits arrive, teleop keys do not (the page does not even send them).
    pg.keyboard.press("2")
    pg.keyboard.press("w")
    evs = app.rec.wait_count(cid, 2)
    assert [(e.key, e.down) for e in evs] == [("2", True), ("2", False)]
    assert app.bridge.arm(cid, True)
    pg.wait_for_function("window.__thriftyBridge.state.armed === true", timeout=5000)
    for key in ("w", "a", "s", "d", "r", "f", "c", "v", " ", "9"):
        pg.keyboard.press(key)
    evs = app.rec.wait_count(cid, 2 + 20)
    got = [(e.key, e.down) for e in evs[2:]]
    expected = []
    for key in ("w", "a", "s", "d", "r", "f", "c", "v", "space", "9"):
        expected += [(key, True), (key, False)]
    assert got == expected
    assert all(e.client_id == cid for e in evs)
    seqs = [e.seq for e in evs]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    # Shift+W is still "w"; Ctrl+W (a browser shortcut) is never a teleop key.
    pg.keyboard.press("Shift+W")
    pg.keyboard.press("Control+a")
    evs = app.rec.wait_count(cid, 24)
    time.sleep(0.2)
    assert [(e.key, e.down) for e in app.rec.of(cid)[22:]] == [("w", True), ("w", False)]
    # Holding a key: the second keydown is an auto-repeat (Playwright sets repeat like a browser).
    pg.keyboard.down("f")
    pg.keyboard.down("f")
    pg.keyboard.up("f")
    evs = app.rec.wait_count(cid, 27)
    assert [(e.key, e.down, e.repeat) for e in evs[24:]] == [
        ("f", True, False), ("f", True, True), ("f", False, False)
    ]  # fmt: skip
    # Another page is another client: its keys carry its own id.
    other = pg.context.new_page()
    other.goto(f"http://127.0.0.1:{app.port}/")
    other.wait_for_function("window.__thriftyBridge && window.__thriftyBridge.state.connected", timeout=20000)
    other_id = int(other.evaluate("window.__thriftyBridge.state.clientId"))
    assert other_id != cid
    other.keyboard.press("5")
    assert [e.key for e in app.rec.wait_count(other_id, 2)] == ["5", "5"]
    assert len(app.rec.of(cid)) == 27
    other.close()


@pytest.mark.browser
def test_armed_w_does_not_move_the_camera(page: tuple[Any, int], app: App) -> None:
    pg, cid = page
    client = app.server.get_clients()[cid]
    pg.mouse.move(400, 350)  # hover the canvas, as a participant would
    # The first camera message waits for the page's first WebGL frames: software WebGL on a
    # loaded 2-core machine took more than 30 s here once (2026-12-17, two protocol runs beside).
    assert _wait_until(lambda: app.camera_updates[cid] > 0, 90.0), "no camera state from the page"

    def hold_w(seconds: float) -> float:
        time.sleep(0.3)
        before = client.camera.position.copy()
        pg.keyboard.down("w")
        time.sleep(seconds)
        pg.keyboard.up("w")
        time.sleep(0.6)  # let the (throttled) camera message arrive
        after = client.camera.position.copy()
        return float(((after - before) ** 2).sum() ** 0.5)

    # Control: unarmed, viser's camera flies forward (2 units/s).
    moved_unarmed = hold_w(0.8)
    assert moved_unarmed > 0.4, f"camera moved only {moved_unarmed:.3f} with W held, unarmed"
    app.bridge.arm(cid, True)
    pg.wait_for_function("window.__thriftyBridge.state.armed === true", timeout=5000)
    n0 = len(app.rec.of(cid))
    moved_armed = hold_w(1.0)
    assert moved_armed < 1e-4, f"armed W moved the camera by {moved_armed:.4f}"
    evs = app.rec.wait_count(cid, n0 + 2)[n0:]
    assert [(e.key, e.down) for e in evs] == [("w", True), ("w", False)]
    assert pg.evaluate("window.__thriftyBridge.state.stopped") >= 2


@pytest.mark.browser
def test_typing_in_a_text_field_sends_no_keys(page: tuple[Any, int], app: App) -> None:
    pg, cid = page
    app.bridge.arm(cid, True)
    pg.wait_for_function("window.__thriftyBridge.state.armed === true", timeout=5000)
    field = pg.locator("input[value='note:']")
    field.click()
    pg.keyboard.type("wasd rfcv 123")
    assert _wait_until(lambda: app.texts[cid].value == "note:wasd rfcv 123", 5.0), app.texts[cid].value
    time.sleep(0.2)
    assert app.rec.of(cid) == []
    assert pg.evaluate("window.__thriftyBridge.state.ignoredTyping") >= 12
    # Leave the field (click the canvas): keys drive the robot again.
    pg.mouse.click(300, 400)
    pg.keyboard.press("d")
    assert [(e.key, e.down) for e in app.rec.wait_count(cid, 2)] == [("d", True), ("d", False)]


@pytest.mark.browser
def test_space_on_a_focused_button_toggles_gripper_not_button(page: tuple[Any, int], app: App) -> None:
    pg, cid = page
    pg.get_by_role("button", name="Ping").click()
    assert _wait_until(lambda: app.clicks[cid] == 1)
    # Control: unarmed, space on the focused button clicks it again.
    pg.keyboard.press(" ")
    assert _wait_until(lambda: app.clicks[cid] == 2)
    app.bridge.arm(cid, True)
    pg.wait_for_function("window.__thriftyBridge.state.armed === true", timeout=5000)
    pg.keyboard.press(" ")
    evs = app.rec.wait_count(cid, 2)
    assert [(e.key, e.down) for e in evs] == [("space", True), ("space", False)]
    time.sleep(0.3)
    assert app.clicks[cid] == 2


@pytest.mark.browser
def test_blur_releases_held_keys(page: tuple[Any, int], app: App) -> None:
    pg, cid = page
    app.bridge.arm(cid, True)
    pg.wait_for_function("window.__thriftyBridge.state.armed === true", timeout=5000)
    pg.keyboard.down("r")
    app.rec.wait_count(cid, 1)
    pg.evaluate("window.dispatchEvent(new Event('blur'))")
    evs = app.rec.wait_count(cid, 2)
    assert [(e.key, e.down, e.synthetic) for e in evs] == [("r", True, False), ("r", False, True)]
    pg.keyboard.up("r")  # the real keyup after the synthetic one is not sent twice
    time.sleep(0.2)
    assert len(app.rec.of(cid)) == 2


@pytest.mark.browser
def test_chime_is_blocked_until_one_click_then_plays(page: tuple[Any, int], app: App) -> None:
    pg, cid = page

    def chimes() -> dict[str, int]:
        return pg.evaluate("window.__thriftyChimes")

    assert pg.locator("#thrifty-sound-prompt").is_visible()
    assert app.bridge.chime(cid) == 1
    pg.wait_for_function("window.__thriftyChimes.requested === 1", timeout=5000)
    assert chimes()["played"] == 0 and chimes()["blocked"] == 1
    assert _wait_until(lambda: app.bridge.page(cid).chimes_blocked == 1)  # type: ignore[union-attr]  # the page exists once connected
    pg.locator("#thrifty-sound-prompt").click()
    assert _wait_until(lambda: app.bridge.page(cid).audio_unlocked, 5.0)  # type: ignore[union-attr]  # the page exists once connected
    assert pg.locator("#thrifty-sound-prompt").count() == 0
    assert app.bridge.chime(None) >= 1  # broadcast reaches this page too
    pg.wait_for_function("window.__thriftyChimes.played === 1", timeout=5000)
    assert chimes()["blocked"] == 1
    assert _wait_until(lambda: app.bridge.page(cid).chimes_played == 1)  # type: ignore[union-attr]  # the page exists once connected
    # The audio clock ran through the chime: it was rendered, not just scheduled.
    pg.wait_for_function("window.__thriftyChimes.completed === 1", timeout=5000)
    st = pg.evaluate("window.__thriftyBridge.state.audioState")
    assert st == "running"


@pytest.mark.browser
def test_keydown_to_python_latency(page: tuple[Any, int], app: App) -> None:
    """Median/p95 over 50 presses; printed, not asserted (2 shared cores: noisy)."""
    pg, cid = page
    app.bridge.arm(cid, True)
    pg.wait_for_function("window.__thriftyBridge.state.armed === true", timeout=5000)
    page_to_py: list[float] = []
    issue_to_py: list[float] = []
    n = 50
    for _ in range(n):
        before = len(app.rec.of(cid))
        t0 = time.time()
        pg.keyboard.down("d")
        evs = app.rec.wait_count(cid, before + 1, 5.0)
        down = evs[before]
        assert down.key == "d" and down.down
        page_to_py.append(down.latency_ms)
        issue_to_py.append((down.received_time - t0) * 1000.0)
        pg.keyboard.up("d")
        app.rec.wait_count(cid, before + 2, 5.0)
        time.sleep(0.02)
    assert len(app.rec.of(cid)) == 2 * n
    p95 = lambda xs: sorted(xs)[int(0.95 * (len(xs) - 1))]  # noqa: E731 - a one-line local helper
    report = {
        "page_keydown_to_python_ms": {
            "median": round(statistics.median(page_to_py), 2), "p95": round(p95(page_to_py), 2)
        },
        "playwright_issue_to_python_ms": {
            "median": round(statistics.median(issue_to_py), 2), "p95": round(p95(issue_to_py), 2)
        },
        "presses": n,
    }  # fmt: skip
    print("\nkey latency:", json.dumps(report))
    assert all(x > -50 for x in page_to_py)  # same machine, same clock (sanity, not timing)
