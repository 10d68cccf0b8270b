"""``thrifty-study bot``: a simulated participant that takes part in a whole study through the
real participant page, in headless Chromium (Playwright, Debian ``chromium``). A dry run.

What it does, like a person at the page (every action goes through the browser):

* **help requests** (robot-gated): when a robot is served it waits ``reaction_s``, then presses
  the key the scripted supervisor (``thrifty_core.supervisors``, "keys" mode) would press for the
  robot's state, one key per env step, ``key_interval_s`` after the previous step finished;
* **human-gated** parts: watches every robot with the simulated HG-DAgger supervisor
  (``thrifty_core.simulated_human.SimulatedHuman``: its action against the robot's), takes a
  robot over with its number key, drives it with keys, and hands it back with the page's
  "Hand back" button (or after ``max_hold_steps`` steps);
* **Concentration**: clicks cards, one flip every ``flip_interval_s``, remembering each face it
  saw with probability ``memory`` (an imperfect memory), never while a robot is served;
* **NASA-TLX**: clicks one radio mark of every scale and one side of every pairwise comparison
  and clicks "Submit answers";
* **the experimenter** (``experimenter_url``): starts the participant's session if none runs,
  clicks "Start next part" whenever the participant page waits, and "Complete current part"
  for practice parts that run longer than ``practice_timeout_s`` (the human-gated exploration
  after ``exploration_s``), like a real dry run.

To *see* the robots it reads ``GET /debug/state`` on the bridge port: the server must be started
with ``--debug-endpoint`` (off by default; the page token or the access token is required).
Everything the bot sees and does is counted in a :class:`BotReport` (``--report FILE``, JSON).
It survives a server restart (the page reconnects by itself; the bot waits up to
``outage_timeout_s``).

The server's state comes as :class:`app.snapshot.AppSnapshot` (the same typed snapshot the
pages read). The command line (``thrifty-study bot``) is :mod:`app.bot_cli`; the fault tests'
and the soak's server child process is ``tests/harness.py``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.snapshot import ActivityView, AppSnapshot, ConditionSnapshot, RobotView
from study.concentration import memory_pick
from study.person import DEFAULT_PARAMS as PERSON
from thrifty_core.errors import ThriftyError

log = logging.getLogger(__name__)

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    # a hidden or occluded tab must keep its timers and sockets running
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
    "--disable-backgrounding-occluded-windows",
]
VIEWPORT = {"width": 960, "height": 600}  # small: the page's 3D view renders in software on CPU-only machines

# viser's client reads ``?fixedDpr=`` from its URL: the 3D view's resolution scale (1 = one
# pixel per CSS pixel). The bot reads the page's DOM and the debug state, never the picture, so
# its pages render the view at a lower scale: in software (SwiftShader) a full-resolution view
# keeps about one core busy (docs/BENCHMARKS.md). The page's own ?token= and ?seat= are kept.
_DPR_SCRIPT = """(() => {
  const u = new URL(location.href);
  if (u.protocol.startsWith("http") && !u.searchParams.has("fixedDpr")) {
    u.searchParams.set("fixedDpr", "%s");
    history.replaceState(history.state, "", u);
  }
})();"""


def render_dpr_script(dpr: float) -> str:
    """A Playwright init script: a viser page renders its 3D view at resolution scale ``dpr``
    (viser's ``?fixedDpr=``, added to the URL before the page's own scripts read it)."""
    if not (
        isinstance(dpr, (int, float)) and not isinstance(dpr, bool) and math.isfinite(dpr) and 0.1 <= dpr <= 4
    ):
        raise BotError(f"--render-dpr must be 0.1..4, got {dpr!r}")
    return _DPR_SCRIPT % repr(float(dpr))


PLAYWRIGHT_KEYS = {"space": "Space"}  # bridge key name -> Playwright key name (others: the letter)

# The page's bridge: its token, its origin (the bridge port) and whether teleop keys count
# (armed, and the page confirmed the served robot's view and its lockout is over).
_JS_LINK = """() => {
  const b = window.__thriftyBridge;
  if (!b || b.isClosed()) return null;
  let origin = null;
  for (const s of document.querySelectorAll('script[data-token]')) {
    if (s.dataset.token === b.token) origin = s.dataset.origin;
  }
  return {token: b.token, origin: origin, connected: !!b.state.connected,
          armed: document.body ? document.body.dataset.thriftyArmed === '1'
                 && document.body.dataset.thriftyKeys === '1' : false};
}"""
_JS_CARDS = """() => Array.from(document.querySelectorAll('[data-testid=concentration] img[data-card]'))
  .map(e => [parseInt(e.dataset.card), e.dataset.state, e.dataset.face || null])"""


def _brief(exc: BaseException) -> str:
    """A Playwright error's first line and the last line of its call log."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    if not lines:
        return type(exc).__name__
    return lines[0] if len(lines) == 1 else f"{lines[0]} [{lines[-1][:160]}]"


