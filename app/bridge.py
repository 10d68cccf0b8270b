"""A side channel between each viser page and Python: key down/up events in, chimes out.

viser 1.1.1 sends no key-up events to Python and its camera eats W/A/S/D, so each page gets a
small script (``web_assets/bridge.js``) that listens to the keyboard itself and talks to a
websocket server run here, on its own port and thread.

How the script gets into the page: on every viser client connect, :class:`KeyBridge` adds
``web_assets/bridge_loader.html`` to that client's GUI with ``client.gui.add_html`` (public
API). viser renders the HTML with ``innerHTML``, so a ``<script>`` tag would not run, but an
``<img>`` whose ``src`` fails to load runs its inline ``onerror`` handler; that handler appends
a ``<script src="http://<page host>:<bridge port>/bridge.js">`` to ``<head>``. The loader
carries a fresh random token per viser client; the script sends it when it opens
``ws://<host>:<port>/ws?token=...``, so the bridge knows which viser client every key came from
and refuses (HTTP 403) pages without a valid token. Tokens die when their viser client
disconnects (every reload is a new client and a new token).

Operator seats: the socket URL may carry ``seat=K`` (``bridge.js`` takes it from the page
URL's ``?seat=``); it is kept as :attr:`PageState.seat_request` for the app (app.roles).

Messages (JSON text frames, each a frozen dataclass of ``app/wire.py`` or a :class:`KeyEvent`;
binary frames, unknown types and bad fields are counted, dropped):

* page -> Python: ``{"t": "key", "k": "w", "d": 1, "r": 0, "y": 0, "s": 17, "ts": 1.7e12,
  "rb": 1, "v": 4}`` (key, down, auto-repeat, synthetic release after a window blur, page
  sequence number, page time in ms since the epoch, the robot the page showed when the key
  was pressed (-1: none) and the view number it had confirmed); ``{"t": "audio", "unlocked":
  1}``; ``{"t": "chime_ack", "played": 0|1}``; ``{"t": "view_ack", "v": 4, "rb": 1}`` (the
  page shows view 4: robot 1).
* Python -> page: ``hello`` (client id, teleop keys, armed, show sound prompt, camera keys
  locked), ``arm``, ``view`` (the teleop view now shows robot ``robot``, view number ``v``;
  the page puts "Now: Robot N" into its own DOM, waits for two animation frames and answers
  ``view_ack``), ``ready`` (view ``v`` passed its lockout: keys now count), ``dropped`` (a key
  the page sent was not applied: ``served``, ``shown``), ``chime``, ``prompt``, ``camera``
  (lock or unlock W/A/S/D for viser's camera), ``msg`` (anything for page code: a
  ``thrifty-bridge-message`` DOM event), ``close``.

Teleop views (:meth:`KeyBridge.show_view`): the app tells the page which robot the teleop
view shows; a key counts only when it carries the view number the page confirmed, that
view's robot, and arrives ``lockout_s`` or more after the confirmation
(:meth:`KeyBridge.key_hold`). The app drops (and records) every other key.

Access token (``access_token``, the app's ``serve --token``): when set, a page's socket is
refused (HTTP 403) unless it also sends ``access=<token>``; ``bridge.js`` takes it from the page
URL's ``?token=`` (``location.search``). A refused page with a valid page token is reported to
``on_denied(client_id)`` so the app can tell that page "access denied".

Debug endpoint (``debug_state``, the app's ``serve --debug-endpoint``): ``GET
/debug/state?token=T`` returns ``debug_state()`` as JSON when ``T`` is the access token (or,
with no access token, a live page token); 403 otherwise; 404 when the endpoint is off (the
default). It exists for ``thrifty-study bot`` (docs/RELIABILITY.md).

Callbacks (``on_key``, ``on_page``, ``on_denied``) run on the bridge's event-loop thread: keep
them short and thread-safe (put the event on a queue). The bridge never lets a page crash it:
every frame is size-limited (``max_message_bytes``), rate-limited per page (token bucket), and
validated; a page that keeps sending junk is disconnected.
"""

from __future__ import annotations

import asyncio
import html
import json
import logging
import math
import mimetypes
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from app import wire
from thrifty_core.errors import ThriftyError
from thrifty_core.keys import TELEOP_KEYS

log = logging.getLogger("thrifty.bridge")

WEB_ASSETS = Path(__file__).resolve().parent.parent / "web_assets"
DIGIT_KEYS: tuple[str, ...] = tuple(str(d) for d in range(1, 10))
BRIDGE_KEYS: frozenset[str] = frozenset(TELEOP_KEYS) | frozenset(DIGIT_KEYS)
ASSET_VERSION = "4"

