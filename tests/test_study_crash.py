"""Kill a process with SIGKILL mid-condition: every acknowledged event survives, and the
session can be resumed."""

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

from fake_session import drive_session, small_config

from study.protocol import Study
from thrifty_core.events import FakeClock

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import sys, threading
import numpy as np
from study.protocol import Study
from thrifty_core.events import ConditionStart, RobotAction, SystemClock

db, pid = sys.argv[1], sys.argv[2]
study = Study.open(db)
step = study.next(pid)
assert step.kind == "condition", step
sink = study.sink(pid)
clock = SystemClock()
out = threading.Lock()
print("STEP", step.run_id, flush=True)
sink.record(ConditionStart(t_mono=clock.monotonic(), t_wall=clock.wall(), algorithm=step.algorithm))

def robot(r):
    rng = np.random.default_rng(r)
    k = 0
    while True:
        ev = RobotAction(t_mono=clock.monotonic(), t_wall=clock.wall(), robot=r, fleet_step=k,
                         arrays={"obs": rng.normal(size=51), "action": rng.uniform(-1, 1, 5)})
        eid = sink.record(ev)  # returns once committed
        with out:
            print("ACK", eid, flush=True)
        k += 1

for r in range(3):
    threading.Thread(target=robot, args=(r,), daemon=True).start()
threading.Event().wait()
"""


def test_sigkill_mid_condition_keeps_acknowledged_events(tmp_path):
    db = tmp_path / "crash.sqlite"
    clock = FakeClock()
    with Study.create(db, small_config(50), clock) as s:
        pid = s.add_participant("K1")
        drive_session(s, pid, clock, max_steps=4)  # practice done; the condition is next
        before = s.store.event_count()

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(db), pid],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    watchdog = threading.Timer(120, child.kill)
    watchdog.start()
    acked: list[int] = []
    run_id = None
    try:
        for line in child.stdout:
            kind, value = line.split()
            if kind == "STEP":
                run_id = int(value)
            else:
                acked.append(int(value))
            if len(acked) >= 150:
                os.kill(child.pid, signal.SIGKILL)
                break
        rest, err = child.communicate(timeout=30)
    finally:
        watchdog.cancel()
    assert child.returncode == -signal.SIGKILL, err
    acked += [int(ln.split()[1]) for ln in rest.splitlines() if ln.startswith("ACK")]
    assert run_id is not None and len(acked) >= 150

    with Study.open(db, clock) as s:  # opens cleanly (quick_check) after the kill
        rows = s.store.query("SELECT id, condition_run, type FROM events WHERE id > ?", [0])
        stored = {r["id"]: r for r in rows}
        missing = [i for i in acked if i not in stored]
        assert missing == []
        assert all(stored[i]["condition_run"] == run_id for i in acked)
        assert all(stored[i]["type"] == "robot_action" for i in acked)
        # at most the events in flight at the kill (one per thread) are stored unacknowledged
        in_run = s.store.event_count(run_id)
        assert len(acked) + 1 <= in_run <= len(acked) + 1 + 3
        assert s.store.event_count() == before + in_run
        arrays = [e.arrays for e in s.store.iter_events(run_id, types=("robot_action",), arrays=True)]
        assert all(a["obs"].shape == (51,) and a["action"].shape == (5,) for a in arrays)

        prog = s.progress(pid)
        assert prog.current.run_id == run_id and prog.stale
        step = s.resume(pid)
        assert step.kind == "condition" and step.attempt == 2 and step.index == 4
        old = s.store.query("SELECT status, flags FROM condition_run WHERE id = ?", [run_id])[0]
        assert old["status"] == "interrupted" and old["flags"] == "interrupted"
        drive_session(s, pid, clock)
        assert s.progress(pid).state == "finished"
        assert s.store.event_count(run_id) == in_run  # the interrupted attempt is kept
