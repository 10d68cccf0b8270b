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


def terminate(proc: subprocess.Popen, log: Path, marker: str, wait_s: float) -> str:
    """SIGTERM ``proc`` (killed if it does not end in ``wait_s``); asserts exit 143 and that no
    process with ``marker`` is left (those found are killed: not left to the rest of the
    suite); returns its output."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    text = log.read_text()
    assert proc.returncode == 143, text[-2000:]
    deadline = time.monotonic() + 30
    while processes_with(marker) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = processes_with(marker)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"left running after the command exited: {left}"
    return text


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
    finally:
        text = terminate(proc, log, marker, wait_s=60)
    assert "thrifty-study: terminated" in text and "Traceback" not in text
    # nothing half-written: the prepared cache holds no demos file (the collection did not end)
    assert not list((tmp_path / "cache").rglob("*.hdf5"))


def test_sigterm_of_a_sweep_on_ray_exits_143_with_one_line_and_ends_ray(tmp_path):
    """ray.init puts its own handler on SIGTERM (a C stack dump, then death); the sweep puts the
    CLI's back: `kill PID` of a running sweep unwinds, cancels its runs, shuts Ray down."""
    import pytest

    pytest.importorskip("ray")
    marker = f"THRIFTY_SIGTERM_TEST={uuid.uuid4().hex}"
    env = dict(os.environ, **dict([marker.split("=", 1)]))
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(
        '[fleet]\ntask = "fake"\nrobots = [3]\noperators = [1]\npolicies = ["fifo"]\n'
        'steps = 1000000\nout = "fgrid"\n'
    )
    log = tmp_path / "log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "sweep", str(cfg)],
            cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while "on Ray" not in log.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()[-2000:]
            time.sleep(0.5)
        assert "on Ray" in log.read_text(), "the sweep never started its runs"
        time.sleep(5.0)  # the run is going on a Ray worker
        assert proc.poll() is None, log.read_text()[-2000:]
    finally:
        text = terminate(proc, log, marker, wait_s=120)
    assert text.rstrip().endswith("thrifty-study: terminated"), text[-2000:]
    assert "SIGTERM received" not in text and "Traceback" not in text, text[-2000:]
    # the cut-short cell left no finished-looking folder
    assert not (tmp_path / "fgrid" / "fake-n3-m1-seed0" / "metrics.csv").exists()
