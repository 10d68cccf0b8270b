"""A live condition: the fleet, its realtime driver and (optionally) online learning.

The app creates one :class:`LiveCondition` per condition or practice step. The simulator
workers are shared across conditions (they are started once); each condition brings its own
fleet, agent and event emitter. Everything that touches the fleet goes through the driver's
thread (:meth:`RealtimeDriver.submit`); the UI reads :meth:`snapshot` under the driver lock.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from typing import Any

import numpy as np

from app.snapshot import ConditionSnapshot, DriverStats, RobotView
from thrifty_core import events
from thrifty_core.agent_controller import AgentController
from thrifty_core.control import Control
from thrifty_core.counters import SLOW_REALTIME_FACTOR, realtime_factor
from thrifty_core.events import Emitter, Event
from thrifty_core.fleet import Fleet, Label, Mode
from thrifty_core.fleet.clock import RealClock, VirtualClock
from thrifty_core.fleet.realtime import RealtimeDriver
from thrifty_core.fleet.workers import ProcessRobot

log = logging.getLogger(__name__)
RECENT_PACE_S = 10.0  # the live pace warning looks at about this many seconds of fleet steps
MIN_PACE_S = 3.0  # and says nothing before this much


Snapshot = ConditionSnapshot  # the condition's part of app.snapshot.AppSnapshot


def _retrain(
    agent_bytes: bytes, obs: np.ndarray, act: np.ndarray, threads: int, steps: int | None = None
) -> bytes:
    """Background process: refit the policy (and classifier) on D_h; return the new agent."""
    try:
        os.nice(5)
    except OSError:  # pragma: no cover
        pass
    import torch

    torch.set_num_threads(threads)
    from thrifty_core.learning.agent import Agent

    agent = Agent.from_bytes(agent_bytes)
    agent.fit_policy(obs, act, steps=steps)
    if agent.classifier is not None:
        agent.fit_classifier(obs, act, steps=steps)
    return agent.to_bytes()


class OnlineLearner:
    """Retrain pi_r on D_h (offline demos + this condition's human labels) in a background
    process after episodes with new labels; the new agent is swapped in atomically."""

    def __init__(
        self,
        base_obs: np.ndarray,
        base_act: np.ndarray,
        min_new_labels: int = 10,
        policy_steps: int | None = None,
    ) -> None:
        self.obs = [np.asarray(base_obs)]
        self.act = [np.asarray(base_act)]
        self.new_labels = 0
        self.min_new_labels = min_new_labels
        self.policy_steps = policy_steps
        self._pool: ProcessPoolExecutor | None = None
        self._future: Future | None = None
        self.swaps = 0
        self.errors: list[str] = []

    def add(self, label: Label) -> None:
        if label.mode is Control.HUMAN:
            self.obs.append(np.asarray(label.obs)[None])
            self.act.append(np.asarray(label.action)[None])
            self.new_labels += 1

    @property
    def busy(self) -> bool:
        return self._future is not None and not self._future.done()

    def maybe_start(self, agent) -> bool:
        if self.busy or self.new_labels < self.min_new_labels:
            return False
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"))
        obs, act = np.concatenate(self.obs), np.concatenate(self.act)
        self.new_labels = 0
        self._future = self._pool.submit(_retrain, agent.to_bytes(), obs, act, 1, self.policy_steps)
        return True

    def poll(self):
        """The retrained agent if one is ready, else None."""
        if self._future is None or not self._future.done():
            return None
        fut, self._future = self._future, None
        try:
            from thrifty_core.learning.agent import Agent

            return Agent.from_bytes(fut.result())
        except Exception as exc:  # report, keep the old policy
            self.errors.append(f"{type(exc).__name__}: {exc}")
            log.exception("background retraining failed")
            return None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


class LiveCondition:
    """One condition on the shared workers. Thread-safe entry points: key, take_over, hand_back,
    stop, snapshot."""

    def __init__(
        self,
        *,
        name: str,
        algorithm: str,
        agent: Any,
        robots: list[ProcessRobot],
        emitter: Emitter,
        steps: int,
        speed: float = 1.0,
        online: OnlineLearner | None = None,
        seed: int = 0,
        n_robots: int | None = None,
        on_error: Callable[[str], None] | None = None,
        pace_s: float | None = None,
        clock: RealClock | VirtualClock | None = None,
        operators: int = 1,
        allocation: str = "fifo",
        min_intervention_steps: int = 3,
        hard_reset_steps: int = 0,
        constraints: Callable[[np.ndarray], str | None] | None = None,
    ) -> None:
        self.name = name
        self.algorithm = algorithm
        self.controller = AgentController(agent)
        self.online = online
        self.emitter = emitter
        n = n_robots or len(robots)
        self.robots = robots[:n]
        spec = agent.spec
        self.fleet = Fleet(
            n,
            self.controller,
            emitter,
            steps=steps,
            human_gated=not spec.robot_gated,
            seeds=lambda r, e: 500_000 + 10_000 * seed + 1000 * r + e,
            human_noise_std=spec.supervisor_noise_std,
            rng=np.random.default_rng(seed),
            on_label=online.add if online is not None else None,
            operators=operators,
            allocation=allocation,
            min_intervention_steps=min_intervention_steps,
            hard_reset_steps=hard_reset_steps,
            constraints=constraints,
            allocation_rng=np.random.default_rng([seed, 14]),
        )
        self.operators = self.fleet.operators
        self.allocation = self.fleet.allocator.policy.name
        self.away: frozenset[int] = frozenset()  # operators whose seat has no page (set_away)
        self._away_lock = threading.Lock()
        self.clock = clock if clock is not None else RealClock()
        self.pace_s = pace_s  # the study's seconds per fleet step (None: real time)
        self.driver = RealtimeDriver(
            self.fleet, self.robots, speed=speed, on_error=self._error, step_s=pace_s, clock=self.clock
        )
        self.error: str | None = None
        self._on_error = on_error
        self.started_at: float | None = None
        self.speed = float(speed)
        # nominal fleet time step: the speed-scaled env step (docs/ARCHITECTURE.md); None: unpaced
        self.nominal_step_s: float | None = self.driver.tick_period or None
        self._slow_logged = False
        self._ticks: deque[tuple[int, float]] = deque(maxlen=2000)  # (fleet step, its start)
        self._listener_lock = threading.Lock()
        emitter.add_listener(self._on_event)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> LiveCondition:
        self.started_at = self.clock.monotonic()
        spec = self.robots[0].spec
        assert spec is not None, "the workers are started (their task spec arrived)"
        # through the fleet's emitter: the counters' fold takes the planned steps and pace from it
        self.fleet.emit(
            events.ConditionStart(
                algorithm=self.algorithm,
                name=self.name,
                planned_steps=self.fleet.steps,
                robots=len(self.robots),
                human_gated=self.fleet.human_gated,
                speed=self.speed,
                nominal_step_s=self.nominal_step_s,
                pace_s=self.pace_s,
                clock="virtual" if self.clock.virtual else "real",
                env_kwargs=spec.env_kwargs,
                obs_layout=spec.obs_layout,
            )
        )
        self.driver.start()
        return self

    def stop(self, reason: str = "aborted") -> None:
        self.driver.stop(reason)
        if self.online is not None:
            self.online.close()

    @property
    def finished(self) -> bool:
        # a driver error (e.g. the study store failed) ends the condition even when the fleet
        # could not record its end
        return (self.fleet.finished or self.error is not None) and not self.driver.running

    def wait(self, timeout: float | None = None) -> bool:
        return self.driver.wait(timeout)

    def _error(self, msg: str) -> None:
        # the driver stopped with commands still running in the workers: wait for their replies
        # so the shared workers are free (not "busy") for the next condition
        for r in self.robots:
            if r.busy and r.alive:  # a dead worker never answers; the next part replaces it
                try:
                    r.wait(15)
                except Exception:  # a dead worker: the next condition reports it
                    log.warning("worker did not answer after the driver stopped", exc_info=True)
        self.error = msg
        if self._on_error is not None:
            self._on_error(msg)

    # ------------------------------------------------------------------ the person
    def key(self, key: str, robot: int | None = None) -> None:
        """A teleop key for the robot under human control (or ``robot``)."""

        def apply(fleet: Fleet):
            target = fleet.serving if robot is None else robot
            if target is None:
                fleet.emit(
                    events.KeyPress(
                        fleet_step=fleet.fleet_step,
                        key=str(key)[:16],
                        accepted=False,
                        why="no robot under human control",
                    )
                )
                return []
            return fleet.human_key(target, key)[0]

        self.driver.submit(apply)

    def shown_key(
        self,
        key: str,
        shown: int | None,
        hold: str | None = None,
        view: int | None = None,
        on_dropped: Callable[[int | None, int | None], None] | None = None,
        operator: int = 0,
    ) -> None:
        """A teleop key from ``operator``'s page (their seat; 0: the participant), which showed
        robot ``shown`` when it was pressed. Applied only if ``shown`` is still the robot this
        operator holds (checked on the driver thread, atomically with the fleet) and ``hold`` is
        None; otherwise recorded as ``key_dropped`` and ``on_dropped(served, shown)`` is called
        (driver thread)."""

        def apply(fleet: Fleet):
            if not 0 <= operator < fleet.operators:
                return []  # a seat this condition does not have: the page's key counts for nobody
            served = fleet.robot_of(operator)
            cmds, outcome = fleet.shown_key(shown, key, hold=hold, view=view, operator=operator)
            if outcome == "dropped" and on_dropped is not None:
                try:
                    on_dropped(served, shown)
                except Exception:  # telling the page must not stop the fleet
                    log.warning("on_dropped failed", exc_info=True)
            return cmds

        self.driver.submit(apply)

    def take_over(self, robot: int, source: str = "button", operator: int = 0) -> None:
        self.driver.submit(
            lambda fleet: (
                fleet.take_over(robot, source, operator=operator)
                if 0 <= robot < len(fleet.robots) and 0 <= operator < fleet.operators
                else []
            )
        )

    def hand_back(self, operator: int = 0) -> None:
        def apply(fleet: Fleet):
            held = fleet.robot_of(operator) if 0 <= operator < fleet.operators else None
            return fleet.hand_back(held) if held is not None else []

        self.driver.submit(apply)

    def set_away(self, operator: int, away: bool) -> None:
        """``operator``'s seat lost its page (a closed tab) or has one again (app.server): the
        fleet's :meth:`~thrifty_core.fleet.Fleet.set_away`, on the driver thread."""
        if not 0 <= operator < self.operators:
            return
        with self._away_lock:  # swapped, never changed in place: snapshot reads it unlocked
            self.away = self.away | {operator} if away else self.away - {operator}
        self.driver.submit(lambda fleet: fleet.set_away(operator, away))

    # ------------------------------------------------------------------ learning
    def _on_event(self, ev: Event) -> None:
        # runs on the driver thread, right after the event is durable
        if self.online is None:
            return
        if isinstance(ev, events.EpisodeEnd):
            self.online.maybe_start(self.controller.agent)

    def poll_learning(self) -> None:
        """Called by the UI loop: swap in a retrained agent when one is ready."""
        online = self.online
        if online is None:
            return
        new = online.poll()
        if new is not None:

            def swap(fleet: Fleet):
                # keep the tuned thresholds of the live agent; take the new networks
                new.set_thresholds(
                    **{k: v for k, v in self.controller.agent.thresholds.to_dict().items() if v is not None}
                )
                self.controller.agent = new
                online.swaps += 1
                fleet.emit(events.PolicySwap(version=int(new.version), swaps=online.swaps))
                return []

            self.driver.submit(swap)

    # ------------------------------------------------------------------ view
    def snapshot(self, detail: bool = False) -> ConditionSnapshot:
        """The condition now (under the driver lock). ``detail`` (the debug endpoint's): each
        robot's observation, the policy's action for it in a human-gated part (what a watching
        person compares with their own, as study.person does) and the latest human-step latencies."""
        with self.driver.lock:
            f = self.fleet
            robots = [
                RobotView(
                    r.id,
                    r.mode.value,
                    f.queue.position(r.id),
                    int(r.successes),
                    int(r.episode),
                    int(r.t),
                    busy=bool(r.busy),
                    pending=len(r.pending),
                    human_actions=int(r.human_actions),
                    served_at=r.request.served_at if r.request is not None else None,
                    obs=None if not detail or r.obs is None else np.asarray(r.obs, dtype=float).tolist(),
                )
                for r in f.robots
            ]
            stats = self.driver.stats
            driver = DriverStats(ticks=stats.ticks, control_steps=stats.control_steps)
            latency = (
                [round(1000 * (x.t_done - x.t_submit), 2) for x in stats.human_latency[-20:]]
                if detail
                else []
            )
            c = f.stored_counters  # what is in the file (f.counters may lead by a loop's events)
            if f.finished and c.total_s is not None:  # the condition's own numbers, as exported
                elapsed, rtf = c.total_s, c.realtime_factor()
            else:
                start = c.start_t if c.start_t is not None else self.started_at
                elapsed = 0.0 if start is None else max(0.0, f.clock.monotonic() - start)
                rtf = realtime_factor(f.fleet_step, self.nominal_step_s, elapsed)
            recent = self._recent_pace(f.fleet_step, self.driver.last_tick_at)
            snap = ConditionSnapshot(
                name=self.name,
                algorithm=self.algorithm,
                human_gated=f.human_gated,
                fleet_step=f.fleet_step,
                steps=f.steps,
                finished=f.finished,
                serving=f.serving,
                queue=f.queue.robots(),
                robots=robots,
                counters=c.as_dict(),
                policy_version=int(getattr(self.controller.agent, "version", 0)),
                retraining=bool(self.online and self.online.busy),
                error=self.error,
                speed=self.speed,
                nominal_step_s=self.nominal_step_s,
                realtime_factor=rtf,
                elapsed_s=elapsed,
                recent_realtime_factor=recent,
                driver=driver,
                human_step_latency_ms=latency,
                operators=f.operators,
                allocation=self.allocation,
                holding=[f.robot_of(o) for o in range(f.operators)],
                away=sorted(self.away),
            )
        if detail and snap.human_gated:
            agent = self.controller.agent
            robots = [
                replace(
                    rv,
                    policy_action=np.asarray(agent.evaluate(np.asarray(rv.obs)).action, dtype=float).tolist(),
                )
                if rv.obs is not None and rv.mode in ("autonomous", "human")
                else rv
                for rv in snap.robots
            ]
            snap = replace(snap, robots=robots)
        if snap.slow and not snap.finished and not self._slow_logged:
            self._slow_logged = True
            log.warning(
                "condition %s runs at %.2fx real time (below %.1fx: this machine is too slow "
                "for the fleet clock; wall clock times will be inflated)",
                self.name,
                snap.recent_realtime_factor,
                SLOW_REALTIME_FACTOR,
            )
        return snap

    def _recent_pace(self, step: int, tick_at: float) -> float | None:
        """The real-time factor over the latest fleet steps (exact tick start times; called with
        the driver lock held, by each snapshot)."""
        if not self.nominal_step_s or step < 1:
            return None
        ticks = self._ticks
        if not ticks or ticks[-1][0] != step:
            ticks.append((step, tick_at))
        s1, t1 = ticks[-1]
        s0, t0 = next(((s, t) for s, t in ticks if t1 - t <= RECENT_PACE_S), ticks[-1])
        if s1 <= s0 or t1 - t0 < MIN_PACE_S:
            return None
        return realtime_factor(s1 - s0, self.nominal_step_s, t1 - t0)


__all__ = ["LiveCondition", "OnlineLearner", "Snapshot", "RobotView", "Mode"]
