"""A simulator worker that dies is replaced (docs/RELIABILITY.md, "worker SIGKILL mid-condition").

Real robosuite workers (peg, a short horizon): a SIGKILLed worker is respawned on the same
shared-memory pose buffer and put back in its last committed state; under the realtime driver
its robot resumes, the condition runs all its fleet steps, a ``worker_restarted`` event records
it and no event is lost. Two failures in a row (or a replacement that cannot start) stop the
part with the driver's error, as any worker failure did before.
"""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest
from fakes import NeverAsk

from thrifty_core.events import Emitter, ListSink
from thrifty_core.fleet import Fleet
from thrifty_core.fleet.realtime import RealtimeDriver
from thrifty_core.fleet.workers import (
    GetStateRequest,
    ProcessRobot,
    ResetRequest,
    StateReply,
    StepDone,
    StepRequest,
)

OPTIONS = {"horizon": 40, "noise_std": 0.0}
ACTION = np.array([0.3, 0.0, 0.0, 0.0, -1.0])


def _slice(robot: ProcessRobot, key: str) -> slice:
    i = 0
    for name, width in robot.spec.obs_layout:
        if name == key:
            return slice(i, i + width)
        i += width
    raise KeyError(key)


def _kill(robot: ProcessRobot) -> int:
    pid = robot.pid
    os.kill(pid, signal.SIGKILL)
    robot._proc.join(10)  # it is gone (the handle reaps it)
    return pid


@pytest.fixture(scope="module")
def worker():
    r = ProcessRobot("peg", OPTIONS).wait_ready()
    yield r
    r.close()


@pytest.fixture
def robot(worker):
    """The module's worker, alive and idle (a test may leave it killed: it is replaced)."""
    worker._options = dict(OPTIONS)
    if not worker.alive:
        worker.restart()
    assert not worker.busy
    worker.restarts = 0
    return worker


def test_a_killed_worker_is_respawned_in_its_last_committed_state(robot):
    robot.call(ResetRequest(3))
    for _ in range(3):
        last = robot.call(StepRequest(ACTION, 0.0))
    assert isinstance(last, StepDone)
    state, t = robot.committed
    assert t == 3 and np.array_equal(state, last.committed[0])
    obs = last.obs
    poses, seq = robot.poses, robot.poses.read()[2]
    old = _kill(robot)
    assert not robot.alive and robot.exit_cause == "killed by SIGKILL"
    seconds = robot.restart()
    assert seconds > 0 and robot.alive and robot.pid != old and robot.restarts == 1
    # the new simulator is exactly where the old one was (MuJoCo state, gripper, warm start)
    reply = robot.call(GetStateRequest())
    assert isinstance(reply, StateReply) and np.array_equal(reply.state, state) and reply.t == 3
    # its end-effector too (the step's observation comes from kinematics one physics substep
    # behind the state, hence micrometres)
    eef = _slice(robot, "robot0_eef_pos")
    assert np.allclose(robot.restored_obs[eef], obs[eef], rtol=0, atol=1e-5)
    # the viewer's pose buffer is the same object, and the new worker writes into it
    assert robot.poses is poses
    assert robot.poses.read()[2] > seq and int(robot.poses.arr[0]) % 2 == 0
    # the next step starts from that state, as the killed worker's would have
    step = robot.call(StepRequest(ACTION, 0.0))
    assert isinstance(step, StepDone) and np.array_equal(step.state, state) and step.info["t"] == 4


class KillAt(NeverAsk):
    """Autonomous controller that SIGKILLs the robot's worker while fleet step ``at`` runs."""

    def __init__(self, robot: ProcessRobot, sink: ListSink, at: int, delay: float) -> None:
        super().__init__(action=0.3)
        self.robot, self.sink, self.at, self.delay = robot, sink, at, delay
        self.calls = 0
        self.killed: dict = {}

    def decide_robot(self, obs):
        self.calls += 1
        if self.calls == self.at:  # the robot is idle now: its committed state is step at-1's end
            self.killed["state"] = self.robot.committed[0].copy()
            self.killed["t"] = self.robot.committed[1]
            self.killed["events"] = list(self.sink.events)
            self.killed["pid"] = self.robot.pid
            # mid-step: the driver sends this step right after; the kill lands while it runs
            threading.Timer(self.delay, os.kill, (self.robot.pid, signal.SIGKILL)).start()
        return super().decide_robot(obs)