def click(page: Any, target: Any, timeout: float = 8.0) -> None:
    """One real mouse click at the element's centre. (Playwright's checked click waits for the
    element to hold still; viser re-renders HTML whose content changed, so on a busy page that
    wait can time out after the click was sent, and a retry would click twice.)"""
    loc = (page.locator(target) if isinstance(target, str) else target).first
    try:
        loc.scroll_into_view_if_needed(timeout=1000 * timeout / 2)
    except Exception:  # noqa: BLE001 - re-rendered meanwhile: the box below decides
        pass
    box = loc.bounding_box(timeout=1000 * timeout / 2)
    if box is None:
        raise LookupError(f"nothing to click: {target}")
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)


class BotError(ThriftyError):
    """The bot cannot go on (bad options, no debug endpoint, access denied, time out)."""


@dataclass
class BotConfig:
    """Everything the bot does and how fast (the CLI, :class:`Bot`, adds ``--report``)."""

    url: str
    """The participant page, e.g. http://127.0.0.1:8080 (add ?token=... if the server has one)."""
    experimenter_url: str | None = None
    """The experimenter page (e.g. http://127.0.0.1:8081): the bot starts each next part there."""
    participant: str | None = None
    """Start (or resume) this participant from the experimenter page if no session runs."""
    reaction_s: float = round(PERSON.chime_reaction_s + PERSON.first_key_s, 3)
    """Seconds from a robot being served to the first key press (defaults here: the person
    model's, study/person.py: chime reaction + first key; docs/DATA.md lists their sources)."""
    key_interval_s: float = PERSON.key_interval_s
    """Seconds between one step finishing and the next key press."""
    flip_interval_s: float = PERSON.flip_interval_s
    """Seconds between Concentration card flips."""
    memory: float = PERSON.memory
    """Probability of remembering a seen card's face."""
    tlx_value: int | None = None
    """Answer every TLX scale with this value (clipped to the scale); default: random."""
    next_delay_s: float = 1.0
    """Seconds the experimenter waits before starting the next part."""
    practice_timeout_s: float = 90.0
    """The experimenter completes a practice episode that runs longer than this."""
    exploration_s: float = 20.0
    """The experimenter ends the human-gated exploration after this long."""
    max_hold_steps: int = 25
    """Human-gated: hand a robot back after this many steps at the latest."""
    takeover_patience: int = PERSON.takeover_patience
    """Human-gated: take a robot over after this many steps in a row of strong disagreement."""
    max_minutes: float = 90.0
    """Give up (exit 1) if the session has not finished by then."""
    outage_timeout_s: float = 180.0
    """Give up if the server stays unreachable this long (a restart is an outage)."""
    sample_s: float = 5.0
    """Seconds between the samples of the server's state in the report."""
    seed: int = 0
    """Seed of the bot's random choices (which cards it remembers, random TLX answers)."""
    chromium: str | None = None
    """Path of the Chromium binary (default: `chromium` on PATH)."""
    render_dpr: float = 0.25
    """Resolution scale of the bot's 3D views (viser's ?fixedDpr=; 1 = full). The bot never
    looks at the picture; in software rendering a full-resolution view costs about a core."""

    def validate(self) -> None:
        for name in ("url", "experimenter_url"):
            v = getattr(self, name)
            if v is None and name == "experimenter_url":
                continue
            if not isinstance(v, str) or not v.startswith(("http://", "https://")) or len(v) > 2000:
                raise BotError(f"--{name.replace('_', '-')} must be an http:// or https:// URL, got {v!r}")
            parts = urllib.parse.urlsplit(v)
            if not parts.hostname:
                raise BotError(f"--{name.replace('_', '-')} has no host: {v!r}")
            try:
                parts.port  # noqa: B018 - raises on a bad port
            except ValueError as exc:
                raise BotError(f"--{name.replace('_', '-')}: {exc}") from None
        for name in (
            "reaction_s",
            "key_interval_s",
            "flip_interval_s",
            "next_delay_s",
            "practice_timeout_s",
            "exploration_s",
            "sample_s",
        ):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or not 0 <= v <= 3600:
                raise BotError(f"--{name.replace('_', '-')} must be 0..3600 seconds, got {v!r}")
        if not 0.0 <= self.memory <= 1.0:
            raise BotError(
                f"--memory must be in [0, 1] (probability of remembering a card), got {self.memory}"
            )
        if not 0 < self.max_minutes <= 24 * 60:
            raise BotError(f"--max-minutes must be in (0, 1440], got {self.max_minutes}")
        if not 1 <= self.outage_timeout_s <= 3600:
            raise BotError(f"--outage-timeout-s must be 1..3600, got {self.outage_timeout_s}")
        if not 1 <= self.takeover_patience <= 1000:
            raise BotError(f"--takeover-patience must be 1..1000 steps, got {self.takeover_patience}")
        if self.max_hold_steps < 1:
            raise BotError(f"--max-hold-steps must be >= 1, got {self.max_hold_steps}")
        if self.tlx_value is not None and not 0 <= self.tlx_value <= 100:
            raise BotError(f"--tlx-value must be 0..100 (it is clipped to each scale), got {self.tlx_value}")
        if self.participant is not None:
            from study.protocol import validate_participant_id

            validate_participant_id(self.participant)
            if self.experimenter_url is None:
                raise BotError("--participant needs --experimenter-url (the bot starts the session there)")
        render_dpr_script(self.render_dpr)  # 0.1..4, or one error line
        if self.chromium is not None and not Path(self.chromium).is_file():
            raise BotError(f"--chromium {self.chromium}: no such file")


