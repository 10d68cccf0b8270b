"""One simulator per worker process, so three robots use both cores.

The main process keeps the fleet logic, the policy and the UI; each :class:`ProcessRobot`
owns a child process running one task. Commands go over a pipe; after every control step the
child writes the robot's body poses into shared memory (:class:`PoseBuffer`), so the viewer can
stream intermediate poses while an env step (1 command + 10 settle control steps) is running.

Autonomous steps can be *paced*: the child sleeps so each control step takes at least
``control_period`` seconds (1/20 s at real time), which makes motion in the browser smooth and
real-time. Human steps run unpaced so a key press executes at once.

A worker that dies (SIGKILL, a crash) or fails a command can be replaced in place:
:meth:`ProcessRobot.restart` starts a new child on the same shared-memory pose buffer (the
viewer keeps reading the same object) and puts it back in the robot's last committed state
(the state after its last finished command, which every reply carries). The realtime driver
decides when (``thrifty_core.fleet.realtime``).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np

from thrifty_core.errors import ThriftyError


class PoseBuffer:
    """Body poses (xpos, xquat) in shared memory, with a sequence counter (seqlock).

    Layout (float64): ``[seq, control_steps, xpos (nbody*3), xquat (nbody*4)]``. The writer
    makes ``seq`` odd while writing and even when done; readers retry on a torn read.
    """

    HEADER = 2

    def __init__(self, nbody: int, name: str | None = None, create: bool = False) -> None:
        self.nbody = nbody
        size = (self.HEADER + nbody * 7) * 8
        self._close_lock = threading.Lock()
        self._mmap: Any = None
        self.shm: shared_memory.SharedMemory | None = None
        buf: memoryview
        if create:
            self.shm = shared_memory.SharedMemory(create=True, size=size)
            if self.shm.buf is None:  # pragma: no cover - only after close()
                raise RuntimeError("a new shared memory segment has no buffer")
            buf = self.shm.buf
            name = self.shm.name
        else:
            if name is None:
                raise ValueError("attaching to a pose buffer needs its name")
            # Attach without SharedMemory: on Python < 3.13 attaching registers the segment with
            # the (shared) resource tracker, which then unlinks or double-frees the owner's one.
            import mmap

            with open(f"/dev/shm/{name.lstrip('/')}", "r+b") as fh:
                self._mmap = mmap.mmap(fh.fileno(), size)
            buf = memoryview(self._mmap)
        self._name: str = name
        # None once closed (the view is dropped before the mapping)
        self.arr: Any = np.ndarray((self.HEADER + nbody * 7,), dtype=np.float64, buffer=buf)
        if create:
            self.arr[:] = 0.0
            self.arr[self.HEADER + nbody * 3 :: 4] = 1.0  # identity quaternions (w first)

    @property
    def name(self) -> str:
        return self._name

    def resize(self, nbody: int) -> None:
        """View only the first ``nbody`` bodies (the owner allocates before it knows)."""
        self.nbody = nbody
        buf = self.shm.buf if self.shm is not None else memoryview(self._mmap)
        self.arr = np.ndarray((self.HEADER + nbody * 7,), dtype=np.float64, buffer=buf)

    def write(self, xpos: np.ndarray, xquat: np.ndarray, control_steps: int) -> None:
        a = self.arr
        a[0] += 1.0
        a[1] = control_steps
        n = self.nbody
        a[self.HEADER : self.HEADER + n * 3] = xpos.reshape(-1)
        a[self.HEADER + n * 3 :] = xquat.reshape(-1)
        a[0] += 1.0

    def read(self, retries: int = 5) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Return (xpos (nbody,3), xquat (nbody,4) wxyz, sequence, control_steps)."""
        n = self.nbody
        for _ in range(retries):
            s1 = self.arr[0]
            snap = self.arr.copy()
            if s1 == self.arr[0] and int(s1) % 2 == 0:
                break
        xpos = snap[self.HEADER : self.HEADER + n * 3].reshape(n, 3)
        xquat = snap[self.HEADER + n * 3 :].reshape(n, 4)
        return xpos, xquat, int(snap[0]) // 2, int(snap[1])

    def close(self, unlink: bool = False) -> None:
        """Idempotent, also from two threads at once (an app stopping while its simulators start)."""
        with self._close_lock:
            self._close(unlink)

    def _close(self, unlink: bool) -> None:
        self.arr = None  # drop the buffer view before closing the mapping
        if self.shm is not None and unlink:  # first: a view still in use must not keep the name
            try:
                self.shm.unlink()
            except FileNotFoundError:  # already unlinked (a second close)
                pass
        try:
            if self.shm is not None:
                self.shm.close()
            elif self._mmap is not None:
                self._mmap.close()
        except BufferError:  # pragma: no cover - a view still in use: the mapping goes with it
            pass


