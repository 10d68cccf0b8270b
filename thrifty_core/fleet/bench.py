"""The headless fleet benchmark (``thrifty-study fleet-bench``): N robots in simulator worker
processes, M simulated operators, one run per allocation policy, Fleet-DAgger's metrics.

Each policy's run is the real :class:`~thrifty_core.fleet.core.Fleet` with that allocation
(FIFO, ``fleet-thrifty``, ``cur``, ``random``), the task's constraints (a violation waits for
an operator, then a hard reset of ``hard_reset_steps``), a minimum intervention time
``min_intervention_steps`` for the preemptive policies, and the same reset seeds for every
policy. The robots run in :class:`~thrifty_core.fleet.workers.ProcessRobot` workers, unpaced:
each fleet step sends every robot's command at once and waits for all replies
(:class:`ProcessBackend`), so a run is reproducible.

The operators are the task's scripted supervisor. An operator who gets a robot waits
``reaction_steps`` fleet steps (the reaction time, ``ceil(reaction_s / step_s)``) and then
gives one action per fleet step until the robot is released (the gate cedes, the episode ends,
or a preemptive policy moves the operator). Per fleet step a :class:`FleetStepRecord` is taken
and :func:`~thrifty_core.fleet.fleet_metrics.summarize` gives the metrics (docs/notes/fleet_scale.md).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from typing import Any

import numpy as np

from thrifty_core import events as ev
from thrifty_core.errors import ThriftyError
from thrifty_core.events import Emitter, Event, ListSink, SystemClock
from thrifty_core.fleet.allocation import POLICIES, AllocationError, check_fleet_size, make_policy
from thrifty_core.fleet.core import Command, Controller, Fleet, Mode, Reset, Step
from thrifty_core.fleet.fleet_metrics import FleetMetrics, FleetStepRecord, summarize
from thrifty_core.fleet.workers import (
    ProcessRobot,
    ResetDone,
    ResetRequest,
    StepDone,
    StepRequest,
    WorkerError,
)

MAX_ROBOTS = 32  # worker processes on one machine
BENCH_TASKS = ("peg", "stack", "fake")


@dataclass(frozen=True)
class BenchConfig:
    robots: int
    operators: int
    policies: tuple[str, ...] = tuple(POLICIES)
    steps: int = 300
    task: str = "peg"
    seed: int = 0
    reaction_s: float = 1.1
    min_intervention_steps: int = 3
    hard_reset_steps: int = 5
    task_options: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        """One line (AllocationError / ThriftyError) for anything a run would refuse."""
        check_fleet_size(self.robots, self.operators, max_robots=MAX_ROBOTS)
        if not self.policies:
            raise AllocationError(f"--policies: give at least one of {', '.join(POLICIES)}")
        for p in self.policies:
            make_policy(p)
        if len(set(self.policies)) != len(self.policies):
            raise AllocationError(f"--policies: {','.join(self.policies)} names a policy twice")
        if self.task not in BENCH_TASKS:
            raise ThriftyError(f"--task {self.task!r}: choose one of {', '.join(BENCH_TASKS)}")
        if self.steps < 1:
            raise ThriftyError(f"--steps must be >= 1, got {self.steps}")
        if not (self.reaction_s >= 0 and math.isfinite(self.reaction_s)):
            raise ThriftyError(f"--reaction-s must be a number of seconds >= 0, got {self.reaction_s}")
        if self.min_intervention_steps < 0 or self.hard_reset_steps < 0:
            raise ThriftyError("--min-intervention-steps and --hard-reset-steps must be >= 0")


@dataclass
class PolicyResult:
    policy: str
    metrics: FleetMetrics
    records: list[FleetStepRecord]
    events: list[Event]
    seconds: float  # wall time of the fleet steps (workers already running)
    step_s: float  # simulated seconds of one fleet step

    @property
    def steps_per_s(self) -> float:
        return self.metrics.steps / self.seconds if self.seconds > 0 else math.inf

    def row(self) -> dict[str, Any]:
        return {"policy": self.policy, **self.metrics.row()}


class ProcessBackend:
    """Runs the fleet's commands on worker processes, all robots at once, in rounds: every
    robot with a command gets it, every reply is awaited, and the replies are given to the
    fleet in robot order (so the run does not depend on which worker answers first)."""

    def __init__(self, robots: Sequence[ProcessRobot]) -> None:
        self.robots = list(robots)
        self.control_steps = 0

    def execute(self, fleet: Fleet, cmds: Iterable[Command]) -> None:
        work: deque[Command] = deque(cmds)
        while work:
            sent: dict[int, tuple[Command, np.ndarray | None]] = {}
            later: deque[Command] = deque()
            while work:
                cmd = work.popleft()
                if cmd.robot in sent:  # one command per robot and round
                    later.append(cmd)
                    continue
                robot = self.robots[cmd.robot]
                if isinstance(cmd, Reset):
                    robot.send(ResetRequest(cmd.seed))
                    sent[cmd.robot] = (cmd, None)
                else:
                    sent[cmd.robot] = (cmd, fleet.robots[cmd.robot].obs)
                    robot.send(StepRequest(cmd.action, 0.0))
            waiting = {self.robots[i].connection: i for i in sent}
            replies: dict[int, Any] = {}
            while waiting:
                for conn in wait(list(waiting)):
                    i = waiting.pop(conn)
                    replies[i] = self.robots[i].wait(0)
            for i in sorted(replies):
                cmd, obs_before = sent[i]
                reply = replies[i]
                if isinstance(reply, ResetDone) and isinstance(cmd, Reset):
                    later.extend(fleet.reset_done(cmd, reply.obs))
                elif isinstance(reply, StepDone) and isinstance(cmd, Step):
                    assert obs_before is not None  # a Step is always sent with its observation
                    self.control_steps += 1 + self.robots[i].spec.settle_steps
                    later.extend(
                        fleet.step_done(
                            cmd, obs_before, reply.state, reply.obs, reply.success, reply.done, reply.info
                        )
                    )
                else:
                    raise WorkerError(
                        f"unexpected worker reply {type(reply).__name__} to {type(cmd).__name__}"
                    )
            work = later


def start_in_waves(task: str, n: int, options: dict[str, Any], wave: int | None = None) -> list[ProcessRobot]:
    """Start ``n`` workers, ``wave`` at a time (default: one per core), so that each one's start
    timeout is not spent waiting for the CPU behind the others (20 robosuite workers at once
    on 2 busy cores did not start within 120 s)."""
    import os

    from thrifty_core.fleet.workers import start_robots

    return start_robots(task, n, options, wave=max(1, wave or os.cpu_count() or 1))


def reaction_steps(reaction_s: float, step_s: float) -> int:
    """The reaction time in whole fleet steps (rounded up)."""
    return math.ceil(reaction_s / step_s - 1e-9) if reaction_s > 0 else 0


def run_policy(
    config: BenchConfig,
    policy: str,
    robots: Sequence[ProcessRobot],
    controller: Controller,
    make_supervisor: Callable[[], Any],
    constraints: Callable[[np.ndarray], str | None] | None,
) -> PolicyResult:
    """One allocation policy's run on running workers (each robot is reset first)."""
    spec = robots[0].spec
    step_s = float(spec.env_step_seconds)
    react = reaction_steps(config.reaction_s, step_s)
    sink = ListSink()
    seed = config.seed
    fleet = Fleet(
        config.robots,
        controller,
        Emitter(sink, SystemClock()),
        steps=config.steps,
        seeds=lambda r, e: 1_000_000 * seed + 1000 * r + e,
        operators=config.operators,
        allocation=make_policy(policy),
        min_intervention_steps=config.min_intervention_steps,
        hard_reset_steps=config.hard_reset_steps,
        constraints=constraints,
        allocation_rng=np.random.default_rng(seed),
        max_robots=MAX_ROBOTS,
    )
    served_at: dict[int, int] = {}  # robot -> fleet step its operator got it
    violations = [0]

    def on_event(e: Event) -> None:
        if isinstance(e, (ev.HelpServed, ev.Takeover)) and e.robot is not None:
            served_at[e.robot] = fleet.fleet_step
        elif isinstance(e, ev.ConstraintViolation):
            violations[0] += 1

    fleet.emit.add_listener(on_event)
    supervisors = [make_supervisor() for _ in range(config.robots)]
    sup_episode = [-1] * config.robots
    backend = ProcessBackend(robots)
    records: list[FleetStepRecord] = []
    t0 = time.perf_counter()
    backend.execute(fleet, fleet.start())
    while True:
        h0, s0, v0 = fleet.counters.human_actions, fleet.counters.robot_successes, violations[0]
        cmds = fleet.tick()
        if fleet.finished:
            break
        for op, robot in sorted(fleet.held().items()):
            r = fleet.robots[robot]
            if r.mode is not Mode.HUMAN or r.busy or r.obs is None:
                continue
            if fleet.fleet_step - served_at.get(robot, fleet.fleet_step) < react:
                continue  # the operator is still reacting
            if sup_episode[robot] != r.episode:
                sup_episode[robot] = r.episode
                supervisors[robot].reset()
            more, _ = fleet.human_action(robot, supervisors[robot].act(r.obs), operator=op)
            cmds.extend(more)
        pairs = len(fleet.held())
        idle = sum(1 for r in fleet.robots if r.mode in (Mode.WAITING, Mode.HARD_RESET))
        backend.execute(fleet, cmds)
        records.append(
            FleetStepRecord(
                step=fleet.fleet_step,
                pairs=pairs,
                human_actions=fleet.counters.human_actions - h0,
                idle=idle,
                successes=fleet.counters.robot_successes - s0,
                violations=violations[0] - v0,
            )
        )
    seconds = time.perf_counter() - t0
    metrics = summarize(records, robots=config.robots, operators=config.operators, step_s=step_s)
    return PolicyResult(policy, metrics, records, list(sink.events), seconds, step_s)


