"""Who serves which robot: allocation policies for N robots and M operators (Fleet-DAgger).

The paper's study is one person and a FIFO queue. Fleet-DAgger (Hoque et al., CoRL 2022)
generalises it: each fleet step an *allocation policy* ranks the robots that should have a
human, and an *allocator* gives the free operators to the highest-ranked robots, subject to a
minimum intervention time ``t_T`` (an operator keeps a robot for at least that many steps) and a
hard-reset time ``t_R`` (a robot that violated a constraint needs an operator for that many
steps before it can go on).

Everything here is pure: no clocks, no simulator, randomness from an injected
``numpy.random.Generator``. Inputs are :class:`Candidate` values (one per robot and step);
output is an :class:`Allocation` (who holds which robot after this step, and what changed).

Policies (``POLICIES``; the names are the study config's ``allocation`` values):

``fifo``
    Today's behaviour: robots that asked for help, in the order they asked (``requested_seq``).
    Not preemptive: an operator keeps a robot until the robot is released (the gate cedes,
    the person hands back, the episode ends).
``fleet-thrifty``
    Fleet-ThriftyDAgger: ``alpha * z(risk) + (1 - alpha) * z(novelty)`` with running means and
    standard deviations over every value seen so far; robots at or below ``threshold`` are not
    ranked unless they violate a constraint. Preemptive after ``t_T``.
``cur``
    C.U.R.: constraint violation > uncertainty (novelty) > risk, lexicographically; values below
    their thresholds count as 0 and a robot with all three at 0 is not ranked. Preemptive.
``random``
    A random order over all robots; the number of robots ranked each step is drawn around
    ``busy_mean`` (Fleet-DAgger's random baseline spends a comparable human budget at random).
    Preemptive.

Ties are broken by a random number drawn from the injected generator (as in Fleet-DAgger), so a
seeded run is reproducible.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import numpy as np

from thrifty_core.errors import ThriftyError


class AllocationError(ThriftyError):
    """A bad allocation setting (unknown policy, M > N, ...): one line for the user."""


@dataclass(frozen=True)
class Candidate:
    """What the allocator knows about one robot at one fleet step."""

    robot: int
    # the order in which the robot's current help request was made (None: not asking)
    requested_seq: int | None = None
    risk: float = 0.0
    novelty: float = 0.0
    violated: bool = False  # a constraint violation: it needs a hard reset by an operator


@dataclass(frozen=True)
class Assignment:
    operator: int
    robot: int
    since_step: int  # fleet step at which this operator took this robot


@dataclass(frozen=True)
class Allocation:
    """The allocator's answer for one step."""

    step: int
    assignments: tuple[Assignment, ...]  # sorted by operator
    started: tuple[Assignment, ...] = ()  # new pairs this step
    ended: tuple[Assignment, ...] = ()  # pairs that ended this step (preempted or released)
    resetting: tuple[int, ...] = ()  # robots in a hard reset (their operator is busy with it)

    def operator_of(self, robot: int) -> int | None:
        for a in self.assignments:
            if a.robot == robot:
                return a.operator
        return None

    def robot_of(self, operator: int) -> int | None:
        for a in self.assignments:
            if a.operator == operator:
                return a.robot
        return None


class AllocationPolicy(Protocol):
    name: ClassVar[str]
    preemptive: ClassVar[bool]

    def rank(self, candidates: Sequence[Candidate], *, operators: int, rng: np.random.Generator) -> list[int]:
        """The robots that should have an operator, most urgent first (others left out)."""
        ...


@dataclass
class FifoPolicy:
    name: ClassVar[str] = "fifo"
    preemptive: ClassVar[bool] = False

    def rank(self, candidates: Sequence[Candidate], *, operators: int, rng: np.random.Generator) -> list[int]:
        asking = [c for c in candidates if c.requested_seq is not None or c.violated]
        # a violation without a request joins behind every request made so far (seq = inf)
        return [
            c.robot
            for c in sorted(
                asking,
                key=lambda c: (math.inf if c.requested_seq is None else c.requested_seq, c.robot),
            )
        ]


