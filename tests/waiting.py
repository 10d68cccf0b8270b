"""Small helpers shared by the app tests: a free TCP port, polling with a deadline, the tiny
cached preparation, a study file and a running in-process app."""

from __future__ import annotations

import socket
import time
from contextlib import contextmanager


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout=30.0, what="condition", every=0.1):
    """Poll ``cond()`` until it returns something truthy (returned), or fail after ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def policy_cache():
    """Where the app tests' tiny prepared policies are cached ($THRIFTY_TEST_CACHE)."""
    import os
    import tempfile
    from pathlib import Path

    return Path(os.environ.get("THRIFTY_TEST_CACHE", Path(tempfile.gettempdir()) / "thrifty-test-cache"))


def tiny_prepare():
    """The app tests' preparation: 2 demos, a few gradient steps (cached in policy_cache())."""
    from app.prepare import PrepareConfig

    return PrepareConfig(demos=2, q_rollouts=1, policy_steps=60, q_steps=60, workers=1)


def new_study(db, raw, *participants):
    """A study file at ``db`` with the design ``raw`` (study.config's TOML layout as a dict)
    and these participants; returns ``db``."""
    from study.config import config_from_dict
    from study.protocol import Study

    with Study.create(db, config_from_dict(raw)) as st:
        for pid in participants:
            st.add_participant(pid)
    return db


def running_app(cfg, setup=None):
    """Start a ThriftyApp for ``cfg``, yield it once ready, stop it (for module fixtures).
    ``setup(app)`` runs before the start (e.g. to wrap ``app._on_fleet_event``)."""
    from app.server import ThriftyApp

    a = ThriftyApp(cfg)
    if setup is not None:
        setup(a)
    a.start()
    try:
        assert a.ready.wait(900), "the app did not get ready"
        assert not a.message, a.message
        yield a
    finally:
        a.stop()


app_running = contextmanager(running_app)  # the same, as a ``with`` block inside a test


def shot(page, name: str) -> None:
    """Screenshots go to $THRIFTY_ARTIFACTS (e.g. docs/img when refreshing the docs)."""
    import os
    from pathlib import Path

    folder = os.environ.get("THRIFTY_ARTIFACTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(folder) / f"{name}.png"))


# The browser tests' Chromium flags (app.bot.CHROMIUM_ARGS adds the bot's "keep a background
# tab running" flags; the modules that used those pass them to headless_chromium).
BROWSER_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


# The 3D view renders in software here (SwiftShader): at full resolution one open page keeps
# a core busy (docs/BENCHMARKS.md). Test pages render it at RENDER_DPR (viser's ``?fixedDpr=``,
# as the bot's pages do) unless screenshots are being taken for the docs ($THRIFTY_ARTIFACTS).
RENDER_DPR = 0.25


def render_scale_script() -> str | None:
    """The init script that lowers the 3D view's resolution, or None while taking screenshots."""
    import os

    from app.bot import render_dpr_script

    return None if os.environ.get("THRIFTY_ARTIFACTS") else render_dpr_script(RENDER_DPR)


class LightBrowser:
    """A Playwright browser whose new pages and contexts render the 3D view at RENDER_DPR."""

    def __init__(self, browser):
        self._b = browser
        self._script = render_scale_script()

    def new_page(self, **kw):
        page = self._b.new_page(**kw)
        if self._script:
            page.add_init_script(self._script)
        return page

    def new_context(self, **kw):
        ctx = self._b.new_context(**kw)
        if self._script:
            ctx.add_init_script(self._script)
        return ctx

    def __getattr__(self, name):
        return getattr(self._b, name)


def headless_chromium(args=None):
    """Debian's chromium under Playwright (``args``: its flags, default BROWSER_ARGS); yield
    it (a LightBrowser), close it (module fixtures)."""
    import shutil

    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=shutil.which("chromium"), args=args or BROWSER_ARGS)
        try:
            yield LightBrowser(b)
        finally:
            b.close()


def wait_participant_bridge(app, timeout: float = 30.0) -> None:
    """Until the participant's page has its key bridge socket open."""

    def connected():
        pid = app.participant
        page = app.bridge.page(pid) if pid is not None else None
        return page is not None and page.connected

    wait_for(connected, timeout, "the bridge to connect")


def client_of(app, page) -> int | None:
    """The page's viser client id, from its bridge token (also for refused pages)."""
    try:
        tok = page.evaluate("() => window.__thriftyBridge ? window.__thriftyBridge.token : null")
    except Exception:  # noqa: BLE001 - navigating
        return None
    with app.bridge._lock:
        return app.bridge._tokens.get(tok) if tok else None
