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

import pytest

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


def launch(args: list[str], log: Path) -> tuple[subprocess.Popen, str]:
    """Start ``thrifty-study ARGS`` (output to ``log``), its processes marked by an environment
    variable; returns (process, marker)."""
    marker = f"THRIFTY_SIGTERM_TEST={uuid.uuid4().hex}"
    env = dict(os.environ, **dict([marker.split("=", 1)]))
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", *args], cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT
        )
    return proc, marker


def wait_for(proc: subprocess.Popen, log: Path, ready, what: str, timeout: float = 240) -> None:
    """Wait until ``ready()`` holds on two polls in a row (0.5 s apart: a short-lived helper
    process must not count) while the command runs; fails with ``what`` if it never does."""
    deadline = time.monotonic() + timeout
    hits = 0
    while hits < 2:
        assert time.monotonic() < deadline, what
        assert proc.poll() is None, log.read_text()[-2000:]
        hits = hits + 1 if ready() else 0
        time.sleep(0.5)


def terminate(
    proc: subprocess.Popen, log: Path, marker: str, wait_s: float, sig: int = signal.SIGTERM, code: int = 143
) -> str:
    """Send ``sig`` (SIGTERM) to ``proc`` (killed if it does not end in ``wait_s``); asserts exit
    ``code`` (143) and that no process with ``marker`` is left (those found are killed: not left
    to the rest of the suite); returns its output."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    text = log.read_text()
    assert proc.returncode == code, text[-2000:]
    deadline = time.monotonic() + 30
    while processes_with(marker) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = processes_with(marker)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"left running after the command exited: {left}"
    return text


def test_sigterm_during_preparation_ends_the_pool_workers_and_exits_143(tmp_path):
    log = tmp_path / "log"
    proc, marker = launch(
        ["serve", "--prepare-only", "--port", "8391", "--bridge-port", "8392", "--experimenter-port", "8393",
         "--cache", str(tmp_path / "cache")],
        log,
    )  # fmt: skip
    try:
        # the preparation's pool is running: the command plus at least two worker processes
        wait_for(
            proc, log, lambda: len(processes_with(marker)) >= 3, "the preparation's workers never started"
        )
        time.sleep(2.0)
    finally:
        text = terminate(proc, log, marker, wait_s=60)
    assert "thrifty-study: terminated" in text and "Traceback" not in text
    # nothing half-written: the prepared cache holds no demos file (the collection did not end)
    assert not list((tmp_path / "cache").rglob("*.hdf5"))


@pytest.mark.parametrize(
    "sig, code, line",
    [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")],
    ids=["kill", "ctrl-c"],
)
def test_a_signal_to_a_sweep_on_ray_exits_with_one_line_and_ends_ray(tmp_path, sig, code, line):
    """ray.init puts its own handler on SIGTERM (a C stack dump, then death); the sweep puts the
    CLI's back: `kill PID` (SIGTERM, 143) or Ctrl-C (SIGINT, 130; here to the sweep's process
    alone, the hard case: a terminal sends it to Ray's processes too) of a running sweep unwinds,
    cancels its runs, shuts Ray down."""
    pytest.importorskip("ray")
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(
        '[fleet]\ntask = "fake"\nrobots = [3]\noperators = [1]\npolicies = ["fifo"]\n'
        'steps = 1000000\nout = "fgrid"\n'
    )
    log = tmp_path / "log"
    proc, marker = launch(["sweep", str(cfg)], log)
    try:
        wait_for(proc, log, lambda: "on Ray" in log.read_text(), "the sweep never started its runs")
        time.sleep(5.0)  # the run is going on a Ray worker
        assert proc.poll() is None, log.read_text()[-2000:]
    finally:
        text = terminate(proc, log, marker, wait_s=120, sig=sig, code=code)
    assert text.rstrip().endswith(f"thrifty-study: {line}"), text[-2000:]
    assert "SIGTERM received" not in text and "Traceback" not in text, text[-2000:]
    # the cut-short cell left no finished-looking folder
    assert not (tmp_path / "fgrid" / "fake-n3-m1-seed0" / "metrics.csv").exists()


def test_sigterm_while_the_simulators_start_closes_them_and_leaves_no_shared_memory(tmp_path):
    """`serve` starts its robot simulators while it prepares the policies; a SIGTERM then used to
    leave the started workers' shared-memory pose buffers to Python's resource tracker ("There
    appear to be 3 leaked shared_memory objects" at exit): the app now closes every simulator
    started so far, also those its start-up has not handed over yet."""
    log = tmp_path / "log"
    proc, marker = launch(
        ["serve", "--demo", "--robots", "3", "--port", "8394", "--bridge-port", "8395", "--experimenter-port", "8396",
         "--cache", str(tmp_path / "cache")],
        log,
    )  # fmt: skip
    try:
        # the command, its resource tracker, 3 simulators and the preparation's pool workers
        wait_for(proc, log, lambda: len(processes_with(marker)) >= 6, "the simulators never started")
        time.sleep(2.0)
    finally:
        terminate(proc, log, marker, wait_s=60)  # also waits for the resource tracker to end
    text = log.read_text()
    assert "thrifty-study: terminated" in text and "Traceback" not in text, text[-2000:]
    assert "leaked shared_memory" not in text, text[-2000:]


def test_two_threads_closing_one_simulator_close_its_pipe_once():
    """The app stopping (main thread) and the simulators' start failing on its own thread both
    close the same simulators: the pipe handle used to be closed twice, and the second close
    raised EBADF, which replaced the SIGTERM's exit 143 by an error whose exit then waited for
    the preparation's process pool (CI: killed after 60 s). Now one closes, the other returns."""
    import threading

    from thrifty_core.fleet.workers import ProcessRobot

    robot = ProcessRobot("fake").wait_ready()
    pipe = robot.connection
    calls = []
    real_close = pipe.close

    def counted_close():
        calls.append(threading.current_thread().name)
        time.sleep(0.2)  # both closers are inside close() at once
        real_close()

    pipe.close = counted_close
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def closer():
        start.wait()
        try:
            robot.close()
        except BaseException as exc:  # noqa: BLE001 - the test reports it
            errors.append(exc)

    threads = [threading.Thread(target=closer, name=f"closer-{i}") for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert errors == [] and len(calls) == 1, (errors, calls)
    assert not robot.alive and robot.poses.arr is None
    robot.close()  # and a third close later is a no-op
    assert len(calls) == 1


def test_a_failure_on_the_way_out_after_a_sigterm_still_exits_143_and_ends_the_workers(monkeypatch, capsys):
    """Whatever a command raises once a SIGTERM came (here: a part that fails to close, as the
    simulators' pipe did), the exit is 143 with one line, and its worker processes are ended:
    before, the error took the exit-2 path, which left a process pool's workers running and the
    interpreter's exit waiting for them."""
    import errno
    import multiprocessing

    from app import cli
    from thrifty_core.errors import Terminated

    ctx = multiprocessing.get_context("spawn")
    worker = ctx.Process(target=time.sleep, args=(120,), daemon=False)

    class FailsOnTheWayOut:
        def run(self) -> int:
            worker.start()
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(30)
            except Terminated:
                raise OSError(errno.EBADF, "Bad file descriptor") from None
            return 0

    monkeypatch.setattr(cli, "_parse", lambda args: FailsOnTheWayOut())
    try:
        assert cli.main(["serve"]) == 143
        err = capsys.readouterr().err
        assert err.strip().splitlines() == ["thrifty-study: terminated"], err
        worker.join(10)
        assert not worker.is_alive()
    finally:
        if worker.is_alive():
            worker.kill()


def test_stop_stops_every_part_when_one_fails_and_raises_the_first(tmp_path, caplog):
    """ThriftyApp.stop: a part that fails to stop (a simulator's close raising) no longer skips
    the parts after it (the other simulators, the study file, the web server)."""
    import errno

    from waiting import free_port

    from app.server import ServeConfig, ThriftyApp

    cfg = ServeConfig(
        port=free_port(), experimenter_port=free_port(), bridge_port=free_port(), robots=1, demo=True
    )
    app = ThriftyApp(cfg)
    closed: list[str] = []

    class Part:
        def __init__(self, name: str, fail: bool = False) -> None:
            self.name, self.fail = name, fail

        def close(self) -> None:
            closed.append(self.name)
            if self.fail:
                raise OSError(errno.EBADF, f"{self.name} failed")

    app.robots = [Part("robot 1", fail=True), Part("robot 2", fail=True), Part("robot 3")]
    app.study = Part("study")  # type: ignore[assignment]
    with pytest.raises(OSError, match="robot 1 failed"):
        app.stop()
    assert closed == ["robot 1", "robot 2", "robot 3", "study"]
    assert "stopping robot 2's simulator failed" in caplog.text
    assert app.stopping.is_set()