# ------------------------------------------------------------------ the wire
# Requests (main process -> worker) and replies (worker -> main process): one frozen dataclass
# each, pickled over the pipe. A worker answers every request but Close with one reply.
@dataclass(frozen=True)
class ResetRequest:
    seed: int | None


@dataclass(frozen=True)
class StepRequest:
    action: np.ndarray
    period: float = 0.0  # seconds per control step (0: unpaced)


@dataclass(frozen=True)
class GetStateRequest:
    pass


@dataclass(frozen=True)
class SetStateRequest:
    state: np.ndarray
    t: int


@dataclass(frozen=True)
class RestoreRequest:
    """A replacement worker: one reset, then the robot's last committed state."""

    state: np.ndarray
    t: int


@dataclass(frozen=True)
class CloseRequest:
    pass


Request = ResetRequest | StepRequest | GetStateRequest | SetStateRequest | RestoreRequest | CloseRequest

Committed = tuple[np.ndarray, int]  # (sim state, episode step t) after a finished command


@dataclass(frozen=True)
class Ready:
    spec: Any  # the task's TaskSpec
    nbody: int
    pid: int
    model: Any = None  # the MjModel, when asked for (the viewer's robot)


@dataclass(frozen=True)
class ResetDone:
    obs: np.ndarray
    committed: Committed


@dataclass(frozen=True)
class StepDone:
    obs: np.ndarray
    success: bool
    done: bool
    info: dict[str, Any]
    state: np.ndarray  # before the step (recorded with it)
    committed: Committed  # after it (a respawned worker is put back there)


@dataclass(frozen=True)
class StateReply:
    state: np.ndarray
    t: int


@dataclass(frozen=True)
class SetStateDone:
    obs: np.ndarray


@dataclass(frozen=True)
class WorkerFailed:
    message: str
    traceback: str = ""


Reply = Ready | ResetDone | StepDone | StateReply | SetStateDone | WorkerFailed


def _worker_main(
    conn, task_name: str, options: dict[str, Any], shm_name: str | None, send_model: bool
) -> None:
    """Child process: build the task, then serve commands until 'close' or EOF."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        from thrifty_core.tasks import make_task

        # a robosuite task: step_substeps (each control step) is not part of the Task protocol
        task: Any = make_task(task_name, **options)
        nbody = int(task.model.nbody)
        conn.send(Ready(task.spec, nbody, os.getpid(), task.model if send_model else None))
    except BaseException as exc:  # noqa: BLE001 - a worker reports every failure to its parent, then exits
        conn.send(WorkerFailed(f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        return
    poses = PoseBuffer(nbody, name=shm_name) if shm_name else None  # prefix of the owner's
    data = task.data

    def publish() -> None:
        if poses is not None:
            poses.write(data.xpos, data.xquat, getattr(task, "control_steps", 0))

    publish()
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                break
            try:
                if isinstance(msg, CloseRequest):
                    break
                if isinstance(msg, ResetRequest):
                    obs = task.reset(seed=msg.seed)
                    publish()
                    conn.send(ResetDone(obs, (task.get_state(), task.t)))
                elif isinstance(msg, StepRequest):
                    action, period = msg.action, msg.period
                    t_recv = time.monotonic()
                    state = task.get_state()
                    gen = task.step_substeps(action)
                    t_first = None
                    t0 = time.monotonic()
                    done_steps = 0  # control steps computed so far
                    n_control = 1 + task.spec.settle_steps
                    while True:
                        if period > 0 and 0 < done_steps < n_control:
                            # control step k starts at t0 + k * period (real time); no wait
                            # after the last one: the driver paces the next env step
                            delay = t0 + done_steps * period - time.monotonic()
                            if delay > 0:
                                time.sleep(delay)
                        try:
                            next(gen)
                        except StopIteration as stop:
                            obs, success, done, info = stop.value
                            break
                        done_steps += 1
                        publish()
                        if t_first is None:
                            t_first = time.monotonic()
                    publish()
                    info = dict(info)
                    info["t_recv"] = t_recv
                    info["t_first_control"] = t_first if t_first is not None else time.monotonic()
                    info["t_done"] = time.monotonic()
                    # the state before the step (recorded with it) and after it (the robot's
                    # committed state: a respawned worker is put back there)
                    conn.send(
                        StepDone(obs, bool(success), bool(done), info, state, (task.get_state(), task.t))
                    )
                elif isinstance(msg, GetStateRequest):
                    conn.send(StateReply(task.get_state(), task.t))
                elif isinstance(msg, SetStateRequest):
                    obs = task.set_state(msg.state, t=msg.t)
                    publish()
                    conn.send(SetStateDone(obs))
                elif isinstance(msg, RestoreRequest):
                    # a replacement worker: a fresh env needs one reset before its state fits
                    # (robosuite sizes the gripper's command there); the viewer sees only the end
                    task.reset(seed=None)
                    obs = task.set_state(msg.state, t=msg.t)
                    publish()
                    conn.send(SetStateDone(obs))
                else:
                    conn.send(WorkerFailed(f"unknown worker command {type(msg).__name__}"))
            except BaseException as exc:  # noqa: BLE001 - every command failure goes back to the parent
                conn.send(WorkerFailed(f"{type(exc).__name__}: {exc}", traceback.format_exc()))
    finally:
        if poses is not None:
            poses.close()
        task.close()


class WorkerError(ThriftyError):
    """A simulator worker failed or died."""


def describe_exit(exitcode: int | None) -> str:
    """``killed by SIGKILL`` / ``exit code 1`` / ``still running`` for a child's exit code."""
    if exitcode is None:
        return "still running"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


