"""Shared robosuite plumbing for the peg-insertion and block-stacking tasks.

Both tasks use a UR5e with robosuite's delta operational-space pose controller (kp 150,
0.05 m / 0.5 rad per unit action), ``control_freq`` 20 Hz, ``hard_reset=False`` (reset takes
a few ms and the MjModel stays the same object, so the browser scene is built once).
"""

from __future__ import annotations

import copy
import logging
import os
from typing import Any

import numpy as np

from thrifty_core.errors import ThriftyError
from thrifty_core.tasks.base import TaskSpec, to_robosuite_action, validate_action
from thrifty_core.tasks.fast_control import install_fast_control

# Proprioceptive part of the observation shared by both tasks (37 numbers).
PROPRIO_LAYOUT: tuple[tuple[str, int], ...] = (
    ("robot0_joint_pos_cos", 6),
    ("robot0_joint_pos_sin", 6),
    ("robot0_joint_vel", 6),
    ("robot0_eef_pos", 3),
    ("robot0_eef_quat", 4),
    ("robot0_gripper_qpos", 6),
    ("robot0_gripper_qvel", 6),
)

CONTROL_FREQ = 20.0
SETTLE_STEPS = 10
GRIPPER_OPEN = -1.0
PHYSICS_MODES = ("lite", "classic")
"""robosuite's ``lite_physics``: ``lite`` (True, robosuite 1.5.2's default for our envs:
mj_step1/mj_step2 per substep) or ``classic`` (False: mj_forward + mj_step per substep)."""
DEFAULT_PHYSICS = "lite"
GRIPPER_STATE_DIM = 2  # robosuite's ramped gripper command (see get_state)

_ROBOSUITE: Any = None


def import_robosuite() -> Any:
    """Import robosuite once, silencing its import-time warnings about optional extras.

    robosuite's logger prints to stderr while ``robosuite.macros`` is imported; we capture that
    burst, then point its handlers back at stderr at ERROR level so real errors still show.
    """
    global _ROBOSUITE
    if _ROBOSUITE is not None:
        return _ROBOSUITE
    import io
    import sys

    os.environ.setdefault("MUJOCO_GL", "egl")
    # its records would also reach the root logger's handlers (an app's logging.basicConfig)
    logging.getLogger("robosuite_logs").propagate = False
    saved, sys.stderr = sys.stderr, io.StringIO()
    try:
        import robosuite  # heavy import, done lazily
    finally:
        sys.stderr = saved
    lg = logging.getLogger("robosuite_logs")
    lg.setLevel(logging.ERROR)
    for handler in lg.handlers:
        if isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler):
            handler.setStream(sys.stderr)
    _ROBOSUITE = robosuite
    return robosuite


def ur5e_controller_config(action_scale: float = 1.0) -> dict[str, Any]:
    """UR5e OSC_POSE delta controller; ``action_scale`` multiplies metres/radians per unit."""
    if not np.isfinite(action_scale) or action_scale <= 0:
        raise ThriftyError(f"action scale must be a positive number, got {action_scale}")
    import_robosuite()
    from robosuite.controllers import load_composite_controller_config

    cfg = copy.deepcopy(load_composite_controller_config(robot="UR5e"))
    arm = cfg["body_parts"]["right"]
    arm["output_max"] = [float(v) * action_scale for v in arm["output_max"]]
    arm["output_min"] = [float(v) * action_scale for v in arm["output_min"]]
    return cfg