@dataclass
class KeyPress:
    t_mono: float  # time.monotonic() just before the key went to the page
    robot: int
    key: str
    part: int  # index into BotReport.parts
    acknowledged: bool = False  # the robot took the step (seen in the debug state)


@dataclass
class BotReport:
    """What the bot saw and did (JSON with ``--report``)."""

    started_wall: float = field(default_factory=time.time)
    seconds: float = 0.0
    finished: bool = False  # the participant page reached "done"
    parts: list[dict[str, Any]] = field(default_factory=list)
    presses: list[KeyPress] = field(default_factory=list)
    requests_seen: int = 0
    reaction_s: list[float] = field(default_factory=list)  # served -> first key press
    takeovers: int = 0
    handbacks: int = 0
    flips: int = 0
    flips_seen: int = 0  # flips the page showed (card turned up after the click)
    tlx_submitted: int = 0
    tlx_answers: list[dict[str, Any]] = field(default_factory=list)
    experimenter_clicks: dict[str, int] = field(default_factory=dict)
    outages: list[dict[str, float]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    samples: list[dict[str, Any]] = field(default_factory=list)  # debug-state samples every sample_s
    loop_s: list[float] = field(default_factory=list)  # how long each look-and-act took

    @property
    def presses_acknowledged(self) -> int:
        return sum(p.acknowledged for p in self.presses)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["presses_acknowledged"] = self.presses_acknowledged
        if self.loop_s:
            a = np.asarray(self.loop_s)
            d["loop_summary_s"] = {
                "n": int(a.size),
                "mean": float(a.mean()),
                "p50": float(np.median(a)),
                "p95": float(np.percentile(a, 95)),
                "max": float(a.max()),
            }
        return d

    def write(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(self.to_dict(), indent=1))
        tmp.replace(path)


class CardPlayer:
    """Concentration from what the page shows: remembers seen faces with probability ``memory``."""

    def __init__(self, memory: float, rng: np.random.Generator) -> None:
        self.memory = memory
        self.rng = rng
        self.known: dict[int, str] = {}
        self._matched = 0

    def see(self, cards: list[tuple[int, str, str | None]]) -> None:
        matched = sum(s == "matched" for _, s, _ in cards)
        if matched < self._matched or any(f and i in self.known and self.known[i] != f for i, _, f in cards):
            self.known = {}  # a new game: fewer matched cards, or a known card shows another face
        self._matched = matched
        for i, s, f in cards:
            if s == "up" and f and i not in self.known and self.rng.random() < self.memory:
                self.known[i] = f

    def choose(self, cards: list[tuple[int, str, str | None]]) -> int | None:
        self.see(cards)
        down = [i for i, s, _ in cards if s == "down"]
        if not down:
            return None
        up = [i for i, s, _ in cards if s == "up"]
        faces = {i: f for i, _, f in cards}
        return memory_pick(self.known, down, faces[up[0]] if len(up) == 1 else None, self.rng)


class BrowserBot:
    """The bot's engine. ``run()`` does a whole session; tests drive :meth:`step` themselves
    (and may swap :attr:`page`, e.g. after closing the tab)."""

    def __init__(
        self,
        cfg: BotConfig,
        *,
        page: Any = None,
        experimenter: Any = None,
        say: Callable[[str], None] | None = None,
    ) -> None:
        cfg.validate()
        self.cfg = cfg
        self.page = page
        self.experimenter = experimenter
        self.say = say or (lambda m: print(m, flush=True))
        self.rng = np.random.default_rng(cfg.seed)
        self.cards = CardPlayer(cfg.memory, self.rng)
        self.report = BotReport()
        self.state: AppSnapshot | None = None
        self.done = False
        self._pw: Any = None
        self._browser: Any = None
        self._t0 = time.monotonic()
        self._link: dict[str, Any] | None = None
        self._access = urllib.parse.parse_qs(urllib.parse.urlsplit(cfg.url).query).get("token", [None])[0]
        self._sup: Any = None
        self._sup_task: tuple | None = None
        self._gates: dict[int, Any] = {}
        self._activity: tuple | None = None
        self._part_started = 0.0
        self._exp_last: dict[str, float] = {}
        self._req: tuple | None = None
        self._req_seen = 0.0
        self._first_key_done = False
        self._await: tuple[int, int, float, KeyPress] | None = None  # robot, human_actions, t, press
        self._next_key_at = 0.0
        self._none_since: float | None = None
        self._hold_steps = 0
        self._last_t: dict[int, tuple[int, int]] = {}  # robot -> the (episode, t) judged last
        self._hg_cooldown = 0.0
        self._next_flip = 0.0
        self._tlx_version: int | None = None
        self._down_since: float | None = None
        self._last_sample = -1e9
        self._sound_on = False
        self._sound_tries = 0
        self._page_token: str | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> BrowserBot:
        """Start Chromium and open the page(s) (unless they were given)."""
        from playwright.sync_api import sync_playwright

        exe = self.cfg.chromium or shutil.which("chromium")
        if exe is None:
            raise BotError(
                "no chromium found: install Debian's chromium (apt-get install chromium) "
                "or pass --chromium PATH"
            )
        self._pw = sync_playwright().start()
        self._browser = self._pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        if self.page is None:
            self.page = self._new_page(VIEWPORT)
            self._goto(self.page, self.cfg.url)
        if self.experimenter is None and self.cfg.experimenter_url:
            self.experimenter = self._new_page({"width": 1200, "height": 900})
            self._goto(self.experimenter, self.cfg.experimenter_url)
        return self

    def _new_page(self, viewport: dict[str, int]) -> Any:
        page = self._browser.new_page(viewport=viewport)
        page.add_init_script(render_dpr_script(self.cfg.render_dpr))
        return page

    def new_page(self, url: str | None = None) -> Any:
        """Another tab in the bot's browser (tests: a second tab, a reopened tab)."""
        page = self._new_page(VIEWPORT)
        self._goto(page, url or self.cfg.url)
        return page

    @staticmethod
    def _goto(page: Any, url: str) -> None:
        try:
            page.goto(url, timeout=60_000)
        except Exception as exc:  # noqa: BLE001 - playwright's errors: one clear message
            raise BotError(f"cannot open {url}: {str(exc).splitlines()[0]}") from None

    def close(self) -> None:
        for obj in (self._browser, self._pw):
            if obj is None:
                continue
            try:
                obj.close() if obj is self._browser else obj.stop()
            except Exception:  # noqa: BLE001 - closing a browser that already went away
                pass
        self._browser = self._pw = None

    def run(self) -> BotReport:
        """Take part in the whole session; returns the report (``finished`` says if it got to
        the end). Raises :class:`BotError` on a time out or an outage longer than allowed."""
        if self.page is None:
            self.open()
        deadline = self._t0 + 60 * self.cfg.max_minutes
        try:
            while not self.done:
                if time.monotonic() > deadline:
                    raise BotError(f"the session did not finish within {self.cfg.max_minutes:g} minutes")
                self.step()
        finally:
            self.report.seconds = time.monotonic() - self._t0
        return self.report

    def run_until(self, pred: Callable[[AppSnapshot], bool], timeout: float, what: str = "") -> AppSnapshot:
        """Step until ``pred(snapshot)`` holds; returns that snapshot."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.step()
            if self.state is not None and pred(self.state):
                return self.state
        raise BotError(f"timed out after {timeout:g} s waiting for {what or 'a condition'}")

    # ------------------------------------------------------------------ seeing
    def relink(self) -> dict[str, Any] | None:
        """Read the page's bridge token and origin (after a reload or a server restart)."""
        try:
            self._link = self.page.evaluate(_JS_LINK)
        except Exception:  # noqa: BLE001 - page navigating or closed
            self._link = None
        if self._link and self._link.get("token") != self._page_token:
            self._page_token = self._link.get("token")  # a new page: enable its sound again
            self._sound_on, self._sound_tries = False, 0
        return self._link

    def fetch_state(self, fresh: bool = False) -> AppSnapshot | None:
        """The server's snapshot (``GET /debug/state``), or None while it cannot be reached
        (``fresh``: read the page's bridge link first, also to know whether teleop is armed)."""
        link = self.relink() if fresh or self._link is None else self._link
        if not link or not link.get("origin"):
            return None
        tok = self._access or link["token"]
        url = f"{link['origin']}/debug/state?token={urllib.parse.quote(tok)}"
        try:
            with urllib.request.urlopen(url, timeout=5) as resp:
                return AppSnapshot.from_json(json.loads(resp.read()))
        except urllib.error.HTTPError as exc:
            exc.close()
            if exc.code == 404:
                raise BotError("the server's debug endpoint is off: start it with --debug-endpoint") from None
            self._link = None  # 403: the page token expired (reload / restart); read it again
            return None
        except (urllib.error.URLError, OSError, ValueError, KeyError, TypeError):
            self._link = None
            return None

    def armed(self) -> bool:
        try:
            # armed, and the page confirmed the served robot's view and its key lockout is over
            return bool(
                self.page.evaluate(
                    "() => document.body && document.body.dataset.thriftyArmed === '1'"
                    " && document.body.dataset.thriftyKeys === '1'"
                )
            )
        except Exception:  # noqa: BLE001 - a page mid-navigation: not there yet
            return False

    def denied(self) -> bool:
        try:
            return self.page.get_by_text("Access denied", exact=True).count() > 0
        except Exception:  # noqa: BLE001 - a page mid-navigation: not denied (yet)
            return False

    # ------------------------------------------------------------------ one iteration
    def step(self) -> str:
        """Look once and act once; returns the activity kind (or "down")."""
        t = time.monotonic()
        st = self.fetch_state(fresh=True)  # one page round trip and one HTTP request per look
        if st is None:
            self._outage(t)
            time.sleep(0.25)
            return "down"
        if self._down_since is not None:
            self.report.outages.append(
                {"start": self._down_since - self._t0, "seconds": t - self._down_since}
            )
            self.say(f"[bot] server back after {t - self._down_since:.1f} s")
            self._down_since = None
        self.state = st
        if (
            not self._sound_on
            and self._sound_tries < 3
            and (self._link or {}).get("connected")
            and (st.condition is None or st.condition.serving is None)
        ):
            self._sound_tries += 1
            self._enable_sound()
        self._sample(st, t)
        a = st.activity or ActivityView("none", "", version=-1)
        kind = a.kind
        self._track_part(st, a, t)
        self._check_press(st, t)
        try:
            if kind == "done":
                self.done = True
                self.report.finished = True
            elif kind in ("waiting", "none"):
                self._waiting(st, a, t)
            elif kind == "concentration":
                self._play_cards(t)
            elif kind == "condition":
                self._condition(st, a, t)
            elif kind == "tlx":
                self._tlx(a, t)
        except BotError:
            raise
        except Exception as exc:  # a page that changed under us: note it, go on
            msg = f"{type(exc).__name__}: {_brief(exc)}"
            self.report.errors.append(msg)
            log.debug("bot step error", exc_info=True)
        took = time.monotonic() - t
        loop = self.report.loop_s
        loop.append(round(took, 4))
        if len(loop) > 20000:
            del loop[: len(loop) // 2]
        if took < 0.05:
            time.sleep(0.05 - took)
        return kind

    def _enable_sound(self) -> None:
        """Click the page's "enable sound alerts" button once, as a person would (it also sits
        over the bottom-left corner of the card table)."""
        try:
            btn = self.page.locator("#thrifty-sound-prompt")
            if btn.count() > 0:
                click(self.page, btn, timeout=1.5)
            self._sound_on = bool(
                self.page.evaluate(
                    "() => !!(window.__thriftyBridge && window.__thriftyBridge.state.audioUnlocked)"
                )
            )
        except Exception:  # noqa: BLE001 - not there yet
            pass

    def _outage(self, t: float) -> None:
        if self._down_since is None:
            self._down_since = t
            self.say("[bot] cannot reach the server's debug endpoint; waiting")
        if self.denied():
            raise BotError("access denied: the page URL needs the study's ?token=...")
        if t - self._down_since > self.cfg.outage_timeout_s:
            raise BotError(f"the server was unreachable for {self.cfg.outage_timeout_s:g} s")

    def _sample(self, st: AppSnapshot, t: float) -> None:
        if t - self._last_sample < self.cfg.sample_s:
            return
        self._last_sample = t
        c = st.condition
        self.report.samples.append(
            {
                "t": round(t - self._t0, 2),
                "t_mono": t,
                "server_pid": st.pid,
                "rss_kb": st.rss_kb,
                "stats": st.stats,
                "activity": st.activity.kind if st.activity is not None else None,
                "fleet_step": c.fleet_step if c is not None else None,
                "queue": c.queue if c is not None else None,
                "serving": c.serving if c is not None else None,
                "bridge": {
                    k: v
                    for k, v in (st.bridge or {}).items()
                    if k in ("key_events", "ui_events", "dropped_rate", "dropped_invalid", "refused")
                },
            }
        )

    def _track_part(self, st: AppSnapshot, a: ActivityView, t: float) -> None:
        key = (st.pid, a.version, a.kind)
        if key == self._activity:
            return
        if self.report.parts and self.report.parts[-1].get("t_end") is None:
            self.report.parts[-1]["t_end"] = round(t - self._t0, 3)
        self._activity = key
        self._part_started = t
        self._req = None
        self._await = None
        self._gates = {}
        self._last_t = {}
        self._hold_steps = 0
        self.report.parts.append(
            {
                "kind": a.kind,
                "step_kind": a.step_kind,
                "title": a.title,
                "t_start": round(t - self._t0, 3),
                "t_end": None,
                "server_pid": st.pid,
            }
        )
        self.say(f"[bot {t - self._t0:6.1f}s] {a.kind}: {a.title} ({a.step_kind})")

    # ------------------------------------------------------------------ the experimenter
    def _exp_click(self, name: str, t: float, every: float = 5.0) -> bool:
        if self.experimenter is None or t - self._exp_last.get(name, -1e9) < every:
            return False
        self._exp_last[name] = t
        try:
            click(self.experimenter, self.experimenter.get_by_role("button", name=name, exact=True))
        except Exception as exc:  # noqa: BLE001 - page reconnecting: try again later
            self.report.errors.append(f"experimenter {name!r}: {_brief(exc)}")
            return False
        self.report.experimenter_clicks[name] = self.report.experimenter_clicks.get(name, 0) + 1
        return True

    def _waiting(self, st: AppSnapshot, a: ActivityView, t: float) -> None:
        if self.experimenter is None or t - self._part_started < self.cfg.next_delay_s:
            return
        if st.participant_id is None:
            if self.cfg.participant and t - self._exp_last.get("start", -1e9) > 10:
                self._exp_last["start"] = t
                self._start_participant(self.cfg.participant)
            return
        self._exp_click("Start next part", t)

    def _start_participant(self, pid: str) -> None:
        ex = self.experimenter
        try:
            ex.get_by_role("combobox", name="Participant", exact=True).click(timeout=5000)
            opt = ex.get_by_role("option", name=pid, exact=True)
            if opt.count() > 0:
                opt.first.click(timeout=5000)
            else:
                ex.keyboard.press("Escape")
                ex.get_by_role("textbox", name="New participant ID").fill(pid, timeout=5000)
                click(ex, ex.get_by_role("button", name="Add participant", exact=True))
                time.sleep(1.0)
            click(ex, ex.get_by_role("button", name="Start / resume on the participant page", exact=True))
            self.report.experimenter_clicks["start participant"] = (
                self.report.experimenter_clicks.get("start participant", 0) + 1
            )
        except Exception as exc:  # noqa: BLE001 - recorded in the bot's report
            self.report.errors.append(f"experimenter start {pid}: {_brief(exc)}")

    def _practice_timeout(self, a: ActivityView, t: float) -> None:
        sk = a.step_kind
        if sk in ("practice_operator_demo", "practice_robot_gated"):
            limit = self.cfg.practice_timeout_s
        elif sk == "practice_human_gated":
            limit = self.cfg.exploration_s
        else:
            return
        if t - self._part_started >= limit:
            self._exp_click("Complete current part", t)

    # ------------------------------------------------------------------ robots
    def _supervisor(self, st: AppSnapshot) -> Any:
        key = (st.task.name, st.task.action_scale)
        if self._sup is None or self._sup_task != key:
            from thrifty_core.supervisors import make_supervisor

            self._sup = make_supervisor(key[0] or "peg", mode="keys", action_scale=float(key[1] or 1.0))
            self._sup_task = key
        return self._sup

    def _check_press(self, st: AppSnapshot, t: float) -> None:
        """Has the robot taken the step of the last key press?"""
        if self._await is None:
            return
        robot, before, t_press, press = self._await
        c = st.condition
        if c is None:
            self._await = None
            return
        r = c.robots[robot] if robot < len(c.robots) else None
        if r is not None and r.human_actions > before and not r.busy:
            press.acknowledged = True
            self._await = None
            self._next_key_at = t + self.cfg.key_interval_s
        elif r is None or r.mode != "human" or t - t_press > 5.0:
            self._await = None  # served elsewhere, or the press was refused: look again

    def _press(self, robot: int, key: str, r: RobotView, t: float) -> None:
        press = KeyPress(time.monotonic(), robot, key, len(self.report.parts) - 1)
        self.page.keyboard.press(PLAYWRIGHT_KEYS.get(key, key))
        self.report.presses.append(press)
        self._await = (robot, r.human_actions, t, press)
        if not self._first_key_done:
            self._first_key_done = True
            self.report.reaction_s.append(round(t - self._req_seen, 3))

    def _drive(self, st: AppSnapshot, c: ConditionSnapshot, robot: int, t: float) -> None:
        """One teleop key for the robot under our control, when it is ready for one."""
        r = c.robots[robot]
        if self._await is not None or r.busy or r.pending or t < self._next_key_at:
            return
        if t - self._req_seen < self.cfg.reaction_s or r.obs is None or not (self._link or {}).get("armed"):
            return
        key = self._supervisor(st).act_key(np.asarray(r.obs, dtype=float))
        if key is None:  # nothing to do at this state: a person would nudge it after a while
            self._none_since = self._none_since or t
            if t - self._none_since < 2.0:
                return
            key = "r"
        self._none_since = None
        self._press(robot, key, r, t)

    def _condition(self, st: AppSnapshot, a: ActivityView, t: float) -> None:
        c = st.condition
        self._practice_timeout(a, t)
        if c is None or c.finished:
            return
        busy = self._human_gated(st, c, t) if c.human_gated else self._robot_gated(st, c, t)
        if not busy and a.has_game:
            self._play_cards(t)

    def _new_request(self, key: tuple[int, float | None], t: float, react: bool = True) -> None:
        if key != self._req:
            self._req = key
            self._req_seen = t if react else t - self.cfg.reaction_s  # a take-over: no reaction delay
            self._first_key_done = False
            self._none_since = None
            self._hold_steps = 0
            self.report.requests_seen += 1

    def _robot_gated(self, st: AppSnapshot, c: ConditionSnapshot, t: float) -> bool:
        serving = c.serving
        if serving is None:
            self._req = None
            return False
        r = c.robots[serving]
        self._new_request((serving, r.served_at), t)
        if r.mode == "human":
            self._drive(st, c, serving, t)
        return True

    def _gate(self, robot: int) -> Any:
        g = self._gates.get(robot)
        if g is None:
            from thrifty_core.simulated_human import SimulatedHuman, SimulatedHumanConfig

            g = self._gates[robot] = SimulatedHuman(
                SimulatedHumanConfig(takeover_patience=self.cfg.takeover_patience)
            )
        return g

    def _human_gated(self, st: AppSnapshot, c: ConditionSnapshot, t: float) -> bool:
        sup = self._supervisor(st)
        serving = c.serving
        if serving is None:
            self._req = None
            if t < self._hg_cooldown:
                return False
            for r in c.robots:
                # a state shown while its next step is in flight is judged too (on a loaded
                # machine a robot is nearly always mid-step): the fleet applies a take-over
                # asked for mid-step when that step finishes
                if r.mode != "autonomous" or r.obs is None or r.policy_action is None:
                    continue
                if self._last_t.get(r.robot) == (r.episode, r.t):
                    continue  # judged this state already
                self._last_t[r.robot] = (r.episode, r.t)
                expert = sup.act(np.asarray(r.obs, dtype=float))
                if self._gate(r.robot).wants_control(expert, np.asarray(r.policy_action), False):
                    self.page.keyboard.press(str(r.robot + 1))
                    self.report.takeovers += 1
                    self._hg_cooldown = t + 2.0  # the take-over shows up in the state
                    return True
            return False
        rs = c.robots[serving]
        self._new_request((serving, rs.served_at), t, react=False)
        if rs.mode != "human":
            return True
        if (
            self._await is None
            and not rs.busy
            and not rs.pending
            and rs.obs is not None
            and self._first_key_done
            and self._last_t.get(serving) != (rs.episode, rs.t)
        ):
            # a step of ours finished: does the watching supervisor want to hand back?
            self._last_t[serving] = (rs.episode, rs.t)
            self._hold_steps += 1
            expert = sup.act(np.asarray(rs.obs, dtype=float))
            pa = rs.policy_action
            wants = True if pa is None else self._gate(serving).wants_control(expert, np.asarray(pa), True)
            if not wants or self._hold_steps >= self.cfg.max_hold_steps:
                click(self.page, self.page.get_by_role("button", name=f"Hand back Robot {serving + 1}"))
                self.report.handbacks += 1
                self._hg_cooldown = t + 1.0
                self._gate(serving).reset()
                return True
        self._drive(st, c, serving, t)
        return True

    # ------------------------------------------------------------------ Concentration
    def _play_cards(self, t: float) -> None:
        if t < self._next_flip:
            return
        self._next_flip = t + self.cfg.flip_interval_s
        cards = self.page.evaluate(_JS_CARDS)
        if not cards:
            return
        card = self.cards.choose([tuple(c) for c in cards])
        if card is None:
            return
        click(self.page, f"[data-testid=concentration] img[data-card='{card}']", timeout=4.0)
        self.report.flips += 1
        end = time.monotonic() + 1.5
        while time.monotonic() < end:  # the page shows the flip once the server has it
            state = self.page.evaluate(
                f"() => {{ const e = document.querySelector("
                f"\"[data-testid=concentration] img[data-card='{card}']\"); "
                f"return e ? [e.dataset.state, e.dataset.face] : null; }}"
            )
            if state and state[0] != "down":
                self.report.flips_seen += 1
                if state[1] and self.rng.random() < self.cfg.memory:
                    self.cards.known[card] = state[1]
                break
            time.sleep(0.05)

    # ------------------------------------------------------------------ TLX
    def _tlx(self, a: ActivityView, t: float) -> None:
        """Mark every scale (a click on one of its radio marks) and every pairwise comparison
        on the page, then click "Submit answers" (the page refuses a form with a gap)."""
        if self._tlx_version == a.version or t - self._part_started < 0.5:
            return
        form = self.page.locator("[data-testid=tlx-form]")
        if form.count() == 0:
            return
        shape = self.page.evaluate(
            "() => { const f = document.querySelector('[data-testid=tlx-form]'); if (!f) return null;"
            " const g = [...f.querySelectorAll('fieldset[data-scale]')].map(e => [e.dataset.part, e.dataset.scale,"
            " [...e.querySelectorAll('input')].map(i => Number(i.value))]);"
            " const p = [...f.querySelectorAll('fieldset[data-pair]')].map(e => [e.dataset.pair,"
            " [...e.querySelectorAll('input')].map(i => i.value)]);"
            " return [g, p]; }"
        )
        if not shape:
            return
        groups, pairs = shape
        answers = []
        for part, scale, values in groups:
            if self.cfg.tlx_value is not None:
                v = min(values, key=lambda x: abs(x - self.cfg.tlx_value))
            else:
                v = values[int(self.rng.integers(0, len(values)))]
            click(self.page, f"[data-testid=tlx-form] input[name='tlx-{part}-{scale}'][value='{v}']")
            answers.append(float(v))
        choices = []
        for i, sides in pairs:
            side = sides[int(self.rng.integers(0, 2))]
            click(self.page, f"[data-testid=tlx-form] input[name='tlx-pair-{i}'][value='{side}']")
            choices.append(side)
        click(self.page, "[data-testid=tlx-submit]")
        self._tlx_version = a.version
        self.report.tlx_submitted += 1
        self.report.tlx_answers.append({"t": round(t - self._t0, 2), "values": answers, "choices": choices})


__all__ = [
    "CHROMIUM_ARGS",
    "BotConfig",
    "BotError",
    "BotReport",
    "BrowserBot",
    "CardPlayer",
    "KeyPress",
    "click",
]