def run_bench(
    config: BenchConfig,
    controller: Controller,
    make_supervisor: Callable[[], Any],
    constraints: Callable[[np.ndarray], str | None] | None,
    *,
    log: Callable[[str], None] = lambda m: None,
) -> list[PolicyResult]:
    """Start the workers, run every policy on them, stop them."""
    config.validate()
    if not controller.robot_gated:
        raise ThriftyError("fleet-bench needs a robot-gated policy (its gate makes the help requests)")
    t0 = time.perf_counter()
    robots = start_in_waves(config.task, config.robots, config.task_options)
    log(f"{config.robots} simulator workers ready in {time.perf_counter() - t0:.1f} s")
    try:
        out = []
        for policy in config.policies:
            res = run_policy(config, policy, robots, controller, make_supervisor, constraints)
            log(
                f"{policy}: {res.metrics.steps} fleet steps in {res.seconds:.1f} s ({res.steps_per_s:.1f} fleet steps/s)"
            )
            out.append(res)
        return out
    finally:
        for r in robots:
            r.close()


METRIC_COLUMNS = ("policy", "successes", "violations", "human_actions", "idle_s", "operator_busy", "rohe")


def metrics_csv(results: Sequence[PolicyResult]) -> str:
    lines = [",".join(METRIC_COLUMNS)]
    for res in results:
        row = res.row()
        lines.append(",".join(str(row[c]) for c in METRIC_COLUMNS))
    return "\n".join(lines) + "\n"


def plot_metrics(results: Sequence[PolicyResult], path: Any, title: str) -> None:
    """One bar chart per metric, the policies side by side (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = METRIC_COLUMNS[1:]
    fig, axes = plt.subplots(1, len(cols), figsize=(2.6 * len(cols), 3.2))
    names = [r.policy for r in results]
    for ax, col in zip(axes, cols):
        ax.bar(names, [float(r.row()[col]) for r in results], color="#4c72b0")
        ax.set_title(col, fontsize=10)
        ax.tick_params(axis="x", labelrotation=45, labelsize=8)
        ax.tick_params(axis="y", labelsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
