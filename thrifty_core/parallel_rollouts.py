"""Autonomous rollouts spread over simulator worker processes, one batched policy call per step.

The same episodes as :func:`thrifty_core.rollouts.autonomous_rollouts` (one per seed, the
policy alone until success or the horizon), run in ``workers`` child processes — the fleet's
:class:`~thrifty_core.fleet.workers.ProcessRobot`, one robosuite task each. All running
episodes advance in lockstep: their observations are stacked, the policy is called once on the
batch, and every worker steps its env at the same time. Results are put back in seed order, so
the transitions, the success count and the lengths are those of the serial path whenever the
policy gives each row the action it would give that observation alone (a row-wise policy; a
torch ensemble on a batch can differ from single calls in the last bits).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from thrifty_core.errors import ThriftyError
from thrifty_core.rollouts import TRANSITION_KEYS


def parallel_rollouts(
    task_name: str,
    options: dict[str, Any] | None,
    policy: Callable[[np.ndarray], np.ndarray],
    seeds: Iterable[int],
    workers: int,
    progress: Callable[[int], None] | None = None,
    start_timeout: float = 180.0,
) -> tuple[dict[str, np.ndarray], int, list[int]]:
    """Like :func:`~thrifty_core.rollouts.autonomous_rollouts`; ``policy`` maps a (B, D) batch
    of observations to (B, 5) actions. Returns (transitions, successes, steps per episode)."""
    from thrifty_core.fleet.workers import ProcessRobot, ResetDone, ResetRequest, StepDone, StepRequest

    seeds = list(seeds)
    if workers < 1:
        raise ThriftyError(f"rollout workers must be >= 1, got {workers}")
    if not seeds:
        return {}, 0, []
    robots = [
        ProcessRobot(task_name, options, start_timeout=start_timeout) for _ in range(min(workers, len(seeds)))
    ]
    episodes: list[tuple[dict[str, list], bool] | None] = [None] * len(seeds)
    finished = 0
    try:
        for r in robots:
            r.wait_ready()
        queue = list(range(len(seeds)))[::-1]  # episode indices still to start (pop from the end)
        active: dict[int, tuple[int, np.ndarray, dict[str, list]]] = {}  # robot -> (episode, obs, rows)

        def start_idle() -> None:
            started = []
            for i in [i for i in range(len(robots)) if i not in active]:
                if not queue:
                    break
                ep = queue.pop()
                robots[i].send(ResetRequest(seeds[ep]))
                started.append((i, ep))
            for i, ep in started:
                reply = robots[i].wait(start_timeout)
                if not isinstance(reply, ResetDone):
                    raise ThriftyError(f"a rollout worker answered a reset with {type(reply).__name__}")
                active[i] = (ep, np.asarray(reply.obs), {k: [] for k in TRANSITION_KEYS})

        start_idle()
        while active:
            order = sorted(active)
            obs = np.stack([active[i][1] for i in order])
            acts = np.clip(np.asarray(policy(obs), dtype=np.float64), -1.0, 1.0)
            if acts.shape != (len(order), 5):
                raise ThriftyError(
                    f"the policy gave actions of shape {acts.shape} for {len(order)} observations"
                )
            for i, a in zip(order, acts):
                robots[i].send(StepRequest(a, 0.0))
            for i, a in zip(order, acts):
                done_msg = robots[i].wait(start_timeout)
                if not isinstance(done_msg, StepDone):
                    raise ThriftyError(f"a rollout worker answered a step with {type(done_msg).__name__}")
                nxt, success, done = done_msg.obs, done_msg.success, done_msg.done
                ep, o, rows = active[i]
                for k, v in zip(TRANSITION_KEYS, (o, a, np.asarray(nxt), bool(success), bool(done))):
                    rows[k].append(v)
                if done:
                    episodes[ep] = (rows, bool(success))
                    del active[i]
                    finished += 1
                    if progress is not None:
                        progress(finished)
                else:
                    active[i] = (ep, np.asarray(nxt), rows)
            start_idle()
    finally:
        for r in robots:
            r.close()
    out: dict[str, list] = {k: [] for k in TRANSITION_KEYS}
    lengths = []
    successes = 0
    for done_ep in episodes:  # seed order, as the serial path
        assert done_ep is not None  # every episode has finished when the loop above ends
        rows, success = done_ep
        for k in TRANSITION_KEYS:
            out[k].extend(rows[k])
        lengths.append(len(rows["obs"]))
        successes += int(success)
    return {k: np.array(v) for k, v in out.items()}, successes, lengths