_CONTENT_TYPES = {
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".wav": "audio/wav",
    ".html": "text/html; charset=utf-8",
    ".json": "application/json",
}


class BridgeError(ThriftyError):
    """The key bridge could not start, or was used wrongly."""


@dataclass(frozen=True)
class KeyEvent:
    """One key transition from one page.

    ``key`` is a teleop key (``w a s d r f c v space``) or a digit ``1``..``9``.
    ``synthetic`` marks a release the page made up because the window lost focus (or teleop
    was disarmed) while the key was held. ``client_time_ms`` is the page's clock (ms since
    the epoch), ``received_time`` Python's ``time.time()`` when the frame was decoded.
    """

    client_id: int
    key: str
    down: bool
    repeat: bool
    synthetic: bool
    seq: int
    client_time_ms: float
    received_time: float
    shown_robot: int | None = None  # the robot the page's teleop view showed (None: none)
    view: int | None = None  # the view number the page had confirmed when it was pressed

    @property
    def latency_ms(self) -> float:
        """Page keydown handler -> Python decode, in ms (same machine: same clock)."""
        return self.received_time * 1000.0 - self.client_time_ms


@dataclass
class PageState:
    """What the bridge knows about one viser client's page."""

    client_id: int
    connected: bool = False
    armed: bool = False
    audio_unlocked: bool = False
    chimes_sent: int = 0
    chimes_played: int = 0
    chimes_blocked: int = 0
    key_events: int = 0
    last_seq: int = 0
    seq_gaps: int = 0  # page sequence numbers skipped (frames lost on the page side)
    connects: int = 0
    view: int = 0  # number of the last teleop view sent (show_view); 0: none yet
    view_robot: int | None = None  # the robot that view shows
    view_acked: int = 0  # the last view number the page confirmed it shows
    view_acked_at: float | None = None  # time.monotonic() of that confirmation
    ready_sent: int = 0  # the last view number told "ready" (lockout over)
    camera_locked: bool = False  # W/A/S/D never reach viser's camera on this page
    seat_request: str | None = None  # the ?seat= its socket carried (app.roles: the seat it asks for)


@dataclass
class BridgeStats:
    """Counters over the bridge's lifetime (read with :attr:`KeyBridge.stats`)."""

    http_served: int = 0
    http_not_found: int = 0
    refused: int = 0  # websocket handshakes without a valid token
    refused_access: int = 0  # ... of which had a page token but not the access token
    debug_served: int = 0  # /debug/state answers
    debug_refused: int = 0  # /debug/state requests without a valid token
    connections: int = 0
    messages: int = 0  # text frames accepted for decoding
    key_events: int = 0  # key events delivered to on_key
    ui_events: int = 0  # UI actions (e.g. card clicks) delivered to on_ui
    dropped_rate: int = 0  # frames over the per-page rate limit
    dropped_binary: int = 0
    dropped_invalid: int = 0  # bad JSON, unknown type or key, bad fields
    dropped_unarmed: int = 0  # teleop keys from a page that is not armed
    view_acks: int = 0  # teleop views the pages confirmed
    closed_oversize: int = 0  # connections closed for a frame over max_message_bytes
    closed_junk: int = 0  # connections closed after too many invalid frames
    callback_errors: int = 0


@dataclass
class _TokenBucket:
    rate: float
    burst: float
    tokens: float = 0.0
    stamp: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        self.tokens = self.burst

    def take(self) -> bool:
        t = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (t - self.stamp) * self.rate)
        self.stamp = t
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


def _as_flag(value: Any) -> bool | None:
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    return None


def parse_key_message(msg: Mapping[str, Any], client_id: int, received_time: float) -> KeyEvent | None:
    """Validate a page's ``{"t": "key", ...}`` message; None if any field is wrong."""
    key = msg.get("k")
    if not isinstance(key, str) or key not in BRIDGE_KEYS:
        return None
    down = _as_flag(msg.get("d"))
    repeat = _as_flag(msg.get("r", 0))
    synthetic = _as_flag(msg.get("y", 0))
    seq = msg.get("s")
    ts = msg.get("ts")
    shown = msg.get("rb", -1)
    view = msg.get("v")
    if down is None or repeat is None or synthetic is None:
        return None
    if shown is None:
        shown = -1
    if not isinstance(shown, int) or isinstance(shown, bool) or not -1 <= shown < 64:
        return None
    if view is not None and (not isinstance(view, int) or isinstance(view, bool) or not 0 <= view < 2**53):
        return None
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq < 2**53:
        return None
    if not isinstance(ts, (int, float)) or isinstance(ts, bool) or not math.isfinite(ts):
        return None
    return KeyEvent(
        client_id=client_id,
        key=key,
        down=down,
        repeat=repeat and down,
        synthetic=synthetic,
        seq=seq,
        client_time_ms=float(ts),
        received_time=received_time,
        shown_robot=None if shown < 0 else shown,
        view=view,
    )


