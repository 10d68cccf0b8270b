"""The live driver: a fleet thread that runs worker processes in (scaled) real time.

One thread owns the :class:`~thrifty_core.fleet.core.Fleet`. Other threads (the UI, the key
bridge, a simulated participant) never touch it directly: they post requests with
:meth:`RealtimeDriver.submit` and the thread applies them between worker replies, so the fleet
needs no lock of its own. The thread blocks in ``multiprocessing.connection.wait`` on the
workers' pipes and a wake-up pipe, so a key press is handled within microseconds of arriving and
its step starts at once, while robots that are not waiting for a human never wait for the UI.

Time: a fleet time step starts when every autonomous robot has finished its previous env step
and at least ``env_step_seconds / speed`` has passed since the previous one started (speed 0 =
as fast as the simulators go). Autonomous steps are paced in the workers at
``1 / (control_freq * speed)`` per control step; human steps run unpaced.

Clock: the driver keeps time on an injected clock (:mod:`thrifty_core.fleet.clock`), the
machine's by default. On a :class:`~thrifty_core.fleet.clock.VirtualClock` nothing sleeps: the
workers run unpaced, the thread waits on the clock (not on a timeout) whenever no command is
running, and each fleet step starts exactly ``step_s / speed`` virtual seconds after the
previous one; a worker's compute time counts as zero.

Workers that die: when a worker's process ends (SIGKILL, a crash) or it fails a command, the
thread replaces it (:meth:`ProcessRobot.restart`: a new process on the same pose buffer, put
back in the robot's last committed state), emits ``worker_restarted`` and sends the command
that was running again, so the robot resumes and the condition goes on; the fleet never sees
the failure. The other robots' replies wait for the few seconds a new simulator takes to start.
A robot whose worker fails twice with no finished command in between, or whose new worker
cannot start, stops the condition as before (``on_error``).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Pipe, wait
from typing import Any

import numpy as np

from thrifty_core import events
from thrifty_core.control import Control
from thrifty_core.fleet.clock import RealClock, VirtualClock
from thrifty_core.fleet.core import Command, Fleet, Reset, Step
from thrifty_core.fleet.workers import (
    ProcessRobot,
    ResetDone,
    ResetRequest,
    StepDone,
    StepRequest,
    WorkerError,
)

log = logging.getLogger(__name__)


@dataclass
class StepTiming:
    """Per human step: when the driver got the request and when its command ran."""

    robot: int
    t_submit: float
    t_first_control: float
    t_done: float


@dataclass
class DriverStats:
    ticks: int = 0
    control_steps: int = 0
    human_latency: list[StepTiming] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    restarts: list[dict[str, Any]] = field(default_factory=list)  # the worker_restarted data


class RealtimeDriver:
    """Runs a :class:`Fleet` on :class:`ProcessRobot` workers in a background thread."""

    def __init__(
        self,
        fleet: Fleet,
        robots: list[ProcessRobot],
        *,
        speed: float = 1.0,
        on_error: Callable[[str], None] | None = None,
        keep_latency: int = 10_000,
        step_s: float | None = None,
        clock: RealClock | VirtualClock | None = None,
    ) -> None:
        if len(robots) != len(fleet.robots):
            raise ValueError("one worker per fleet robot")
        if speed < 0:
            raise ValueError("speed must be >= 0 (0 = as fast as possible)")
        self.clock = clock if clock is not None else RealClock()
        if self.clock.virtual and speed <= 0:
            raise ValueError("a virtual clock needs speed > 0 (a fleet step must take some time)")
        self.fleet = fleet
        self.robots = robots
        self.speed = float(speed)
        spec = robots[0].spec
        self.env_step_seconds = spec.env_step_seconds if spec else 0.55
        # the pace: one fleet step lasts step_s at speed 1 (default: the env step, real time);
        # autonomous motion is slowed (or sped up) to fill it
        self.step_s = float(step_s) if step_s else self.env_step_seconds
        if not (self.step_s > 0 and self.step_s < float("inf")):
            raise ValueError(f"step_s must be a positive number of seconds, got {step_s!r}")
        stretch = self.step_s / self.env_step_seconds
        paced = speed > 0 and not self.clock.virtual
        self.control_period = (stretch / (spec.control_freq * speed)) if paced and spec is not None else 0.0
        self.tick_period = self.step_s / speed if speed > 0 else 0.0
        self._thread_ident: int | None = None
        self._inbox: queue.Queue = queue.Queue()
        self._wake_r, self._wake_w = Pipe(duplex=False)
        self._inflight: dict[int, tuple[Command, np.ndarray | None, float]] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self.stats = DriverStats()
        self._keep_latency = keep_latency
        self.on_error = on_error
        self._last_tick_at = -1e18
        self._idle_tick = False
        # robot -> (cause, the command to send again or None): failed workers to replace
        self._failed: dict[int, tuple[WorkerError, tuple[Command, np.ndarray | None, float] | None]] = {}
        self._streak: dict[int, int] = {}  # failures since the robot's last finished command
        self.lock = threading.RLock()  # held while the fleet changes (readers may take it)

    # ------------------------------------------------------------------ control
    def start(self) -> RealtimeDriver:
        self._thread = threading.Thread(target=self._run, name="fleet-driver", daemon=True)
        self._thread.start()
        return self

    def submit(self, fn: Callable[[Fleet], list[Command] | tuple | None]) -> None:
        """Run ``fn(fleet)`` on the fleet thread; it may return commands to execute."""
        self._inbox.put((fn, self.clock.monotonic()))
        self._wake_clock()
        try:
            self._wake_w.send_bytes(b"!")
        except OSError:  # pragma: no cover - driver already closed
            pass

    def _wake_clock(self) -> None:
        if isinstance(self.clock, VirtualClock) and self._thread_ident is not None:
            self.clock.wake(self._thread_ident)

    def key(self, robot: int, key: str, on_result: Callable[[str], None] | None = None) -> None:
        """Convenience: a teleop key for ``robot`` (result string passed to ``on_result``)."""

        def apply(fleet: Fleet):
            cmds, outcome = fleet.human_key(robot, key)
            if on_result is not None:
                on_result(outcome)
            return cmds

        self.submit(apply)

    def stop(self, reason: str = "aborted", timeout: float = 10.0) -> None:
        """End the condition (if still running) and stop the thread."""
        self.submit(lambda fleet: fleet.finish(reason))
        self._stop.set()
        self._wake_clock()
        try:
            self._wake_w.send_bytes(b"!")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the condition has finished; True if it did."""
        return self._done.wait(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def last_tick_at(self) -> float:
        """The clock's ``monotonic()`` when the latest fleet time step started (pace measurements)."""
        return self._last_tick_at

    # ------------------------------------------------------------------ loop
    def _run(self) -> None:
        self._thread_ident = threading.get_ident()
        self.clock.attach()
        try:
            with self.lock:
                self._dispatch(self.fleet.start())
            if self._failed:
                self._recover()
            while not (self.fleet.finished and not self._inflight):
                timeout = self._time_to_tick()
                conns = [r.connection for i, r in enumerate(self.robots) if i in self._inflight]
                sentinels = [r.sentinel for r in self.robots]  # a worker that exits wakes us
                if self.clock.virtual and not conns:
                    # nothing computes: wait on the virtual clock (a submit wakes it)
                    if self._inbox.empty() and timeout is not None:
                        self.clock.sleep(timeout)
                    ready = wait(sentinels + [self._wake_r], timeout=0)
                else:
                    ready = wait(conns + sentinels + [self._wake_r], timeout=timeout)
                if self._wake_r in ready:
                    while self._wake_r.poll():
                        self._wake_r.recv_bytes()
                with self.fleet.emit.deferred(), self.lock:
                    # commands go out first; their events are committed after the lock is released
                    self._find_dead()
                    self._drain_inbox()
                    self._collect()
                    if not self._stop.is_set() and self.fleet.ready_for_tick() and self._time_to_tick() == 0:
                        self._last_tick_at = self.clock.monotonic()
                        self.stats.ticks += 1
                        cmds = self.fleet.tick()
                        # a fleet step in which no robot computes (all waiting or held) lasts one
                        # env step of real time even unpaced, so a person can act in it
                        self._idle_tick = not any(isinstance(c, Step) for c in cmds)
                        self._dispatch(cmds)
                if self._failed:
                    self._recover()
        except BaseException as exc:  # a worker died or the fleet raised: stop cleanly, tell the UI
            msg = f"{type(exc).__name__}: {exc}"
            log.exception("fleet driver stopped")
            self.stats.errors.append(msg)
            try:
                with self.lock:
                    self.fleet.emit(events.Error(message=msg))
                    self.fleet.finish("error")
            except BaseException:  # pragma: no cover - the sink itself may be what failed
                log.exception("could not record the driver error")
            if self.on_error is not None:
                self.on_error(msg)
        finally:
            self.clock.detach()
            self._done.set()

    def _time_to_tick(self) -> float | None:
        """Seconds until the next fleet step may start; None = only a worker reply can help."""
        if self.fleet.finished or self._stop.is_set():
            return None if self._inflight else 0.0
        if not self.fleet.ready_for_tick():
            return None if self._inflight else 0.05
        period = self.tick_period if self.tick_period > 0 or not self._idle_tick else self.env_step_seconds
        return max(0.0, self._last_tick_at + period - self.clock.monotonic())

    def _drain_inbox(self) -> None:
        while True:
            try:
                fn, t_submit = self._inbox.get_nowait()
            except queue.Empty:
                return
            out = fn(self.fleet)
            cmds = out[0] if isinstance(out, tuple) else out
            if cmds:
                self._dispatch(list(cmds), t_submit=t_submit)

    # ------------------------------------------------------------------ failed workers
    def _fail(self, robot: int, exc: WorkerError, entry: tuple | None) -> None:
        old = self._failed.get(robot)
        if old is not None and entry is None:
            entry = old[1]
        self._failed[robot] = (exc, entry)

    def _find_dead(self) -> None:
        """Workers that died while no command was running (a command's reply reports its own)."""
        for i, r in enumerate(self.robots):
            if i not in self._inflight and i not in self._failed and not r.alive:
                self._fail(i, WorkerError(f"simulator worker died ({r.exit_cause})"), None)

    def _recover(self) -> None:
        """Replace each failed worker (outside the lock: the UI keeps reading) and resume it."""
        while self._failed:
            i, (exc, entry) = next(iter(self._failed.items()))
            robot = self.robots[i]
            exit_code = robot.exit_code
            if self._streak.get(i, 0) >= 1:
                raise WorkerError(f"the simulator of robot {i + 1} failed twice in a row ({exc})")
            self._streak[i] = self._streak.get(i, 0) + 1
            log.warning("robot %d: %s; starting a new simulator worker", i + 1, exc)
            try:
                seconds = robot.restart()
            except WorkerError as again:
                raise WorkerError(
                    f"the simulator of robot {i + 1} failed ({exc}) and could not be restarted: {again}"
                ) from None
            del self._failed[i]
            with self.fleet.emit.deferred(), self.lock:
                committed_t = robot.committed[1] if robot.committed is not None else None
                restarted = events.WorkerRestarted(
                    robot=i,
                    fleet_step=self.fleet.fleet_step,
                    cause=str(exc),
                    exit_code=exit_code,
                    seconds=round(seconds, 3),
                    pid=robot.pid,
                    restarts=robot.restarts,
                    t=committed_t,
                    resumed=None if entry is None else type(entry[0]).__name__.lower(),
                )
                self.stats.restarts.append(dict(restarted.data, robot=i, fleet_step=self.fleet.fleet_step))
                self.fleet.emit(restarted)
                if entry is not None:  # the command that was running: run it again
                    cmd, obs_before, t_submit = entry
                    self._send(cmd, obs_before, t_submit)

    # ------------------------------------------------------------------ replies
    def _collect(self) -> None:
        for i in list(self._inflight):
            try:
                reply = self.robots[i].poll()
            except WorkerError as exc:  # it died or failed the command: replaced after this pass
                self._fail(i, exc, self._inflight.pop(i))
                continue
            if reply is None:
                continue
            cmd, obs_before, t_submit = self._inflight.pop(i)
            if isinstance(reply, (ResetDone, StepDone)):
                self._streak.pop(i, None)
            if isinstance(reply, ResetDone) and isinstance(cmd, Reset):
                self._dispatch(self.fleet.reset_done(cmd, reply.obs))
            elif isinstance(reply, StepDone) and isinstance(cmd, Step):
                assert obs_before is not None  # a Step is always sent with the observation it acts on
                obs, success, done, info, state = (
                    reply.obs,
                    reply.success,
                    reply.done,
                    reply.info,
                    reply.state,
                )
                self.stats.control_steps += 1 + self.robots[i].spec.settle_steps
                if cmd.mode is Control.HUMAN and not self.clock.virtual:
                    lat = self.stats.human_latency
                    lat.append(StepTiming(i, t_submit, info["t_first_control"], info["t_done"]))
                    if len(lat) > self._keep_latency:
                        del lat[: len(lat) // 2]
                self._dispatch(self.fleet.step_done(cmd, obs_before, state, obs, success, done, info))
            else:
                raise WorkerError(f"unexpected worker reply {type(reply).__name__} to {type(cmd).__name__}")

    def _dispatch(self, cmds: list[Command], t_submit: float | None = None) -> None:
        now = self.clock.monotonic()
        for cmd in cmds:
            if isinstance(cmd, Reset):
                self._send(cmd, None, now)
            elif isinstance(cmd, Step):
                self._send(cmd, self.fleet.robots[cmd.robot].obs, t_submit if t_submit is not None else now)
            else:  # pragma: no cover
                raise TypeError(f"unknown command {cmd!r}")

    def _send(self, cmd: Command, obs_before: np.ndarray | None, t_submit: float) -> None:
        entry = (cmd, obs_before, t_submit)
        if cmd.robot in self._failed:  # its worker is being replaced: the command waits for it
            self._fail(cmd.robot, self._failed[cmd.robot][0], entry)
            return
        robot = self.robots[cmd.robot]
        try:
            if isinstance(cmd, Reset):
                robot.send(ResetRequest(cmd.seed))
            else:
                period = self.control_period if cmd.mode is Control.ROBOT else 0.0
                robot.send(StepRequest(cmd.action, period))
        except WorkerError as exc:
            self._fail(cmd.robot, exc, entry)
            return
        self._inflight[cmd.robot] = entry
