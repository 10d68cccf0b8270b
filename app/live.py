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
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Any, Callable

import numpy as np

from thrifty_core.datasets import MODE_HUMAN
from thrifty_core.events import Emitter, Event
from thrifty_core.fleet import Fleet, Label, Mode
from thrifty_core.fleet.realtime import RealtimeDriver
from thrifty_core.fleet.workers import ProcessRobot

log = logging.getLogger(__name__)


@dataclass
class RobotView:
    robot: int
    mode: str
    queue_position: int | None
    successes: int
    episode: int
    t: int


@dataclass
class Snapshot:
    name: str
    algorithm: str
    human_gated: bool
    fleet_step: int
    steps: int
    finished: bool
    serving: int | None
    queue: list[int]
    robots: list[RobotView]
    counters: dict[str, int]
    policy_version: int = 0
    retraining: bool = False
    error: str | None = None


def _retrain(agent_bytes: bytes, obs: np.ndarray, act: np.ndarray, threads: int,
             steps: int | None = None) -> bytes:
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

    def __init__(self, base_obs: np.ndarray, base_act: np.ndarray, min_new_labels: int = 10,
                 policy_steps: int | None = None) -> None:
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
        if label.mode == MODE_HUMAN:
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
        except Exception as exc:  # noqa: BLE001 - report, keep the old policy
            self.errors.append(f"{type(exc).__name__}: {exc}")
            log.exception("background retraining failed")
            return None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


class _Controller:
    """The agent as the fleet's controller; the agent reference can be swapped."""

    def __init__(self, agent) -> None:
        self.agent = agent
        self.robot_gated = agent.spec.robot_gated

    def decide_robot(self, obs):
        # human-gated: the person takes robots over through the fleet, never through the gate
        return self.agent.decide_robot(obs, human_wants_control=False if not self.robot_gated else None)

    def decide_human(self, obs, a_h):
        return self.agent.decide_human(obs, a_h)

    def end_episode(self):
        self.agent.end_episode()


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
    ) -> None:
        self.name = name
        self.algorithm = algorithm
        self.controller = _Controller(agent)
        self.online = online
        self.emitter = emitter
        n = n_robots or len(robots)
        self.robots = robots[:n]
        spec = agent.spec
        self.fleet = Fleet(
            n, self.controller, emitter, steps=steps, human_gated=not spec.robot_gated,
            seeds=lambda r, e: 500_000 + 10_000 * seed + 1000 * r + e,
            human_noise_std=spec.supervisor_noise_std, rng=np.random.default_rng(seed),
            on_label=online.add if online is not None else None,
        )
        self.driver = RealtimeDriver(self.fleet, self.robots, speed=speed, on_error=self._error)
        self.error: str | None = None
        self._on_error = on_error
        self.started_at: float | None = None
        self._listener_lock = threading.Lock()
        emitter.add_listener(self._on_event)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "LiveCondition":
        self.started_at = time.monotonic()
        self.emitter("condition_start", algorithm=self.algorithm, name=self.name,
                     planned_steps=self.fleet.steps, robots=len(self.robots),
                     human_gated=self.fleet.human_gated,
                     env_kwargs=self.robots[0].spec.env_kwargs, obs_layout=self.robots[0].spec.obs_layout)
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
            if r.busy:
                try:
                    r.wait(15)
                except Exception:  # noqa: BLE001 - a dead worker: the next condition reports it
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
                fleet.emit("key_press", fleet_step=fleet.fleet_step, key=str(key)[:16], accepted=False,
                           why="no robot under human control")
                return []
            return fleet.human_key(target, key)[0]

        self.driver.submit(apply)

    def take_over(self, robot: int, source: str = "button") -> None:
        self.driver.submit(lambda fleet: fleet.take_over(robot, source) if 0 <= robot < len(fleet.robots) else [])

    def hand_back(self) -> None:
        self.driver.submit(lambda fleet: fleet.hand_back(fleet.serving) if fleet.serving is not None else [])

    # ------------------------------------------------------------------ learning
    def _on_event(self, ev: Event) -> None:
        # runs on the driver thread, right after the event is durable
        if self.online is None:
            return
        if ev.type == "episode_end":
            self.online.maybe_start(self.controller.agent)

    def poll_learning(self) -> None:
        """Called by the UI loop: swap in a retrained agent when one is ready."""
        if self.online is None:
            return
        new = self.online.poll()
        if new is not None:
            def swap(fleet: Fleet):
                # keep the tuned thresholds of the live agent; take the new networks
                new.set_thresholds(**{k: v for k, v in self.controller.agent.thresholds.to_dict().items()
                                      if v is not None})
                self.controller.agent = new
                self.online.swaps += 1
                fleet.emit("policy_swap", version=int(new.version), swaps=self.online.swaps)
                return []

            self.driver.submit(swap)

    # ------------------------------------------------------------------ view
    def snapshot(self) -> Snapshot:
        with self.driver.lock:
            f = self.fleet
            robots = [RobotView(r.id, r.mode.value, f.queue.position(r.id), r.successes, r.episode, r.t)
                      for r in f.robots]
            return Snapshot(
                name=self.name, algorithm=self.algorithm, human_gated=f.human_gated,
                fleet_step=f.fleet_step, steps=f.steps, finished=f.finished, serving=f.serving,
                queue=f.queue.robots(), robots=robots, counters=dict(vars(f.counters)),
                policy_version=int(getattr(self.controller.agent, "version", 0)),
                retraining=bool(self.online and self.online.busy), error=self.error,
            )


__all__ = ["LiveCondition", "OnlineLearner", "Snapshot", "RobotView", "Mode"]
