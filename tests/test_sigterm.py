"""`kill PID` (SIGTERM) of a command that runs worker processes: the command unwinds like Ctrl-C,
exits 143 with one line, and leaves no process of its own running. Before, `serve` killed while
it prepared its policies left its two demo-collecting pool workers running on their own for
minutes (a SIGTERM reaches only the main process; the executor's exit waited for every chunk)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def processes_with(marker: str) -> list[int]:
    """Live processes whose environment holds ``marker`` (the command and everything it started)."""
    found = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            if marker.encode() in (p / "environ").read_bytes():
                stat = (p / "stat").read_text()
                if stat.rsplit(")", 1)[1].split()[0] != "Z":  # zombies are gone already
                    found.append(int(p.name))
        except OSError:
            continue
    return found


def test_sigterm_during_preparation_ends_the_pool_workers_and_exits_143(tmp_path):
    marker = f"THRIFTY_SIGTERM_TEST={uuid.uuid4().hex}"
    env = dict(os.environ, **dict([marker.split("=", 1)]))
    log = tmp_path / "log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--prepare-only", "--port", "8391",
             "--bridge-port", "8392", "--experimenter-port", "8393", "--cache", str(tmp_path / "cache")],
            cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        # the preparation's pool is running: the command plus at least two worker processes
        while len(processes_with(marker)) < 3 and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()[-2000:]
            time.sleep(0.5)
        assert len(processes_with(marker)) >= 3, "the preparation's workers never started"
        time.sleep(2.0)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    assert rc == 143, text[-2000:]
    assert "thrifty-study: terminated" in text and "Traceback" not in text
    deadline = time.monotonic() + 15
    while processes_with(marker) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = processes_with(marker)
    for pid in left:  # do not leave them to the rest of the suite
        os.kill(pid, signal.SIGKILL)
    assert not left, f"left running after the command exited: {left}"
    # nothing half-written: the prepared cache holds no demos file (the collection did not end)
    assert not list((tmp_path / "cache").rglob("*.hdf5"))
