"""Collect offline demonstrations with a scripted supervisor (the paper's D_h)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from thrifty_core.datasets import MODE_OFFLINE, Episode, EpisodeRecorder, write_dataset
from thrifty_core.errors import ThriftyError
from thrifty_core.tasks import Task, make_task

# Seed ranges keep data sets apart: evaluation episodes use seeds 0..; online training episodes
# SEED_ONLINE..; offline demos SEED_DEMOS.. (so a policy is never tested on its demo scenes).
SEED_DEMOS = 100_000
SEED_ONLINE = 200_000


@dataclass
class DemoStats:
    attempted: int
    succeeded: int
    transitions: int


def run_supervisor_episode(
    task: Task, supervisor, seed: int, robot: int = -1, on_step: Callable[[int], None] | None = None
) -> Episode:
    """One episode driven entirely by ``supervisor`` (every step labelled offline, -1).
    ``on_step(t)`` is called after each env step (progress)."""
    obs = task.reset(seed=seed)
    supervisor.reset()
    rec = EpisodeRecorder(seed=seed, robot=robot)
    done = success = False
    while not done:
        state = task.get_state()
        action = np.asarray(supervisor.act(obs), dtype=np.float64)
        nxt, success, done, info = task.step(action)
        rec.add(obs, action, nxt, MODE_OFFLINE, state, executed=info["executed_action"])
        obs = nxt
        if on_step is not None:
            on_step(task.t)
    return rec.finish(success)


def collect_demos(
    task_name: str,
    episodes: int,
    *,
    mode: str = "keys",
    seed: int = SEED_DEMOS,
    max_attempts: int | None = None,
    task_options: dict | None = None,
    progress: Callable[[int, int, int], None] | None = None,
    on_step: Callable[[int], None] | None = None,
) -> tuple[list[Episode], DemoStats, Task]:
    """Run the scripted supervisor until ``episodes`` successful demos exist.

    Failed attempts are not kept (the paper's demos are successful ones) but are counted.
    ``progress(successes, attempts, transitions)`` is called after every attempt, ``on_step(t)``
    after every env step of an attempt.
    """
    from thrifty_core.supervisors import make_supervisor

    if episodes < 1:
        raise ThriftyError(f"--episodes must be >= 1, got {episodes}")
    max_attempts = max_attempts or max(episodes * 3, episodes + 10)
    task = make_task(task_name, **(task_options or {}))
    sup = make_supervisor(task.spec, mode=mode)
    kept: list[Episode] = []
    attempts = 0
    transitions = 0
    while len(kept) < episodes:
        if attempts >= max_attempts:
            raise ThriftyError(
                f"only {len(kept)} of {episodes} demos succeeded in {attempts} attempts; "
                "the supervisor is failing on this task"
            )
        ep = run_supervisor_episode(task, sup, seed + attempts, on_step=on_step)
        attempts += 1
        if ep.success:
            kept.append(ep)
            transitions += len(ep)
        if progress:
            progress(len(kept), attempts, transitions)
    return kept, DemoStats(attempts, len(kept), transitions), task


SEED_MAX = 2**32 - 1  # numpy's and MuJoCo's seeds are unsigned 32-bit
SUPERVISOR_MODES = ("keys", "continuous")


def check_demo_args(
    out: str | Path | None,
    task_name: str,
    episodes: int,
    *,
    mode: str = "keys",
    seed: int = SEED_DEMOS,
    task_options: dict | None = None,
    overwrite: bool = True,
) -> None:
    """Refuse bad arguments and an unwritable output before any episode runs (one line each)."""
    from thrifty_core.outpaths import check_number, check_output_file
    from thrifty_core.tasks import TASK_NAMES

    if task_name not in TASK_NAMES:
        raise ThriftyError(f"unknown task {task_name!r}; choose one of: {', '.join(TASK_NAMES)}")
    if mode not in SUPERVISOR_MODES:
        raise ThriftyError(f"--mode must be one of {', '.join(SUPERVISOR_MODES)}, got {mode!r}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ThriftyError(f"--episodes must be >= 1, got {episodes}")
    attempts = max(episodes * 3, episodes + 10)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX - attempts:
        raise ThriftyError(f"--seed must be 0..{SEED_MAX - attempts} (attempt i uses seed + i), got {seed}")
    opts = dict(task_options or {})
    if "action_scale" in opts:
        check_number(opts["action_scale"], "--action-scale", minimum=0, strict_min=True, maximum=100)
    if "noise_std" in opts:
        check_number(opts["noise_std"], "--noise-std", minimum=0, maximum=10)
    if opts.get("physics", "lite") not in ("lite", "classic"):
        raise ThriftyError(f"--physics must be lite or classic, got {opts['physics']!r}")
    if out is not None:
        check_output_file(out, flag="--out", overwrite=overwrite, suffixes=(".hdf5", ".h5"))


def write_demos(
    out: str | Path,
    task_name: str,
    episodes: int,
    *,
    mode: str = "keys",
    seed: int = SEED_DEMOS,
    task_options: dict | None = None,
    progress: Callable[[int, int, int], None] | None = None,
    overwrite: bool = True,
) -> DemoStats:
    """Collect ``episodes`` successful demos and write them to ``out`` (HDF5, atomically:
    a temp file beside it, then a rename; missing folders are created). Everything is checked
    first, so a refused call collects nothing and writes nothing."""
    check_demo_args(
        out, task_name, episodes, mode=mode, seed=seed, task_options=task_options, overwrite=overwrite
    )
    eps, stats, task = collect_demos(
        task_name, episodes, mode=mode, seed=seed, task_options=task_options, progress=progress
    )
    env_args = dict(task.spec.env_kwargs)
    env_args.update({"task": task_name, "supervisor_mode": mode, "seed_start": seed})
    write_dataset(out, eps, env_args=env_args, obs_layout=task.spec.obs_layout, source=f"scripted:{mode}")
    task.close()
    return stats