def _run(robot, *, steps: int, at: int, speed: float, delay: float, on_restart=None):
    sink = ListSink()
    emitter = Emitter(sink)
    ctrl = KillAt(robot, sink, at, delay)
    fleet = Fleet(1, ctrl, emitter, steps=steps, seeds=lambda r, e: 7 + e)
    errors: list[str] = []
    if on_restart is not None:
        emitter.add_listener(lambda ev: ev.type == "worker_restarted" and on_restart(ev))
    driver = RealtimeDriver(fleet, [robot], speed=speed, on_error=errors.append).start()
    assert driver.wait(180), "the condition did not end"
    driver.stop()
    return sink, ctrl, fleet, driver, errors


def test_a_worker_killed_mid_step_is_replaced_and_the_condition_goes_on(robot):
    # speed 0.5: a paced env step lasts 1.1 s, the kill comes 0.1 s into fleet step 3
    sink, ctrl, fleet, driver, errors = _run(robot, steps=6, at=3, speed=0.5, delay=0.1)
    assert errors == [] and driver.stats.errors == [] and not sink.of_type("error")
    assert fleet.finished and fleet.fleet_step == 6
    (ev,) = sink.of_type("worker_restarted")
    assert (ev.robot, ev.fleet_step) == (0, 3)
    assert ev.data["exit_code"] == -signal.SIGKILL and "SIGKILL" in ev.data["cause"]
    assert ev.data["resumed"] == "step" and ev.data["t"] == 2 and ev.data["seconds"] > 0
    assert ev.data["pid"] == robot.pid != ctrl.killed["pid"] and robot.restarts == 1
    # one action per fleet step, in order, and step 3 ran from the committed state
    acts = sink.of_type("robot_action")
    assert [a.fleet_step for a in acts] == [1, 2, 3, 4, 5, 6]
    assert [a.data["t"] for a in acts] == [1, 2, 3, 4, 5, 6]
    assert np.array_equal(acts[2].arrays["state"], ctrl.killed["state"])
    assert ctrl.killed["t"] == 2
    # the restored simulator's observation (end-effector included) is the one the fleet held
    # from the killed worker's last step, which step 3 started from
    eef = _slice(robot, "robot0_eef_pos")
    assert np.allclose(robot.restored_obs[eef], acts[2].arrays["obs"][eef], rtol=0, atol=1e-5)
    # nothing lost: every event from before the kill is still there, unchanged and in order
    before = ctrl.killed["events"]
    assert sink.events[: len(before)] == before
    assert sink.events.index(ev) < sink.events.index(acts[2])
    assert driver.stats.restarts and driver.stats.restarts[0]["robot"] == 0


@pytest.mark.parametrize("how", ["killed again", "respawn fails"])
def test_two_failures_in_a_row_stop_the_part_with_the_error(robot, how):
    kills = []

    def again(ev):  # the replacement dies before it finishes the step it was given
        kills.append(ev.data["pid"])
        os.kill(ev.data["pid"], signal.SIGKILL)

    if how == "respawn fails":
        robot._options = dict(OPTIONS, horizon=0)  # the new worker refuses to build its task
    sink, ctrl, fleet, driver, errors = _run(
        robot, steps=6, at=2, speed=0.0, delay=0.0, on_restart=again if how == "killed again" else None
    )
    assert len(errors) == 1 and driver.stats.errors == errors
    msg = errors[0]
    assert msg.startswith("WorkerError: the simulator of robot 1 failed")  # "This part was stopped: ..."
    if how == "killed again":
        assert "twice in a row" in msg and "SIGKILL" in msg and len(kills) == 1
        assert len(sink.of_type("worker_restarted")) == 1
    else:
        assert "could not be restarted" in msg and "horizon must be >= 1" in msg
        assert sink.of_type("worker_restarted") == []
    (err,) = sink.of_type("error")
    assert err.data["message"] == msg
    assert fleet.finished and fleet.fleet_step < 6
    assert [a.fleet_step for a in sink.of_type("robot_action")] == [1]
    assert not driver.running
    # the next part replaces the dead worker when it starts, and runs
    robot._options = dict(OPTIONS)
    sink2 = ListSink()
    fleet2 = Fleet(1, NeverAsk(action=0.3), Emitter(sink2), steps=2)
    errors2: list[str] = []
    driver2 = RealtimeDriver(fleet2, [robot], speed=0.0, on_error=errors2.append).start()
    assert driver2.wait(120)
    driver2.stop()
    assert errors2 == [] and fleet2.fleet_step == 2 and robot.alive
    (ev,) = sink2.of_type("worker_restarted")
    assert ev.data["resumed"] == "reset" and ev.robot == 0
    assert [a.fleet_step for a in sink2.of_type("robot_action")] == [1, 2]