def _json_default(obj: Any) -> Any:
    """numpy values in debug state (without importing numpy here)."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__} as JSON")


class KeyBridge:
    """Page-side keyboard and chime channel for every client of a viser server.

    Args:
        server: the ``viser.ViserServer`` whose clients get the loader (None: no injection,
            tokens only via :meth:`issue_token`, e.g. in tests).
        host, port: where the bridge's websocket/HTTP server listens (``port=0``: any free
            port; read :attr:`port`). Pages connect to ``<page host>:<port>`` unless
            ``public_origin`` (e.g. ``"http://lab-pc:8091"``) says otherwise.
        on_key: ``callback(client_id, KeyEvent)`` for every valid key event.
        on_page: ``callback(client_id, connected)`` when a page's bridge socket opens/closes.
        on_ui: ``callback(client_id, name, value)`` for UI actions the page sends with
            ``window.__thriftyBridge.ui(name, value)`` (inline handlers in ``add_html`` content).
        sound_prompt: show the "click to enable sound" button on pages until audio is unlocked.
        rate_hz, burst: per-page token bucket for incoming frames.
        max_message_bytes: larger frames close the page's socket (it reconnects).
        max_invalid: a page sending this many invalid frames in a row is disconnected.
        deliver_unarmed: if False (default) teleop keys (not digits) from pages that are not
            armed are dropped here too, whatever the page sends.
        on_unarmed_key: ``callback(client_id, KeyEvent)`` for each teleop key-down dropped
            because the page is not armed (not given to ``on_key``): a page sends one when the
            disarm was still on its way to it, so the app can record the press and tell the
            page instead of losing it silently.
        access_token: if set, page sockets must also carry ``access=<token>`` (see the module
            docstring); ``on_denied(client_id)`` hears about pages refused for lacking it.
        debug_state: if set, ``GET /debug/state?token=...`` serves ``debug_state()`` as JSON
            (called on a worker thread; the access token, or without one a page token, required).
        lockout_s: after a page confirms a new teleop view, its keys are held off this long
            (:meth:`key_hold`); the page is told ``ready`` when it is over.
        lock_camera_keys: W/A/S/D never reach viser's camera on any page (the app sets the
            camera; an armed page sends them as teleop keys, an unarmed one drops them).
    """

    def __init__(
        self,
        server: Any = None,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        on_key: Callable[[int, KeyEvent], None] | None = None,
        on_page: Callable[[int, bool], None] | None = None,
        on_ui: Callable[[int, str, Any], None] | None = None,
        public_origin: str | None = None,
        sound_prompt: bool = True,
        rate_hz: float = 60.0,
        burst: int = 120,
        max_message_bytes: int = 2048,
        max_invalid: int = 200,
        deliver_unarmed: bool = False,
        on_unarmed_key: Callable[[int, KeyEvent], None] | None = None,
        assets_dir: Path | str = WEB_ASSETS,
        start_timeout: float = 10.0,
        access_token: str | None = None,
        on_denied: Callable[[int], None] | None = None,
        debug_state: Callable[[], Mapping[str, Any]] | None = None,
        lockout_s: float = 0.3,
        lock_camera_keys: bool = False,
    ) -> None:
        if not 0 <= int(port) <= 65535:
            raise BridgeError(f"bridge port must be 0..65535, got {port}")
        if not rate_hz > 0 or burst < 1:
            raise BridgeError(f"rate limit must be positive, got {rate_hz} Hz burst {burst}")
        if max_message_bytes < 256:
            raise BridgeError(f"max_message_bytes must be >= 256, got {max_message_bytes}")
        if public_origin is not None and not public_origin.startswith(("http://", "https://")):
            raise BridgeError(f"public_origin must start with http:// or https://, got {public_origin!r}")
        self._assets_dir = Path(assets_dir)
        self._assets = self._load_assets(self._assets_dir)
        self._loader_template = self._assets.get("bridge_loader.html", (b"", ""))[0].decode()
        if "bridge.js" not in self._assets or not self._loader_template:
            raise BridgeError(f"bridge.js or bridge_loader.html missing in {self._assets_dir}")
        self.server = server
        self.host = host
        self.on_key = on_key
        self.on_page = on_page
        self.on_ui = on_ui
        self.public_origin = public_origin.rstrip("/") if public_origin else None
        self.sound_prompt = bool(sound_prompt)
        self.deliver_unarmed = bool(deliver_unarmed)
        self.on_unarmed_key = on_unarmed_key
        if access_token is not None and (not isinstance(access_token, str) or not access_token):
            raise BridgeError("access_token must be a non-empty string or None")
        self.access_token = access_token
        if not (isinstance(lockout_s, (int, float)) and math.isfinite(lockout_s) and 0 <= lockout_s <= 10):
            raise BridgeError(f"key lockout must be 0..10 s, got {lockout_s!r}")
        self.lockout_s = float(lockout_s)
        self.lock_camera_keys = bool(lock_camera_keys)
        self.on_denied = on_denied
        self.debug_state = debug_state
        self._rate = float(rate_hz)
        self._burst = float(burst)
        self._max_bytes = int(max_message_bytes)
        self._max_invalid = int(max_invalid)
        self.stats = BridgeStats()
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._tokens: dict[str, int] = {}  # token -> viser client id
        self._client_tokens: dict[int, str] = {}
        self._pages: dict[int, PageState] = {}
        self._sockets: dict[int, Any] = {}  # client id -> websockets ServerConnection
        self._html_handles: dict[int, Any] = {}
        self._closed = False
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Future[None] | None = None
        self._port: int | None = None
        self._start_error: BaseException | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(int(port),), name="thrifty-key-bridge", daemon=True
        )
        self._thread.start()
        if not self._ready.wait(start_timeout):
            raise BridgeError(f"key bridge did not start within {start_timeout} s")
        if self._start_error is not None:
            self._thread.join(timeout=2.0)
            raise BridgeError(
                f"key bridge cannot listen on {host}:{port}: {self._start_error}"
            ) from self._start_error
        if server is not None:
            server.on_client_connect(self._on_viser_connect)
            server.on_client_disconnect(self._on_viser_disconnect)

    # ---------------------------------------------------------------- properties
    @property
    def port(self) -> int:
        assert self._port is not None
        return self._port

    @property
    def origin(self) -> str:
        """The bridge's HTTP origin as seen from this machine."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"

    @property
    def closed(self) -> bool:
        return self._closed

    # ---------------------------------------------------------------- tokens / injection
    def issue_token(self, client_id: int) -> str:
        """The page token of viser client ``client_id`` (created on first use)."""
        with self._lock:
            if self._closed:
                raise BridgeError("the key bridge is closed")
            tok = self._client_tokens.get(client_id)
            if tok is None:
                tok = secrets.token_urlsafe(24)
                self._client_tokens[client_id] = tok
                self._tokens[tok] = client_id
                self._pages.setdefault(client_id, PageState(client_id))
            return tok

    def revoke(self, client_id: int) -> None:
        """Forget client ``client_id``: its token stops working and its page socket closes."""
        with self._lock:
            tok = self._client_tokens.pop(client_id, None)
            if tok is not None:
                self._tokens.pop(tok, None)
            self._pages.pop(client_id, None)
            self._html_handles.pop(client_id, None)
            ws = self._sockets.pop(client_id, None)
            self._changed.notify_all()
        if ws is not None:
            self._call_soon(self._close_socket(ws, 1000, "client gone", wire.Close()))

    def loader_html(self, client_id: int) -> str:
        """The HTML snippet that loads ``bridge.js`` into client ``client_id``'s page."""
        tok = self.issue_token(client_id)
        out = self._loader_template
        for placeholder, value in (
            ("__TOKEN__", tok),
            ("__PORT__", str(self.port)),
            ("__ORIGIN__", self.public_origin or ""),
            ("__VERSION__", ASSET_VERSION),
            ("__LOCK__", "1" if self.lock_camera_keys else ""),
        ):
            out = out.replace(placeholder, html.escape(value, quote=True))
        return out.strip()

    def inject(self, client: Any, gui: Any = None) -> Any:
        """Add the loader to ``client``'s GUI (or to ``gui``, e.g. a folder). Returns the handle.

        Called automatically on connect; call it again after ``client.gui.reset()``. Loading
        twice with the same token is harmless (the script keeps one instance per page).
        """
        handle = (gui if gui is not None else client.gui).add_html(self.loader_html(client.client_id))
        with self._lock:
            self._html_handles[client.client_id] = handle
        return handle

    def _on_viser_connect(self, client: Any) -> None:
        if self._closed:
            return
        try:
            self.inject(client)
        except BridgeError:
            pass

    def _on_viser_disconnect(self, client: Any) -> None:
        self.revoke(client.client_id)

    # ---------------------------------------------------------------- commands
    def arm(self, client_id: int, armed: bool) -> bool:
        """Arm or disarm teleop on client ``client_id``'s page. True if the page got it now.

        Armed pages stop the teleop keys from reaching viser's camera and send them here;
        unarmed pages send only digits. The state is kept and replayed when the page connects.
        """
        with self._lock:
            known = client_id in self._client_tokens
        if not known:
            # A connect callback registered before the bridge's may arm a client before the
            # bridge has seen it: accept ids the viser server knows.
            if self.server is None or client_id not in self.server.get_clients():
                raise BridgeError(f"no viser client {client_id} known to the key bridge")
            self.issue_token(client_id)
        with self._lock:
            page = self._pages.setdefault(client_id, PageState(client_id))
            page.armed = bool(armed)
        return self._send_to(client_id, wire.Arm(bool(armed)))

    def show_view(self, client_id: int, robot: int | None) -> int:
        """Tell the page its teleop view now shows ``robot`` (None: no robot). Returns the new
        view number. Until the page confirms it (``view_ack``) and ``lockout_s`` has passed,
        :meth:`key_hold` holds its keys off. Kept and replayed when the page (re)connects."""
        if robot is not None and (
            not isinstance(robot, int) or isinstance(robot, bool) or not 0 <= robot < 64
        ):
            raise BridgeError(f"teleop view robot must be 0..63 or None, got {robot!r}")
        with self._lock:
            page = self._pages.setdefault(client_id, PageState(client_id))
            page.view += 1
            page.view_robot = robot
            seq = page.view
        self._send_to(client_id, wire.View(robot, seq))
        return seq

    def key_hold(self, client_id: int, event: KeyEvent, now: float | None = None) -> str | None:
        """Why a teleop key from this page must not be applied now, or None if it may.

        It may when it carries the page's current view number, that view is confirmed, the
        robot it carries is the view's robot, and ``lockout_s`` has passed since the page
        confirmed the view (``now``: ``time.monotonic()``)."""
        t = time.monotonic() if now is None else now
        with self._lock:
            page = self._pages.get(client_id)
            if page is None or page.view == 0:
                return "no teleop view"
            if page.view_acked != page.view or event.view != page.view:
                return "view not confirmed"
            if event.shown_robot != page.view_robot:
                return "robot not shown"
            if page.view_acked_at is None or t < page.view_acked_at + self.lockout_s:
                return "lockout"
            return None

    def tell_dropped(self, client_id: int, served: int | None, shown: int | None) -> bool:
        """Tell the page a key was not applied (it says "Now: Robot N")."""
        return self._send_to(client_id, wire.Dropped(served, shown))

    def is_armed(self, client_id: int) -> bool:
        with self._lock:
            page = self._pages.get(client_id)
            return bool(page and page.armed)

    def chime(self, client_id: int | None = None, *, volume: float = 0.35) -> int:
        """Ask one page (or every connected page) to play the chime. Returns pages asked.

        Whether it played is reported back asynchronously: see :meth:`page`
        (``chimes_played`` / ``chimes_blocked``).
        """
        if not 0.0 < volume <= 1.0:
            raise BridgeError(f"chime volume must be in (0, 1], got {volume}")
        msg = wire.Chime(float(volume))
        ids = self.connected_clients() if client_id is None else [client_id]
        n = 0
        for cid in ids:
            if self._send_to(cid, msg):
                n += 1
                with self._lock:
                    page = self._pages.get(cid)
                    if page is not None:
                        page.chimes_sent += 1
        return n

    def send(self, client_id: int | None, message: Mapping[str, Any]) -> int:
        """Send ``message`` (JSON-able) to page code as a ``thrifty-bridge-message`` event.

        ``client_id=None`` sends to every connected page. Returns pages it was sent to.
        """
        try:
            json.dumps(message)
        except (TypeError, ValueError) as exc:
            raise BridgeError(f"bridge message must be JSON-serialisable: {exc}") from exc
        wrapped = wire.PageMsg(dict(message))
        ids = self.connected_clients() if client_id is None else [client_id]
        return sum(1 for cid in ids if self._send_to(cid, wrapped))

    def set_sound_prompt(self, client_id: int, show: bool) -> bool:
        """Show or hide the "click to enable sound" button on one page."""
        return self._send_to(client_id, wire.Prompt(bool(show)))

    # ---------------------------------------------------------------- queries
    def connected_clients(self) -> list[int]:
        with self._lock:
            return sorted(self._sockets)

    def page(self, client_id: int) -> PageState | None:
        """A copy of what the bridge knows about client ``client_id``'s page."""
        with self._lock:
            p = self._pages.get(client_id)
            return None if p is None else PageState(**asdict(p))

    def wait_for_page(self, client_id: int, timeout: float = 10.0) -> bool:
        """Block until client ``client_id``'s page has its bridge socket open."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while client_id not in self._sockets:
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    return False
                self._changed.wait(left)
            return True

    # ---------------------------------------------------------------- shutdown
    def close(self, timeout: float = 5.0) -> None:
        """Tell pages to stop, close every socket and the server, join the thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._changed.notify_all()
        if self._loop.is_running() and self._stop is not None:
            self._loop.call_soon_threadsafe(self._request_stop)
        self._thread.join(timeout=timeout)
        if self._thread.is_alive():  # pragma: no cover - defensive
            log.warning("key bridge thread did not stop within %.1f s", timeout)

    def __enter__(self) -> KeyBridge:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---------------------------------------------------------------- internals: thread
    def _request_stop(self) -> None:
        if self._stop is not None and not self._stop.done():
            self._stop.set_result(None)

    def _call_soon(self, coro: Any) -> bool:
        if self._loop.is_closed() or (self._closed and not self._loop.is_running()):
            coro.close()
            return False
        try:
            asyncio.run_coroutine_threadsafe(coro, self._loop)
            return True
        except RuntimeError:  # loop closed
            coro.close()
            return False

    def _send_to(self, client_id: int, msg: wire.ToPage) -> bool:
        with self._lock:
            ws = self._sockets.get(client_id)
        if ws is None:
            return False
        return self._call_soon(self._send_json(ws, msg))

    async def _send_json(self, ws: Any, msg: wire.ToPage) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await ws.send(wire.encode(msg))
        except ConnectionClosed:
            pass

    async def _close_socket(self, ws: Any, code: int, reason: str, last: wire.ToPage | None = None) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            if last is not None:
                await ws.send(wire.encode(last))
            await ws.close(code, reason)
        except ConnectionClosed:
            pass

    def _run(self, port: int) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._serve(port))
        except BaseException as exc:  # reported to the constructor
            if not self._ready.is_set():
                self._start_error = exc
                self._ready.set()
            else:  # pragma: no cover - defensive
                log.exception("key bridge stopped with an error")
        finally:
            try:
                self._loop.run_until_complete(self._loop.shutdown_asyncgens())
            finally:
                self._loop.close()

    async def _serve(self, port: int) -> None:
        from websockets.asyncio.server import serve

        self._stop = self._loop.create_future()
        async with serve(
            self._handle_socket,
            self.host,
            port,
            process_request=self._process_request,
            max_size=self._max_bytes,
            max_queue=16,
            compression=None,
            ping_interval=20,
            ping_timeout=20,
            close_timeout=2,
            logger=logging.getLogger("thrifty.bridge.ws"),
        ) as srv:
            sock = next(iter(srv.sockets))
            self._port = int(sock.getsockname()[1])
            self._ready.set()
            await self._stop
            # Tell pages to stop reconnecting, then close.
            with self._lock:
                sockets = list(self._sockets.values())
            await asyncio.gather(
                *(self._close_socket(ws, 1001, "bridge closed", wire.Close()) for ws in sockets),
                return_exceptions=True,
            )

    # ---------------------------------------------------------------- internals: HTTP
    @staticmethod
    def _load_assets(folder: Path) -> dict[str, tuple[bytes, str]]:
        if not folder.is_dir():
            raise BridgeError(f"web assets folder {folder} does not exist")
        out: dict[str, tuple[bytes, str]] = {}
        for path in sorted(folder.iterdir()):
            if path.is_file() and not path.name.startswith("."):
                ctype = _CONTENT_TYPES.get(path.suffix) or (
                    mimetypes.guess_type(path.name)[0] or "application/octet-stream"
                )
                out[path.name] = (path.read_bytes(), ctype)
        return out

    def _process_request(self, connection: Any, request: Any) -> Any:
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        parts = urlsplit(request.path)
        if parts.path == "/ws":
            query = parse_qs(parts.query)
            tokens = query.get("token", [])
            with self._lock:
                client_id = self._tokens.get(tokens[0]) if len(tokens) == 1 else None
                if client_id is None or self._closed:
                    self.stats.refused += 1
            if client_id is None or self._closed:
                return connection.respond(403, "unknown or expired bridge token\n")
            if self.access_token is not None and not self._access_ok(query.get("access", [])):
                with self._lock:
                    self.stats.refused += 1
                    self.stats.refused_access += 1
                cb = self.on_denied
                if cb is not None:
                    try:
                        cb(client_id)
                    except Exception:
                        with self._lock:
                            self.stats.callback_errors += 1
                        log.exception("on_denied callback raised")
                return connection.respond(403, "access denied: open the page with its ?token=...\n")
            return None  # go on with the websocket handshake
        if parts.path == "/debug/state":
            return self._debug_response(connection, parse_qs(parts.query).get("token", []))
        name = parts.path.lstrip("/")
        asset = self._assets.get(name) if "/" not in name else None
        if asset is None:
            with self._lock:
                self.stats.http_not_found += 1
            return connection.respond(404, "not found\n")
        body, ctype = asset
        with self._lock:
            self.stats.http_served += 1
        headers = Headers(
            [
                ("Content-Type", ctype),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-cache"),
                ("X-Content-Type-Options", "nosniff"),
                ("Connection", "close"),
            ]
        )
        return Response(200, "OK", headers, body)

    def _access_ok(self, values: list[str]) -> bool:
        import hmac

        tok = self.access_token
        return (
            tok is not None
            and len(values) == 1
            and hmac.compare_digest(values[0].encode("utf-8", "replace"), tok.encode("utf-8"))
        )

    def _debug_token_ok(self, values: list[str]) -> bool:
        """The access token when there is one (a page token is issued to every page, also to
        pages that were refused for lacking it); otherwise a live page token."""
        if len(values) != 1:
            return False
        if self.access_token is not None:
            return self._access_ok(values)
        with self._lock:
            return values[0] in self._tokens

    async def _debug_response(self, connection: Any, tokens: list[str]) -> Any:
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        fn = self.debug_state
        if fn is None:
            with self._lock:
                self.stats.http_not_found += 1
            return connection.respond(404, "not found\n")
        if self._closed or not self._debug_token_ok(tokens):
            with self._lock:
                self.stats.debug_refused += 1
            return connection.respond(403, "debug endpoint: give ?token=<page token or access token>\n")
        try:
            state = await asyncio.get_running_loop().run_in_executor(None, fn)
            body = json.dumps(state, allow_nan=False, default=_json_default).encode()
        except Exception as exc:  # report it, keep serving
            log.exception("debug_state failed")
            return connection.respond(500, f"debug state failed: {type(exc).__name__}: {exc}\n")
        with self._lock:
            self.stats.debug_served += 1
        headers = Headers(
            [
                ("Content-Type", "application/json"),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-store"),
                ("X-Content-Type-Options", "nosniff"),
                ("Connection", "close"),
            ]
        )
        return Response(200, "OK", headers, body)

    # ---------------------------------------------------------------- internals: sockets
    async def _handle_socket(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        query = parse_qs(urlsplit(ws.request.path).query)
        tokens = query.get("token", [])
        seats = query.get("seat", [])
        with self._lock:
            client_id = self._tokens.get(tokens[0]) if len(tokens) == 1 else None
            if client_id is None:
                self.stats.refused += 1
            else:
                old = self._sockets.get(client_id)
                self._sockets[client_id] = ws
                page = self._pages.setdefault(client_id, PageState(client_id))
                page.connected = True
                page.connects += 1
                # the seat this tab asks for (app.roles); at most 8 characters are kept
                page.seat_request = seats[0][:8] if len(seats) == 1 else None
                page.last_seq = 0
                armed = page.armed
                view = (page.view, page.view_robot) if page.view else None
                page.view_acked = 0  # a (re)connected page confirms its view again
                page.view_acked_at = None
                self.stats.connections += 1
                self._changed.notify_all()
        if client_id is None:  # token revoked between handshake and here
            await ws.close(1008, "unknown token")
            return
        if old is not None and old is not ws:
            await self._close_socket(old, 1000, "replaced by a newer page socket")
        await self._send_json(
            ws,
            wire.Hello(
                client_id=client_id,
                keys=list(TELEOP_KEYS),
                armed=armed,
                prompt=self.sound_prompt,
                camera_locked=self.lock_camera_keys,
            ),
        )
        if view is not None:
            await self._send_json(ws, wire.View(view[1], view[0]))
        self._notify_page(client_id, True)
        bucket = _TokenBucket(self._rate, self._burst)
        invalid_run = 0
        try:
            async for frame in ws:
                if not bucket.take():
                    with self._lock:
                        self.stats.dropped_rate += 1
                    continue
                ok = self._handle_frame(client_id, frame)
                invalid_run = 0 if ok else invalid_run + 1
                if invalid_run >= self._max_invalid:
                    with self._lock:
                        self.stats.closed_junk += 1
                    await ws.close(1008, "too many invalid messages")
                    break
        except ConnectionClosed as exc:
            if exc.rcvd is None and exc.sent is not None and exc.sent.code == 1009:
                with self._lock:
                    self.stats.closed_oversize += 1
        finally:
            with self._lock:
                if self._sockets.get(client_id) is ws:
                    del self._sockets[client_id]
                    gone = self._pages.get(client_id)
                    if gone is not None:
                        gone.connected = False
                    still = False
                else:
                    still = client_id in self._sockets
                self._changed.notify_all()
            if not still:
                self._notify_page(client_id, False)

    def _handle_frame(self, client_id: int, frame: Any) -> bool:
        now = time.time()
        if not isinstance(frame, str):
            with self._lock:
                self.stats.dropped_binary += 1
            return False
        try:
            msg = json.loads(frame)
        except ValueError:
            msg = None
        if not isinstance(msg, dict):
            with self._lock:
                self.stats.dropped_invalid += 1
            return False
        kind = msg.get("t")
        seq = msg.get("s")
        with self._lock:
            self.stats.messages += 1
            page = self._pages.get(client_id)
            if page is not None and isinstance(seq, int) and not isinstance(seq, bool):
                if page.last_seq and seq > page.last_seq + 1:
                    page.seq_gaps += seq - page.last_seq - 1
                page.last_seq = max(page.last_seq, seq)
        if page is None:
            return True
        if kind == "key":
            event = parse_key_message(msg, client_id, now)
            if event is None:
                with self._lock:
                    self.stats.dropped_invalid += 1
                return False
            with self._lock:
                allowed = page.armed or self.deliver_unarmed or event.key in DIGIT_KEYS
                unarmed = not allowed and not (event.synthetic or not event.down)
                if unarmed:
                    self.stats.dropped_unarmed += 1
                else:
                    page.key_events += 1
                    self.stats.key_events += 1
            self._deliver(client_id, event, self.on_unarmed_key if unarmed else self.on_key)
            return True
        parsed = wire.parse_page_message(msg)
        if isinstance(parsed, wire.UiInput):
            with self._lock:
                self.stats.ui_events += 1
            cb = self.on_ui
            if cb is not None:
                try:
                    cb(client_id, parsed.name, parsed.value)
                except Exception:  # a callback bug must not kill the bridge
                    with self._lock:
                        self.stats.callback_errors += 1
                    log.exception("on_ui callback raised")
            return True
        if isinstance(parsed, wire.AudioState):
            with self._lock:
                page.audio_unlocked = parsed.unlocked
            return True
        if isinstance(parsed, wire.ViewAck):
            with self._lock:
                ok = (
                    parsed.view == page.view
                    and parsed.robot == page.view_robot
                    and page.view_acked != parsed.view
                )
                if ok:
                    page.view_acked = parsed.view
                    page.view_acked_at = time.monotonic()
                    self.stats.view_acks += 1
            if ok and parsed.robot is not None:  # tell the page when its keys count (a timer on the loop)
                self._loop.call_later(self.lockout_s, self._send_ready, client_id, parsed.view)
            return True
        if isinstance(parsed, wire.ChimeAck):
            with self._lock:
                if parsed.played:
                    page.chimes_played += 1
                else:
                    page.chimes_blocked += 1
            return True
        with self._lock:
            self.stats.dropped_invalid += 1
        return False

    def _send_ready(self, client_id: int, view: int) -> None:
        with self._lock:
            page = self._pages.get(client_id)
            if page is None or page.view != view or page.view_acked != view:
                return  # a newer view came meanwhile
            page.ready_sent = view
        self._send_to(client_id, wire.Ready(view))

    def _deliver(self, client_id: int, event: KeyEvent, cb: Callable[[int, KeyEvent], None] | None) -> None:
        if cb is None:
            return
        try:
            cb(client_id, event)
        except Exception:  # a callback bug must not kill the bridge
            with self._lock:
                self.stats.callback_errors += 1
                first = self.stats.callback_errors == 1
            if first:
                log.exception("on_key callback raised (further errors are only counted)")

    def _notify_page(self, client_id: int, connected: bool) -> None:
        cb = self.on_page
        if cb is None:
            return
        try:
            cb(client_id, connected)
        except Exception:
            with self._lock:
                self.stats.callback_errors += 1
            log.exception("on_page callback raised")


__all__ = [
    "BRIDGE_KEYS",
    "BridgeError",
    "BridgeStats",
    "DIGIT_KEYS",
    "KeyBridge",
    "KeyEvent",
    "PageState",
    "WEB_ASSETS",
    "parse_key_message",
]
