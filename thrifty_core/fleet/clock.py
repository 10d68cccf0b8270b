"""Clocks for the live driver, the session and the simulated participant: real or virtual.

:class:`RealClock` is the machine's clock (``time.monotonic``, ``time.time``, ``time.sleep``).

:class:`VirtualClock` is a discrete-event clock shared by several threads. Threads that keep
time on it *attach* (the fleet driver, the simulated person, the session loop). Virtual time
stands still while any attached thread is running (computing, or blocked on a worker's pipe);
when every attached thread waits on the clock (:meth:`VirtualClock.sleep` /
:meth:`VirtualClock.wait`), time jumps to the earliest deadline and the threads due then wake.
So a fleet step lasts exactly its nominal time, a person's sampled delay lasts exactly what
was drawn, and nothing sleeps in real time: a simulator's compute time counts as zero.
:meth:`VirtualClock.wake` wakes a waiting thread early (a request posted to the driver); the
woken thread counts as running at once, so time cannot move past the request.

Both clocks have the ``monotonic()`` / ``wall()`` interface of :class:`thrifty_core.events.Clock`,
so events are stamped with the same time the driver keeps.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Protocol

_RUNNING = None  # the state of an attached thread that is not waiting on the clock


class DriverClock(Protocol):
    virtual: bool

    def monotonic(self) -> float: ...

    def wall(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class RealClock:
    """The machine's clocks; :meth:`attach` and friends do nothing."""

    virtual = False

    def monotonic(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds))

    def attach(self) -> None:
        pass

    def detach(self) -> None:
        pass


class VirtualClock:
    """Virtual time shared by threads (see the module docstring)."""

    virtual = True

    def __init__(self, start: float = 0.0, wall_offset: float | None = None, poll_s: float = 0.2) -> None:
        self._now = float(start)
        # wall(): the real start time plus virtual seconds (readable dates in the export)
        self._wall0 = time.time() - self._now if wall_offset is None else float(wall_offset)
        self._cv = threading.Condition()
        self._state: dict[int, float | None] = {}  # thread ident -> deadline while waiting, else _RUNNING
        self._woken: set[int] = set()
        self._poll_s = float(poll_s)  # real seconds between re-checks when no thread can advance
        self.stalls = 0  # re-checks after poll_s with time unchanged (a thread ran or waited in real time)

    # ------------------------------------------------------------------ reading
    def monotonic(self) -> float:
        return self._now

    def wall(self) -> float:
        return self._wall0 + self._now

    # ------------------------------------------------------------------ threads
    def attach(self) -> None:
        """The calling thread keeps time on this clock: time waits for it while it runs."""
        with self._cv:
            self._state[threading.get_ident()] = _RUNNING

    def detach(self) -> None:
        with self._cv:
            self._state.pop(threading.get_ident(), None)
            self._woken.discard(threading.get_ident())
            self._advance()
            self._cv.notify_all()

    def attached(self) -> int:
        with self._cv:
            return len(self._state)

    def sleep(self, seconds: float) -> None:
        self.wait(seconds)

    def wait(self, seconds: float | None) -> bool:
        """Wait ``seconds`` of virtual time (None: until woken). True if :meth:`wake` ended it.

        A thread that is not attached is attached for the wait only."""
        me = threading.get_ident()
        with self._cv:
            temporary = me not in self._state
            deadline = math.inf if seconds is None else self._now + max(0.0, float(seconds))
            if me in self._woken:  # woken before it began to wait: return at once
                self._woken.discard(me)
                if temporary:
                    self._state.pop(me, None)
                return True
            self._state[me] = deadline
            woken = False
            try:
                while True:
                    if me in self._woken:
                        woken = True
                        break
                    if self._now >= deadline:
                        break
                    self._advance()
                    if self._now >= deadline:
                        break
                    if not self._cv.wait(self._poll_s):
                        self.stalls += 1
            finally:
                self._woken.discard(me)
                if temporary:
                    self._state.pop(me, None)
                else:
                    self._state[me] = _RUNNING
                self._cv.notify_all()
            return woken

    def wake(self, ident: int) -> None:
        """End the wait of thread ``ident`` now (it counts as running from this moment); a
        thread that is not waiting returns from its next wait at once."""
        with self._cv:
            if ident in self._state:
                self._woken.add(ident)
                self._state[ident] = _RUNNING
                self._cv.notify_all()

    def _advance(self) -> None:
        """Called with the lock held: if every attached thread waits, jump to the earliest
        deadline (threads due then see it on their next check)."""
        if not self._state:
            return
        deadlines = [d for d in self._state.values() if d is not None]
        if len(deadlines) < len(self._state):
            return
        nxt = min(deadlines)
        if math.isfinite(nxt) and nxt > self._now:
            self._now = nxt
            self._cv.notify_all()


def make_clock(kind: str) -> RealClock | VirtualClock:
    """``real`` or ``virtual``; anything else is a ValueError."""
    if kind == "real":
        return RealClock()
    if kind == "virtual":
        return VirtualClock()
    raise ValueError(f"clock must be 'real' or 'virtual', got {kind!r}")