class ProcessRobot:
    """Handle in the main process for one task running in a child process."""

    def __init__(
        self,
        task_name: str,
        options: dict[str, Any] | None = None,
        *,
        send_model: bool = False,
        start_timeout: float = 120.0,
        ctx: Any = None,
    ) -> None:
        self._ctx = ctx or mp.get_context("spawn")
        self._task_name = task_name
        self._options = dict(options or {})
        self._start_timeout = start_timeout
        # nbody is not known before the task exists: allocate generously, the child uses a prefix
        self._max_bodies = 256
        self.poses = PoseBuffer(self._max_bodies, create=True)
        self.spec: Any = None  # the task's TaskSpec, once the worker is ready
        self.nbody = 0
        self.model: Any = None
        self.pid: int | None = None
        self.committed: tuple[np.ndarray, int] | None = None  # (state, t) after the last finished command
        self.restarts = 0
        self.restored_obs: np.ndarray | None = None  # the observation after the last restart
        # close() may come from two threads at once (an app stopping while its simulators start
        # closes them, and the start's own failure path closes them too): one closes, the other
        # returns; unguarded, the second closed an already closed pipe handle (EBADF)
        self._close_lock = threading.Lock()
        self._closed = False
        self._spawn(send_model)

    def _spawn(self, send_model: bool) -> None:
        self._conn: Any  # multiprocessing Connection (its type is private to multiprocessing)
        self._conn, child = self._ctx.Pipe(duplex=True)
        self._proc = self._ctx.Process(
            target=_worker_main,
            args=(child, self._task_name, self._options, self.poses.name, send_model),
            daemon=True,
            name=f"thrifty-sim-{self._task_name}",
        )
        self._proc.start()
        child.close()
        self._pending = False
        self._sent: Request | None = None
        self._started = (self._start_timeout, time.monotonic())

    # ---------------------------------------------------------------- start-up
    def wait_ready(self, *, keep_poses: bool = False) -> ProcessRobot:
        timeout, t0 = self._started
        left = max(0.1, timeout - (time.monotonic() - t0))
        try:
            if not self._conn.poll(left):
                raise WorkerError(f"simulator worker did not start within {timeout:.0f} s")
            msg = self._recv()
            if isinstance(msg, WorkerFailed):
                raise WorkerError(f"simulator worker failed to start: {msg.message}")
            if not isinstance(msg, Ready):
                raise WorkerError(f"simulator worker sent {type(msg).__name__} before it was ready")
        except WorkerError:
            if keep_poses:  # a replacement: the viewer keeps the (last) poses
                self._stop_child()
            else:
                self.close()
            raise
        self.pid = msg.pid
        self.spec = msg.spec if self.spec is None else self.spec
        self.model = msg.model if msg.model is not None else self.model
        self.nbody = msg.nbody
        self.poses.resize(msg.nbody)  # the child writes a prefix of the generous buffer
        return self

    # ---------------------------------------------------------------- replacement
    @property
    def exit_code(self) -> int | None:
        """The child's exit code (negative: the signal that ended it); None while it runs."""
        return self._proc.exitcode

    @property
    def exit_cause(self) -> str:
        """How the child ended (``killed by SIGKILL``, ``exit code 1``) or ``still running``."""
        return describe_exit(self._proc.exitcode)

    def restart(self) -> float:
        """Replace the child with a new one in the last committed state; return the seconds.

        The old child is stopped if it still runs (it failed a command). The new one writes
        into the same shared-memory pose buffer, so readers of :attr:`poses` see no change.
        Raises :class:`WorkerError` if the new worker cannot start or take the state.
        """
        t0 = time.monotonic()
        self._stop_child()
        arr = self.poses.arr
        if arr is not None and int(arr[0]) % 2:  # killed mid-write: make the seqlock even again
            arr[0] += 1.0
        self._spawn(send_model=False)
        self.wait_ready(keep_poses=True)
        if self.committed is not None:
            state, t = self.committed
            try:
                reply = self.call(RestoreRequest(state, t), timeout=self._start_timeout)
            except WorkerError:
                self._stop_child()
                raise
            if not isinstance(reply, SetStateDone):
                self._stop_child()
                raise WorkerError(f"the new simulator worker did not take the state: {type(reply).__name__}")
            self.restored_obs = reply.obs
        self.restarts += 1
        return time.monotonic() - t0

    def _stop_child(self) -> None:
        if self._proc.is_alive():
            self._proc.kill()
        self._proc.join(timeout=5)
        try:
            self._conn.close()
        except OSError:  # pragma: no cover
            pass
        self._pending = False

    # ---------------------------------------------------------------- commands
    @property
    def busy(self) -> bool:
        return self._pending

    @property
    def connection(self):
        return self._conn

    def send(self, msg: Request) -> None:
        if self._pending:
            raise WorkerError("worker is busy: one command at a time")
        try:
            self._conn.send(msg)
        except (BrokenPipeError, OSError):
            self._proc.join(timeout=2)
            raise WorkerError(f"simulator worker is gone ({self.exit_cause})") from None
        self._sent = msg
        self._pending = True

    def poll(self) -> Reply | None:
        """The finished command's reply, or None if it is still running."""
        if not self._pending:
            return None
        if not self._conn.poll():
            return None
        return self._recv()

    def wait(self, timeout: float | None = None) -> Reply:
        if not self._conn.poll(timeout):
            raise WorkerError("simulator worker did not answer in time")
        return self._recv()

    def call(self, msg: Request, timeout: float | None = 60.0) -> Reply:
        self.send(msg)
        return self.wait(timeout)

    def _recv(self) -> Reply:
        try:
            msg = self._conn.recv()
        except (EOFError, OSError):
            self._pending = False
            self._proc.join(timeout=2)  # reap it, so its exit code is known
            raise WorkerError(f"simulator worker died ({self.exit_cause})") from None
        self._pending = False
        if isinstance(msg, WorkerFailed) and self.spec is not None:
            raise WorkerError(f"simulator worker error: {msg.message}")
        if isinstance(msg, (StepDone, ResetDone)):
            self.committed = msg.committed
        elif isinstance(msg, StateReply):
            self.committed = (msg.state, msg.t)
        elif isinstance(msg, SetStateDone) and isinstance(self._sent, (SetStateRequest, RestoreRequest)):
            self.committed = (np.asarray(self._sent.state, dtype=np.float64), int(self._sent.t))
        return msg

    @property
    def sentinel(self) -> int:
        """Ready (for ``multiprocessing.connection.wait``) once the child has exited."""
        return self._proc.sentinel

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def close(self) -> None:
        """Stop the child and free its pose buffer; idempotent, also from two threads at once."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            self._close()

    def _close(self) -> None:
        try:
            # a worker still starting reads no request before it is ready: ended at once (the
            # server stopping during its start-up), not after waiting 3 s for an answer
            if self._proc.is_alive() and self.spec is not None:
                try:
                    if not self._pending:
                        self._conn.send(CloseRequest())
                except (BrokenPipeError, OSError):
                    pass
                self._proc.join(timeout=3)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout=3)
        finally:
            self._conn.close()
            self.poses.close(unlink=True)


def start_robots(
    task_name: str,
    n: int,
    options: dict[str, Any] | None = None,
    *,
    wave: int | None = None,
    on_start: Callable[[ProcessRobot], None] | None = None,
) -> list[ProcessRobot]:
    """Start ``n`` workers; robot 0 also sends its MjModel (for the viewer). ``wave``: how many
    start at once, each wave ready before the next (None: all in parallel); on many robots and
    few busy cores, waves keep each worker's start timeout from being spent waiting for the CPU
    behind the others. ``on_start(robot)`` is told of each worker as soon as its process exists
    (an owner on another thread can then close it; raising from it stops the start). Any failure
    closes every worker started."""
    size = n if wave is None else max(1, int(wave))
    robots: list[ProcessRobot] = []
    try:
        for first in range(0, n, max(1, size)):
            batch = []
            for i in range(first, min(n, first + size)):
                r = ProcessRobot(task_name, options, send_model=(i == 0))
                robots.append(r)
                batch.append(r)
                if on_start is not None:
                    on_start(r)
            for r in batch:
                r.wait_ready()
    except BaseException:
        for r in robots:
            r.close()
        raise
    return robots
