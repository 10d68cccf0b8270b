"""The FIFO help queue: robots that asked for help wait here until the human serves them."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass


@dataclass
class QueueEntry:
    robot: int
    requested_at: float  # monotonic seconds
    requested_step: int  # fleet time step
    reason: str


class HelpQueue:
    """First in, first out; a robot is in the queue at most once.

    The queue holds only *waiting* robots. The robot being served has left the queue (it is
    the fleet's ``serving`` robot), so ``position`` 1 is the next one up.
    """

    def __init__(self) -> None:
        self._entries: OrderedDict[int, QueueEntry] = OrderedDict()

    def push(self, entry: QueueEntry) -> int:
        if entry.robot in self._entries:
            raise ValueError(f"robot {entry.robot} is already in the help queue")
        self._entries[entry.robot] = entry
        return len(self._entries)

    def pop(self) -> QueueEntry:
        if not self._entries:
            raise IndexError("the help queue is empty")
        _, entry = self._entries.popitem(last=False)
        return entry

    def remove(self, robot: int) -> QueueEntry | None:
        return self._entries.pop(robot, None)

    def position(self, robot: int) -> int | None:
        """1-based place in the queue, or None if the robot is not waiting."""
        for i, r in enumerate(self._entries, start=1):
            if r == robot:
                return i
        return None

    def robots(self) -> list[int]:
        return list(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, robot: object) -> bool:
        return robot in self._entries
