"""Small helpers shared by the app tests: a free TCP port, polling with a deadline, the tiny
cached preparation and a running in-process app."""

from __future__ import annotations

import socket
import time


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


def running_app(cfg):
    """Start a ThriftyApp for ``cfg``, yield it once ready, stop it (for module fixtures)."""
    from app.server import ThriftyApp

    a = ThriftyApp(cfg).start()
    try:
        assert a.ready.wait(900), "the app did not get ready"
        assert not a.message, a.message
        yield a
    finally:
        a.stop()