@dataclass
class _Running:
    """Running mean and (population) standard deviation, Welford's method."""

    n: int = 0
    mean: float = 0.0
    m2: float = 0.0

    def add(self, x: float) -> None:
        self.n += 1
        d = x - self.mean
        self.mean += d / self.n
        self.m2 += d * (x - self.mean)

    @property
    def std(self) -> float:
        return math.sqrt(self.m2 / self.n) if self.n else 0.0


@dataclass
class FleetThriftyPolicy:
    alpha: float = 0.5
    threshold: float = 0.0
    eps: float = 1e-8
    name: ClassVar[str] = "fleet-thrifty"
    preemptive: ClassVar[bool] = True
    _risk: _Running = field(default_factory=_Running, repr=False)
    _novelty: _Running = field(default_factory=_Running, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha <= 1.0:
            raise AllocationError(f"fleet-thrifty alpha must be in [0, 1], got {self.alpha}")

    def rank(self, candidates: Sequence[Candidate], *, operators: int, rng: np.random.Generator) -> list[int]:
        for c in candidates:
            self._risk.add(float(c.risk))
            self._novelty.add(float(c.novelty))
        keyed = []
        for c in candidates:
            zr = (c.risk - self._risk.mean) / (self._risk.std + self.eps)
            zn = (c.novelty - self._novelty.mean) / (self._novelty.std + self.eps)
            combined = self.alpha * zr + (1.0 - self.alpha) * zn
            if combined <= self.threshold:
                combined = 0.0
            tie = float(rng.random())
            if combined > 0.0 or c.violated:
                keyed.append(((combined, 1 if c.violated else 0, tie), c.robot))
        keyed.sort(reverse=True)
        return [robot for _, robot in keyed]


@dataclass
class CurPolicy:
    risk_threshold: float = 0.0
    novelty_threshold: float = 0.0
    name: ClassVar[str] = "cur"
    preemptive: ClassVar[bool] = True

    def rank(self, candidates: Sequence[Candidate], *, operators: int, rng: np.random.Generator) -> list[int]:
        keyed = []
        for c in candidates:
            cv = 1 if c.violated else 0
            u = c.novelty if c.novelty >= self.novelty_threshold else 0.0
            r = c.risk if c.risk >= self.risk_threshold else 0.0
            tie = float(rng.random())
            if cv or u > 0.0 or r > 0.0:
                keyed.append(((cv, u, r, tie), c.robot))
        keyed.sort(reverse=True)
        return [robot for _, robot in keyed]


@dataclass
class RandomPolicy:
    busy_mean: float = 1.0  # operators kept busy on average (at most M)
    busy_sd: float = 0.5
    name: ClassVar[str] = "random"
    preemptive: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if not (self.busy_mean >= 0 and self.busy_sd >= 0):
            raise AllocationError("random allocation: busy_mean and busy_sd must be >= 0")

    def rank(self, candidates: Sequence[Candidate], *, operators: int, rng: np.random.Generator) -> list[int]:
        order = [candidates[i].robot for i in rng.permutation(len(candidates))]
        k = int(round(rng.normal(self.busy_mean, self.busy_sd)))
        k = max(0, min(k, operators))
        # violating robots always come first: they cannot go on without a person
        violating = [c.robot for c in candidates if c.violated]
        rest = [r for r in order if r not in violating]
        return (violating + rest)[: max(k, len(violating))]


POLICIES: dict[str, type[AllocationPolicy]] = {
    p.name: p for p in (FifoPolicy, FleetThriftyPolicy, CurPolicy, RandomPolicy)
}


def make_policy(name: str, **params: float) -> AllocationPolicy:
    """The policy called ``name`` (``POLICIES``), with keyword parameters; one line on bad input."""
    cls = POLICIES.get(name)
    if cls is None:
        raise AllocationError(f"unknown allocation {name!r}; choose from {', '.join(POLICIES)}")
    try:
        policy: AllocationPolicy = cls(**params)
        return policy
    except TypeError as exc:
        raise AllocationError(f"allocation {name!r}: {exc}") from None


def check_fleet_size(robots: int, operators: int, *, max_robots: int) -> None:
    """One line for an impossible fleet: M > N, M = 0, N above the configured maximum."""
    if robots < 1:
        raise AllocationError(f"robots must be >= 1, got {robots}")
    if robots > max_robots:
        raise AllocationError(f"robots = {robots} is above the configured maximum of {max_robots}")
    if operators < 1:
        raise AllocationError(f"operators must be >= 1, got {operators}")
    if operators > robots:
        raise AllocationError(f"operators = {operators} is more than robots = {robots}")


class Allocator:
    """Gives M operators to robots, step by step, following a policy's ranking.

    Rules (after Fleet-DAgger's assignment step):

    - an operator who has held a robot for fewer than ``min_intervention_steps`` steps keeps
      it; so does one whose robot is in a hard reset;
    - a non-preemptive policy (FIFO) never moves an operator: the pair ends only on
      :meth:`release`;
    - otherwise an operator whose robot is no longer among the top-ranked robots is freed, and
      free operators take the highest-ranked robots that have none, lowest operator id first;
    - a robot that violated a constraint and holds an operator is in a hard reset for
      ``hard_reset_steps`` steps (see :meth:`reset_done` / :attr:`resetting`).
    """

    def __init__(
        self,
        policy: AllocationPolicy,
        *,
        robots: int,
        operators: int,
        min_intervention_steps: int = 0,
        hard_reset_steps: int = 0,
        rng: np.random.Generator,
        max_robots: int = 64,
        serve_requests: bool = False,
    ) -> None:
        check_fleet_size(robots, operators, max_robots=max_robots)
        if min_intervention_steps < 0 or hard_reset_steps < 0:
            raise AllocationError("min_intervention_steps and hard_reset_steps must be >= 0")
        self.policy = policy
        self.robots = robots
        self.operators = operators
        self.t_T = min_intervention_steps
        self.t_R = hard_reset_steps
        self.rng = rng
        # rank every robot that asked for help: robots the policy leaves out follow its ranking
        # in the order they asked (the fleet's setting, so no request waits for ever)
        self.serve_requests = serve_requests
        self._held: dict[int, Assignment] = {}  # operator -> assignment
        self._pinned: set[int] = set()  # robots whose operator must stay (the fleet's hard resets)
        self._reset_left: dict[int, int] = {}  # robot -> steps of hard reset left
        self._away: set[int] = set()  # operators not at their seat (a closed tab)

    # -- state -------------------------------------------------------------------------------
    @property
    def assignments(self) -> tuple[Assignment, ...]:
        return tuple(self._held[o] for o in sorted(self._held))

    @property
    def resetting(self) -> tuple[int, ...]:
        return tuple(sorted(self._reset_left))

    def operator_of(self, robot: int) -> int | None:
        for o, a in self._held.items():
            if a.robot == robot:
                return o
        return None

    def robot_of(self, operator: int) -> int | None:
        a = self._held.get(operator)
        return None if a is None else a.robot

    def free_operators(self) -> list[int]:
        """Operators at their seat who hold no robot, lowest id first."""
        return [o for o in range(self.operators) if o not in self._held and o not in self._away]

    def assign(self, operator: int, robot: int, step: int) -> Assignment:
        """Give ``robot`` to the free ``operator`` now (FIFO serving, human-gated take-overs)."""
        self._check_operator(operator)
        if operator in self._held:
            raise AllocationError(f"operator {operator} already holds robot {self._held[operator].robot}")
        if self.operator_of(robot) is not None:
            raise AllocationError(f"robot {robot} already has operator {self.operator_of(robot)}")
        a = Assignment(operator=operator, robot=robot, since_step=step)
        self._held[operator] = a
        return a

    def pin(self, robot: int, pinned: bool) -> None:
        """While pinned, the robot's operator is not moved (a hard reset run by the fleet)."""
        if pinned:
            self._pinned.add(robot)
        else:
            self._pinned.discard(robot)

    # -- events from the fleet ---------------------------------------------------------------
    def release(self, robot: int, step: int) -> Assignment | None:
        """The robot no longer needs its operator (cede, hand back, episode end)."""
        o = self.operator_of(robot)
        if o is None:
            return None
        self._reset_left.pop(robot, None)
        self._pinned.discard(robot)
        return self._held.pop(o)

    def is_away(self, operator: int) -> bool:
        return operator in self._away

    def set_away(self, operator: int, away: bool) -> None:
        """An operator's seat is empty (tab closed) or back. An away operator gets no new robot;
        one who leaves mid-intervention keeps the robot (it waits, its request keeps its place)
        unless the policy is preemptive and another free operator can take it."""
        self._check_operator(operator)
        if away:
            self._away.add(operator)
        else:
            self._away.discard(operator)

    # -- the step ----------------------------------------------------------------------------
    def step(self, step: int, candidates: Sequence[Candidate]) -> Allocation:
        if sorted(c.robot for c in candidates) != list(range(self.robots)):
            raise AllocationError(f"step {step}: expected one candidate per robot 0..{self.robots - 1}")
        by_robot = {c.robot: c for c in candidates}
        ranked = self.policy.rank(candidates, operators=self.operators, rng=self.rng)
        if self.serve_requests:
            asked = sorted(
                (c for c in candidates if c.requested_seq is not None and c.robot not in ranked),
                key=lambda c: (c.requested_seq, c.robot),
            )
            ranked = ranked + [c.robot for c in asked]
        ended: list[Assignment] = []
        # hard resets count down; a finished reset frees the robot (the caller resets the sim)
        for robot in list(self._reset_left):
            self._reset_left[robot] = max(0, self._reset_left[robot] - 1)
        # who may be moved
        locked: set[int] = set()
        for o, a in self._held.items():
            in_reset = a.robot in self._pinned or (
                a.robot in self._reset_left and self._reset_left[a.robot] > 0
            )
            young = step - a.since_step < self.t_T
            if in_reset or young or not self.policy.preemptive:
                locked.add(o)
        # the robots that should hold a person: the top of the ranking, one per operator
        present = [o for o in range(self.operators) if o not in self._away]
        wanted = set(ranked[: len(present)])
        for o in sorted(self._held):
            if o in locked:
                continue
            a = self._held[o]
            if a.robot not in wanted or o in self._away:
                ended.append(self._held.pop(o))
        started: list[Assignment] = []
        held_robots = {a.robot for a in self._held.values()}
        free_ops = [o for o in present if o not in self._held]
        for robot in ranked:
            if not free_ops:
                break
            if robot in held_robots:
                continue
            a = Assignment(operator=free_ops.pop(0), robot=robot, since_step=step)
            self._held[a.operator] = a
            held_robots.add(robot)
            started.append(a)
        # a violating robot that has an operator and no reset running starts one
        for a in self._held.values():
            c = by_robot[a.robot]
            if c.violated and a.robot not in self._reset_left:
                self._reset_left[a.robot] = self.t_R
        return Allocation(
            step=step,
            assignments=self.assignments,
            started=tuple(started),
            ended=tuple(ended),
            resetting=self.resetting,
        )

    def reset_done(self, robot: int) -> bool:
        """True once the robot's hard reset has run its ``t_R`` steps (then it is cleared)."""
        left = self._reset_left.get(robot)
        if left is None or left > 0:
            return False
        del self._reset_left[robot]
        return True

    def _check_operator(self, operator: int) -> None:
        if not 0 <= operator < self.operators:
            raise AllocationError(
                f"operator {operator} is not a seat of this fleet (0..{self.operators - 1})"
            )
