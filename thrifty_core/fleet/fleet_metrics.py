"""Fleet-DAgger's fleet metrics from per-step records (pure; used by the fleet benchmark).

Per fleet step the benchmark records a :class:`FleetStepRecord`; :func:`summarize` turns a run
into :class:`FleetMetrics`:

``successes``       episodes that ended in task success
``violations``      constraint violations (each needs a hard reset)
``human_actions``   robot steps executed with an operator's action (teleoperation)
``idle_s``          robot time spent waiting: steps a robot stood still because it needed an
                    operator (a help request or a violation with none assigned yet, or a hard
                    reset running), times the fleet step's simulated seconds
``operator_busy``   the fraction of operator-steps in which the operator held a robot
``rohe``            return on human effort, as Fleet-DAgger defines it:
                    ``(M / N) * successes / (1 + human effort)``, where the human effort is the
                    number of (operator, robot) pairs summed over the steps (the squared
                    Frobenius norm of the allocation matrix, summed over time) and the return is
                    the sparse task reward summed over robots and steps, i.e. the successes.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class FleetStepRecord:
    step: int
    pairs: int  # (operator, robot) assignments held during this step
    human_actions: int = 0  # robots stepped with an operator's action
    idle: int = 0  # robots standing still waiting for an operator or a hard reset
    successes: int = 0  # episodes that ended in success at this step
    violations: int = 0  # new constraint violations at this step


@dataclass(frozen=True)
class FleetMetrics:
    robots: int
    operators: int
    steps: int
    successes: int
    violations: int
    human_actions: int
    idle_s: float
    operator_busy: float
    rohe: float

    def row(self) -> dict[str, float | int]:
        return {
            "successes": self.successes,
            "violations": self.violations,
            "human_actions": self.human_actions,
            "idle_s": round(self.idle_s, 3),
            "operator_busy": round(self.operator_busy, 4),
            "rohe": round(self.rohe, 6),
        }


def rohe(successes: int, effort_pair_steps: int, *, robots: int, operators: int) -> float:
    """Fleet-DAgger's return on human effort: ``(M / N) * return / (1 + effort)``."""
    return (operators / robots) * successes / (1 + effort_pair_steps)


def summarize(
    records: Iterable[FleetStepRecord], *, robots: int, operators: int, step_s: float
) -> FleetMetrics:
    recs = list(records)
    pairs = sum(r.pairs for r in recs)
    successes = sum(r.successes for r in recs)
    steps = len(recs)
    return FleetMetrics(
        robots=robots,
        operators=operators,
        steps=steps,
        successes=successes,
        violations=sum(r.violations for r in recs),
        human_actions=sum(r.human_actions for r in recs),
        idle_s=sum(r.idle for r in recs) * step_s,
        operator_busy=pairs / (operators * steps) if steps else 0.0,
        rohe=rohe(successes, pairs, robots=robots, operators=operators),
    )