class RobosuiteTask:
    """A robosuite env behind the :class:`~thrifty_core.tasks.base.Task` protocol.

    Subclasses set ``ENV_NAME``, ``OBJECT_LAYOUT`` and ``HORIZON`` (and may override
    :meth:`_env_kwargs`).
    """

    ENV_NAME: str = ""
    TASK_NAME: str = ""
    OBJECT_LAYOUT: tuple[tuple[str, int], ...] = ()
    HORIZON: int = 175

    def __init__(
        self,
        *,
        action_scale: float = 1.0,
        noise_std: float = 0.0,
        horizon: int | None = None,
        settle_steps: int = SETTLE_STEPS,
        seed: int | None = None,
        physics: str = DEFAULT_PHYSICS,
        fast_control: bool = True,
    ) -> None:
        if physics not in PHYSICS_MODES:
            raise ThriftyError(f"physics must be {' or '.join(PHYSICS_MODES)}, got {physics!r}")
        if noise_std < 0 or not np.isfinite(noise_std):
            raise ThriftyError(f"noise std must be >= 0, got {noise_std}")
        horizon = self.HORIZON if horizon is None else int(horizon)
        if horizon < 1:
            raise ThriftyError(f"horizon must be >= 1, got {horizon}")
        if settle_steps < 0:
            raise ThriftyError(f"settle steps must be >= 0, got {settle_steps}")
        suite = import_robosuite()
        self.action_scale = float(action_scale)
        self.noise_std = float(noise_std)
        env_kwargs = dict(
            robots="UR5e",
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            ignore_done=True,
            control_freq=CONTROL_FREQ,
            hard_reset=False,
            lite_physics=physics == "lite",  # recorded in env_kwargs (datasets' env_args)
            **self._env_kwargs(),
        )
        self._env = suite.make(
            self.ENV_NAME, controller_configs=ur5e_controller_config(action_scale), **env_kwargs
        )
        # The same simulation bit for bit, ~1.5x the control steps/s (fast_control.py); where it
        # would not be exact (classic physics) robosuite's own controller runs.
        self.fast_control = False
        self.fast_control_reason = "off (fast_control=False)"
        if fast_control:
            self.fast_control, self.fast_control_reason = install_fast_control(self._env)
        layout = self.OBJECT_LAYOUT + PROPRIO_LAYOUT
        self.spec = TaskSpec(
            name=self.TASK_NAME,
            obs_dim=sum(w for _, w in layout),
            action_dim=5,
            horizon=horizon,
            settle_steps=settle_steps,
            control_freq=CONTROL_FREQ,
            obs_layout=layout,
            env_kwargs={
                "env_name": self.ENV_NAME,
                **{k: v for k, v in env_kwargs.items() if isinstance(v, (int, float, str, bool))},
                "action_scale": self.action_scale,
                "noise_std": self.noise_std,
                "horizon": horizon,
                "settle_steps": settle_steps,
            },
        )
        self.physics = physics
        self._noise_rng = np.random.default_rng(seed)
        self._t = 0
        self._gripper = GRIPPER_OPEN
        self._last_obs_dict: dict[str, np.ndarray] | None = None
        self.control_steps = 0  # control steps since construction (for benchmarks)

    # ----------------------------------------------------------------- hooks
    def _env_kwargs(self) -> dict[str, Any]:
        return {}

    # ------------------------------------------------------------ protocol
    @property
    def t(self) -> int:
        return self._t

    @property
    def model(self) -> Any:
        return self._env.sim.model._model

    @property
    def data(self) -> Any:
        return self._env.sim.data._data

    @property
    def env(self) -> Any:
        """The underlying robosuite environment (for tests and benchmarks)."""
        return self._env

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            # Every random draw in a robosuite 1.5 reset (object placement, joint noise) comes
            # from env.rng, which the samplers share by reference: reseed it in place.
            self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
            self._noise_rng = np.random.default_rng([seed, 7919])
        self._env.reset()
        self._gripper = GRIPPER_OPEN
        settle = np.zeros(7)
        settle[6] = GRIPPER_OPEN
        for _ in range(self.spec.settle_steps):
            self._control_step(settle)
        self._last_obs_dict = self._env._get_observations(force_update=True)
        self._t = 0
        return self._flat(self._last_obs_dict)

    def step(self, action: Any) -> tuple[np.ndarray, bool, bool, dict[str, Any]]:
        gen = self.step_substeps(action)
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                return stop.value

    def step_substeps(self, action: Any):
        """Generator form of :meth:`step`: yields after each control step, returns the result.

        Lets a caller interleave several robots at control-step granularity (the fleet does, to
        stream poses while an env step is in progress). ``list(...)`` exhausts it;
        ``StopIteration.value`` is the ``(obs, success, done, info)`` tuple.
        """
        a = validate_action(action)
        if self.noise_std > 0:
            a[:4] = np.clip(a[:4] + self._noise_rng.normal(0.0, self.noise_std, 4), -1.0, 1.0)
        self._gripper = float(a[4])
        obs = self._control_step(to_robosuite_action(a))
        yield
        hold = np.zeros(7)
        hold[6] = self._gripper
        for _ in range(self.spec.settle_steps):
            obs = self._control_step(hold)
            yield
        # robosuite's step() computes the object-to-gripper sensors from a pose cached one
        # substep earlier; recompute so the same sim state always gives the same observation
        # (step, reset and set_state agree, which exact replay relies on).
        obs = self._env._get_observations(force_update=True)
        self._last_obs_dict = obs
        self._t += 1
        success = self.is_success()
        done = success or self._t >= self.spec.horizon
        return self._flat(obs), success, done, {"t": self._t, "executed_action": a}

    def get_state(self) -> np.ndarray:
        """Flat state: MuJoCo's (time, qpos, qvel), then robosuite's ramped gripper command (2),
        then MuJoCo's ``qacc_warmstart`` (nv).

        The first ``1 + nq + nv`` numbers are robomimic's state layout. The rest make a restored
        state replay exactly: robosuite's Robotiq gripper ramps its command by 0.2 per control
        step (``gripper.current_action``, outside MuJoCo), and the stiff gripper linkage makes the
        solver's warm start visible in the gripper joints (1e-8 vs 1e0 rad/s mismatch without it).
        """
        sim_state = np.asarray(self._env.sim.get_state().flatten(), dtype=np.float64)
        grip = np.zeros(GRIPPER_STATE_DIM)
        cur = np.atleast_1d(np.asarray(self._gripper_model().current_action, dtype=np.float64))
        grip[: min(len(cur), GRIPPER_STATE_DIM)] = cur[:GRIPPER_STATE_DIM]
        return np.concatenate([sim_state, grip, np.asarray(self.data.qacc_warmstart, dtype=np.float64)])

    @property
    def sim_state_dim(self) -> int:
        """Width of the robomimic part of :meth:`get_state` (time, qpos, qvel)."""
        return 1 + self.model.nq + self.model.nv

    def set_state(self, state: np.ndarray, t: int = 0) -> np.ndarray:
        state = np.asarray(state, dtype=np.float64)
        expected = self.get_state().shape
        if state.shape != expected or not np.all(np.isfinite(state)):
            raise ThriftyError(f"state must be {expected[0]} finite numbers, got shape {state.shape}")
        n = self.sim_state_dim
        self._env.sim.set_state_from_flattened(state[:n])
        self._env.sim.forward()
        gripper = self._gripper_model()
        width = np.atleast_1d(gripper.current_action).shape[0]
        gripper.current_action = state[n : n + GRIPPER_STATE_DIM][:width].copy()
        self.data.qacc_warmstart[:] = state[n + GRIPPER_STATE_DIM :]
        self._t = int(t)
        self._last_obs_dict = self._env._get_observations(force_update=True)
        return self._flat(self._last_obs_dict)

    def _gripper_model(self) -> Any:
        robot = self._env.robots[0]
        return robot.gripper[robot.arms[0]]

    def is_success(self) -> bool:
        return bool(self._env._check_success())

    def observation_dict(self) -> dict[str, np.ndarray]:
        """The latest robosuite observation dict (keys as in :attr:`spec.obs_layout`)."""
        if self._last_obs_dict is None:
            self._last_obs_dict = self._env._get_observations(force_update=True)
        return self._last_obs_dict

    def close(self) -> None:
        try:
            self._env.close()
        except Exception:  # noqa: BLE001 - robosuite's close is best effort
            pass

    # ------------------------------------------------------------ internals
    def _control_step(self, action7: np.ndarray) -> dict[str, np.ndarray]:
        obs, _, _, _ = self._env.step(action7)
        self.control_steps += 1
        return obs

    def _flat(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate(
            [np.asarray(obs[key], dtype=np.float64).reshape(-1) for key, _ in self.spec.obs_layout]
        )
