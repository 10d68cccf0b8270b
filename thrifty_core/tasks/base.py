"""The task interface every other part of thrifty-study uses.

A *task* is one robot in one scene: reset it, step it with a 5-D action, save and restore its
simulator state, and read its MuJoCo model and data for the browser viewer. The learning core,
the scripted supervisors, the fleet runner, the datasets and the app all speak only this
protocol, so a fake task (see ``tests/``) can stand in for robosuite wherever speed matters.

Action convention (all tasks): ``(dx, dy, dz, dyaw, gripper)`` in ``[-1, 1]``; ``gripper`` > 0
closes, < 0 opens (robosuite's convention).

One *env step* is one command followed by ``settle_steps`` control steps that hold the gripper
command and command zero motion, so the arm comes to rest before the next decision (the paper's
"10 simulator steps abstracted into one environment step").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from thrifty_core.errors import InvalidActionError

ACTION_DIM = 5
ACTION_LOW = -1.0
ACTION_HIGH = 1.0
# Actions may exceed the box by this much (float round-off) and are then clipped.
ACTION_TOLERANCE = 1e-6


@dataclass(frozen=True)
class TaskSpec:
    """Static facts about a task, for datasets, policies and documentation."""

    name: str
    obs_dim: int
    action_dim: int
    horizon: int
    settle_steps: int
    control_freq: float
    # (key, width) pairs in observation order: obs[offset:offset+width] == robosuite obs[key]
    obs_layout: tuple[tuple[str, int], ...]
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def obs_slices(self) -> dict[str, slice]:
        """Map each robosuite observation key to its slice of the flat observation."""
        out: dict[str, slice] = {}
        start = 0
        for key, width in self.obs_layout:
            out[key] = slice(start, start + width)
            start += width
        return out

    @property
    def env_step_seconds(self) -> float:
        """Simulated seconds one env step covers (command + settle control steps)."""
        return (1 + self.settle_steps) / self.control_freq


@runtime_checkable
class Task(Protocol):
    """One robot in one scene, stepped with 5-D actions.

    Implementations: :class:`thrifty_core.tasks.peg.PegInsertionTask`,
    :class:`thrifty_core.tasks.stack.BlockStackingTask`, and fakes in the tests.
    """

    spec: TaskSpec

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start a new episode (deterministic for a given seed) and return the observation."""
        ...

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool, bool, dict[str, Any]]:
        """Execute one env step. Returns ``(obs, success, done, info)``.

        ``done`` is true on success or when the horizon is reached. ``info`` holds at least
        ``t`` (env steps taken this episode) and ``executed_action`` (after noise and clipping).
        """
        ...

    def get_state(self) -> np.ndarray:
        """Flat simulator state (robomimic layout: time, qpos, qvel)."""
        ...

    def set_state(self, state: np.ndarray, t: int = 0) -> np.ndarray:
        """Restore a state from :meth:`get_state` (and the episode step counter); return obs."""
        ...

    def is_success(self) -> bool:
        """The task's success check on the current simulator state."""
        ...

    @property
    def t(self) -> int:
        """Env steps taken in the current episode."""
        ...

    @property
    def model(self) -> Any:
        """The raw ``mujoco.MjModel`` (read only; the same object across resets)."""
        ...

    @property
    def data(self) -> Any:
        """The raw ``mujoco.MjData`` (read only: the task is its only writer)."""
        ...

    def close(self) -> None: ...


def validate_action(action: Any, dim: int = ACTION_DIM) -> np.ndarray:
    """Return ``action`` as a float64 array of shape ``(dim,)`` or raise InvalidActionError.

    Rejects the wrong shape, NaN/inf, and values outside [-1, 1] by more than round-off.
    """
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidActionError(f"action must be {dim} numbers, got {action!r}") from exc
    if arr.shape != (dim,):
        raise InvalidActionError(f"action must have shape ({dim},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidActionError(f"action contains NaN or infinity: {arr.tolist()}")
    worst = float(np.max(np.abs(arr)))
    if worst > ACTION_HIGH + ACTION_TOLERANCE:
        raise InvalidActionError(
            f"action values must lie in [-1, 1], got {arr.tolist()} (max |a| = {worst:.4g})"
        )
    return np.clip(arr, ACTION_LOW, ACTION_HIGH)


def to_robosuite_action(action5: np.ndarray) -> np.ndarray:
    """Map (dx, dy, dz, dyaw, gripper) to robosuite's OSC_POSE 7-D (dx, dy, dz, 0, 0, dyaw, g)."""
    a = np.asarray(action5, dtype=np.float64)
    return np.array([a[0], a[1], a[2], 0.0, 0.0, a[3], a[4]], dtype=np.float64)
