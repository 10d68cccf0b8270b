"""Autonomous rollouts of a policy, and episodes as Q-learning transitions."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from thrifty_core.tasks.base import Task

TRANSITION_KEYS = ("obs", "act", "next_obs", "goal", "done")


def autonomous_rollouts(
    task: Task,
    policy: Callable[[np.ndarray], np.ndarray],
    seeds: Iterable[int],
    progress: Callable[[int], None] | None = None,
) -> tuple[dict[str, np.ndarray], int, list[int]]:
    """Run ``policy`` alone for one episode per seed.

    Returns (transitions with keys :data:`TRANSITION_KEYS`, successes, steps per episode). The
    recorded action is the policy's (clipped to the box), goal = success after the step.
    """
    rows: dict[str, list] = {k: [] for k in TRANSITION_KEYS}
    successes = 0
    lengths = []
    for i, seed in enumerate(seeds):
        obs = task.reset(seed=seed)
        done = success = False
        n = 0
        while not done:
            a = np.clip(np.asarray(policy(obs), dtype=np.float64), -1.0, 1.0)
            nxt, success, done, _ = task.step(a)
            for k, v in zip(TRANSITION_KEYS, (obs, a, nxt, success, done)):
                rows[k].append(v)
            obs = nxt
            n += 1
        successes += int(success)
        lengths.append(n)
        if progress is not None:
            progress(i + 1)
    if not rows["obs"]:
        return {}, 0, []
    return {k: np.array(v) for k, v in rows.items()}, successes, lengths


def episode_outcomes(trans: dict[str, np.ndarray], lengths: list[int], seed0: int) -> list[dict[str, object]]:
    """Per episode of a rollout batch (transitions in seed order, ``lengths`` steps each): its
    seed, success (the goal flag of its last step) and steps."""
    ends = np.cumsum(lengths) - 1
    return [
        {"seed": seed0 + i, "success": bool(trans["goal"][e]), "steps": int(n)}
        for i, (e, n) in enumerate(zip(ends, lengths))
    ]


def episode_transitions(episodes) -> dict[str, np.ndarray]:
    """Dataset episodes as transitions: in each episode only a successful last step reaches G."""
    parts: dict[str, list] = {k: [] for k in TRANSITION_KEYS}
    for e in episodes:
        n = len(e)
        goal = np.zeros(n, dtype=bool)
        done = np.zeros(n, dtype=bool)
        goal[-1] = e.success
        done[-1] = True
        for k, v in zip(TRANSITION_KEYS, (e.obs, e.actions, e.next_obs, goal, done)):
            parts[k].append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


def concat_transitions(*parts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    parts = tuple(p for p in parts if p)
    if not parts:
        return {}
    return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in TRANSITION_KEYS}