# ----------------------------------------------------------------------------- the live app
def _rows(db) -> list[tuple]:
    import sqlite3

    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        return con.execute(
            "SELECT id, condition_run, type, robot, fleet_step, t_mono, t_wall, data, arrays "
            "FROM events ORDER BY id"
        ).fetchall()
    finally:
        con.close()


def test_a_worker_killed_mid_condition_in_the_app_is_replaced_and_nothing_is_lost(tmp_path):
    """The in-process app (study mode, 2 robots, HG-DAgger: the robots run without a person),
    robot 2's worker SIGKILLed at fleet step 4: the condition completes, the study file holds
    the worker_restarted event and every event written before the kill, unchanged."""
    import json

    from waiting import app_running, free_port, new_study, policy_cache, tiny_prepare, wait_for

    from app.server import ServeConfig

    db = tmp_path / "study.db"
    raw = {
        "study": {"name": "restart", "ordering": "latin"},
        "defaults": {"fleet_steps": 12, "robots": 2},
        "practice": {
            "concentration": False,
            "operator_demo": False,
            "robot_gated_episode": False,
            "human_gated_exploration": False,
            "robots": 2,
        },
        "tlx": {"mode": "paper"},
        "conditions": [{"name": "HG-DAgger", "algorithm": "hgdagger"}],
    }
    new_study(db, raw, "P1")
    cfg = ServeConfig(
        host="127.0.0.1",
        study=db,
        participant="P1",
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=0.0,
        robots=2,
        prepare=tiny_prepare(),
    )
    acked: list[tuple] = []
    at_kill: dict = {}

    def setup(app):
        original = app._on_fleet_event

        def hook(ev):  # the fleet thread, right after the event's write returned
            acked.append((ev.type, ev.robot, ev.fleet_step, ev.t_mono))
            if ev.type == "robot_action" and ev.robot == 1 and ev.fleet_step == 4 and not at_kill:
                at_kill["rows"] = _rows(db)
                at_kill["pid"] = app.robots[1].pid
                at_kill["poses"] = app.robots[1].poses
                os.kill(at_kill["pid"], signal.SIGKILL)
            original(ev)

        app._on_fleet_event = hook

    with app_running(cfg, setup) as app:
        wait_for(lambda: app.study.steps("P1")[0].status != "active", 180, "the condition to end")
        step = app.study.steps("P1")[0]
        assert step.status == "completed", (step.status, step.reason)
        assert at_kill, "the kill did not happen"
        w = app.robots[1]
        assert w.alive and w.pid != at_kill["pid"] and w.restarts == 1
        assert (
            w.poses is at_kill["poses"] and app.ui_loop.poses[1].robot is w
        )  # the viewer reads the same buffer
        rows = _rows(db)
        run = step.run_id
        in_run = [r for r in rows if r[1] == run]
        (restart,) = [r for r in in_run if r[2] == "worker_restarted"]
        data = json.loads(restart[7])
        assert restart[3] == 1 and restart[4] >= 4 and data["exit_code"] == -signal.SIGKILL
        assert "SIGKILL" in data["cause"] and data["seconds"] > 0 and data["pid"] == w.pid
        # every event written before the kill is in the file, unchanged
        after = {r[0]: r for r in rows}
        assert all(after.get(r[0]) == r for r in at_kill["rows"])
        # and every acknowledged event of the run is in the file, nothing else
        key = {(r[2], r[3], r[4], r[5]) for r in in_run}
        start = min(k[3] for k in key)
        assert key == {k for k in acked if k[3] >= start}
        # both robots took an action in every fleet step, once each; the condition ran to its end
        for robot in (0, 1):
            steps = [r[4] for r in in_run if r[2] == "robot_action" and r[3] == robot]
            assert steps == list(range(1, 13)), (robot, steps)
        (end,) = [r for r in in_run if r[2] == "condition_end"]
        assert json.loads(end[7])["reason"] == "done"
        assert not [r for r in in_run if r[2] == "error"]
        print(
            f"worker SIGKILL in the app: replaced in {data['seconds']:.1f} s at fleet step {restart[4]}, "
            f"{len(at_kill['rows'])} earlier events unchanged, {len(in_run)} events in the run, 0 lost"
        )
