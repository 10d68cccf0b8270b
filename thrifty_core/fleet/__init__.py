"""The fleet: N robots, a gating controller, M operators (an allocator; FIFO by default), a help
queue, and drivers that run them."""

from thrifty_core.fleet.core import (
    Command,
    Controller,
    Fleet,
    Label,
    Mode,
    Reset,
    RobotDecision,
    RobotState,
    Step,
)
from thrifty_core.fleet.driver import LocalBackend, Responder, run_headless
from thrifty_core.fleet.queue import HelpQueue, QueueEntry

__all__ = [
    "Command",
    "Controller",
    "Fleet",
    "HelpQueue",
    "Label",
    "LocalBackend",
    "Mode",
    "QueueEntry",
    "Reset",
    "Responder",
    "RobotDecision",
    "RobotState",
    "Step",
    "run_headless",
]
