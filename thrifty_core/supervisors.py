"""Scripted supervisors: stand-ins for the human expert (tests, headless runs, the browser bot).

A supervisor maps one observation vector to one 5-D action ``(dx, dy, dz, dyaw, gripper)`` in
``[-1, 1]`` (``gripper`` > 0 closes). It is *reactive*: every call re-derives the task phase from
the observation alone (object poses, end-effector pose, gripper joints, read by key through
``spec.obs_slices()``), so it can take over at whatever state a robot policy left, as the human
does in the user study. It keeps no memory between calls; ``reset()`` exists for the protocol.

Two modes:

* ``"continuous"``: proportional moves on all axes at once (clipped to ``[-1, 1]``).
* ``"keys"``: exactly one keyboard press per env step, as the paper's humans teleoperated:
  :meth:`RuleSupervisor.act_key` returns the key name (``w/s/a/d/r/f/c/v/space``; never None:
  the paper pauses the simulation until a key is pressed, so no zero-motion "no-op" label is
  ever recorded) and :meth:`act` returns the action that key gives through
  :class:`thrifty_core.keys.KeyboardTeleop` (translation +-1 on one axis, yaw +-0.45, gripper
  +-1 toggled by ``space``).

Both rule lists work in world units (metres, radians) and convert to action units with the
measured per-unit motion of the UR5e delta controller here (one env step = 1 command + 10
settle control steps): about 0.0125 m per unit of translation and 0.13 rad per unit of yaw
(saturating near 0.11-0.13 rad per step), times the task's ``action_scale``.

Frames, as measured in robosuite 1.5.2 (UR5e + Robotiq 85): the end-effector z axis points down,
the fingers close along the end-effector y axis, so the gripper's *heading* is the world angle
of its x axis, ``atan2(R[1,0], R[0,0])``; a positive yaw action increases that heading. The
gripper is symmetric, so headings are compared modulo pi (nut handle) or pi/2 (cubes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from thrifty_core.errors import ThriftyError, UnknownNameError
from thrifty_core.keys import (
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    KEY_MOTIONS,
    YAW_STEP,
    KeyboardTeleop,
    action_to_key,
)
from thrifty_core.tasks.base import TaskSpec

SUPERVISOR_MODES = ("continuous", "keys")


class SupervisorError(ThriftyError):
    """A supervisor given an observation or a task it cannot work with."""


@runtime_checkable
class Supervisor(Protocol):
    """Anything that can act as the supervisor pi_h: a scripted expert or a person."""

    def reset(self) -> None:
        """Start a new episode."""
        ...

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The 5-D action for observation ``obs`` (values in [-1, 1])."""
        ...


# --------------------------------------------------------------------------- controller facts
# Measured end-effector motion per unit action and env step at action_scale 1.0 (see module doc).
POS_PER_UNIT = 0.0125  # metres of translation per unit of a[0:3]
YAW_PER_UNIT = 0.13  # radians of heading change per unit of a[3] (small actions)
# The controller's goal offset per unit action (robosuite UR5e OSC output_max), times the scale.
CONTROLLER_POS_PER_UNIT = 0.05  # m
CONTROLLER_YAW_PER_UNIT = 0.5  # rad
# Caps on the commanded goal offset per env step. Large offsets (action_scale 2 with full
# actions) make the OSC tilt the gripper off vertical, and the 5-D action cannot undo a tilt
# (roll/pitch deltas are always 0), so the supervisor never asks for more than this.
MAX_POS_GOAL = 0.07  # m per env step (a full diagonal at action_scale 1)
MAX_YAW_GOAL = 0.3  # rad per env step (yaw action 0.6 at scale 1, 0.3 at scale 2)
# Proportional gains: fraction of the remaining error removed per env step (continuous mode).
# Below 1 to avoid overshoot from the arm's residual motion during the settle steps.
POS_GAIN = 0.8
YAW_GAIN = 0.8
# Keys mode: an axis gets a press only when the error is above this fraction of one press's
# motion (a press would otherwise overshoot by more than it corrects).
KEY_DEADBAND = 0.5
# Alignment tolerances are never tighter than this fraction of one press in keys mode, so a
# quantised supervisor can always satisfy them.
KEY_TOL_FRACTION = 0.55

# Gripper joint reading (Robotiq 85, first joint): -0.027 open, ~0.51 closed on nothing.
GRIPPER_CLOSED_QPOS = 0.1  # above this the fingers are closed or closing (on an object or not)


# --------------------------------------------------------------------------- geometry helpers
def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion in robosuite's (x, y, z, w) order."""
    x, y, z, w = (float(v) for v in q)
    n = x * x + y * y + z * z + w * w
    if n < 1e-12:
        return np.eye(3)
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


def heading(q: np.ndarray) -> float:
    """World yaw angle of a frame's x axis (quaternion xyzw)."""
    m = quat_xyzw_to_matrix(q)
    return math.atan2(m[1, 0], m[0, 0])


def tilt_degrees(q: np.ndarray) -> float:
    """Angle (deg) between a frame's z axis and straight down (the gripper's tilt)."""
    m = quat_xyzw_to_matrix(q)
    return math.degrees(math.acos(max(-1.0, min(1.0, -m[2, 2]))))


def xy_error(v: np.ndarray) -> float:
    """Largest per-axis xy error (m): what one-axis-at-a-time key presses can drive down."""
    return max(abs(float(v[0])), abs(float(v[1])))


def wrap(angle: float, period: float = 2 * math.pi) -> float:
    """``angle`` wrapped into [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


@dataclass(frozen=True)
class Decision:
    """What the rules want this step: a phase name, a world-frame move and a gripper command.

    ``move`` is the desired end-effector displacement (m) and ``turn`` the desired heading change
    (rad); the mode turns them into an action. ``gripper`` is +1 (close) or -1 (open).
    """

    phase: str
    move: tuple[float, float, float]
    turn: float
    gripper: float
    # Keys mode: press this axis (0-3) first when its error is above the deadband (None: the
    # axis with the largest error in presses).
    priority: int | None = None


# --------------------------------------------------------------------------- base class
class RuleSupervisor:
    """Shared machinery: observation slicing, tolerances, continuous vs key-press output.

    Subclasses implement :meth:`decide`, returning a :class:`Decision` from the observation.
    """

    TASK_NAME = ""
    REQUIRED_KEYS: tuple[str, ...] = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")

    def __init__(self, spec: TaskSpec, mode: str = "continuous", action_scale: float | None = None) -> None:
        if mode not in SUPERVISOR_MODES:
            raise UnknownNameError(
                f"unknown supervisor mode {mode!r}; choose one of: {', '.join(SUPERVISOR_MODES)}"
            )
        if not isinstance(spec, TaskSpec):
            raise SupervisorError(f"a supervisor needs a TaskSpec, got {type(spec).__name__}")
        if spec.action_dim != 5:
            raise SupervisorError(f"supervisors emit 5-D actions; task has {spec.action_dim}")
        self.spec = spec
        self.mode = mode
        self._slices = spec.obs_slices()
        missing = [k for k in self.REQUIRED_KEYS if k not in self._slices]
        if missing:
            raise SupervisorError(
                f"task {spec.name!r} observation lacks {', '.join(missing)} "
                f"needed by the {self.TASK_NAME} supervisor"
            )
        if action_scale is None:
            action_scale = float(spec.env_kwargs.get("action_scale", 1.0))
        if not (np.isfinite(action_scale) and action_scale > 0):
            raise SupervisorError(f"action scale must be a positive number, got {action_scale}")
        self.action_scale = float(action_scale)
        self.pos_step = POS_PER_UNIT * self.action_scale  # metres per unit action
        self.yaw_step = YAW_PER_UNIT * self.action_scale  # radians per unit action
        self.teleop = KeyboardTeleop()
        self.phase = "start"  # last decision's phase (for diagnostics and the UI)
        self.last_key: str | None = None

    # ------------------------------------------------------------------ tolerances
    def pos_tol(self, base: float) -> float:
        """Position tolerance: ``base`` metres, widened in keys mode to what one press allows."""
        if self.mode == "keys":
            return max(base, KEY_TOL_FRACTION * self.pos_step)
        return base

    def yaw_tol(self, base: float) -> float:
        if self.mode == "keys":
            return max(base, KEY_TOL_FRACTION * YAW_STEP * self.yaw_step)
        return base

    # ------------------------------------------------------------------ observation access
    def get(self, obs: np.ndarray, key: str) -> np.ndarray:
        return obs[self._slices[key]]

    def check_obs(self, obs: Any) -> np.ndarray:
        arr = np.asarray(obs, dtype=np.float64)
        if arr.shape != (self.spec.obs_dim,):
            raise SupervisorError(
                f"{self.TASK_NAME} supervisor needs an observation of shape "
                f"({self.spec.obs_dim},), got {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise SupervisorError("observation contains NaN or infinity")
        return arr

    def gripper_closed(self, obs: np.ndarray) -> bool:
        """Whether the fingers are closed (on an object or on nothing), from the joint reading."""
        return bool(self.get(obs, "robot0_gripper_qpos")[0] > GRIPPER_CLOSED_QPOS)

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        self.teleop.reset(GRIPPER_OPEN)
        self.phase = "start"
        self.last_key = None

    def decide(self, obs: np.ndarray) -> Decision:  # pragma: no cover - abstract
        raise NotImplementedError

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The supervisor's action for ``obs`` (continuous, or the action of one key press)."""
        if self.mode == "keys":
            return self.teleop.action(self.act_key(obs))
        return self.continuous_action(self.decide(self.check_obs(obs)))

    def continuous_action(self, d: Decision) -> np.ndarray:
        self.phase = d.phase
        a = np.zeros(5)
        a[:3] = np.clip(POS_GAIN * np.asarray(d.move) / self.pos_step, -1.0, 1.0)
        goal = float(np.linalg.norm(a[:3])) * CONTROLLER_POS_PER_UNIT * self.action_scale
        if goal > MAX_POS_GOAL:
            a[:3] *= MAX_POS_GOAL / goal
        yaw_cap = min(1.0, MAX_YAW_GOAL / (CONTROLLER_YAW_PER_UNIT * self.action_scale))
        a[3] = float(np.clip(YAW_GAIN * d.turn / self.yaw_step, -yaw_cap, yaw_cap))
        a[4] = GRIPPER_CLOSED if d.gripper > 0 else GRIPPER_OPEN
        return a

    def act_key(self, obs: np.ndarray) -> str:
        """The one key a keyboard user would press now (always a key).

        Syncs :attr:`teleop` to the gripper state seen in ``obs`` first, so ``space`` toggles the
        gripper the right way even after a robot policy left it in either state.

        In the paper's interface the simulation waits until a key is pressed, so a supervisor
        step is never a zero-motion label. When every error is inside the deadband (half a
        press) the rules still press the key along the largest remaining error (in presses);
        with no error at all (not seen in practice) the key is ``r``, one press up, the
        harmless move of every phase. (The old code returned None and recorded a no-op.)
        """
        obs = self.check_obs(obs)
        d = self.decide(obs)
        self.phase = d.phase
        self.teleop.reset(GRIPPER_CLOSED if self.gripper_closed(obs) else GRIPPER_OPEN)
        want = np.zeros(5)
        want[4] = GRIPPER_CLOSED if d.gripper > 0 else GRIPPER_OPEN
        # Errors in units of one key press; only axes a press would improve are candidates.
        presses = np.array([*(np.asarray(d.move) / self.pos_step), d.turn / (YAW_STEP * self.yaw_step)])
        idx = int(np.argmax(np.abs(presses)))
        if d.priority is not None and abs(presses[d.priority]) > KEY_DEADBAND:
            idx = d.priority
        # outside the deadband as before; inside it (where the old code pressed nothing) too,
        # since the paper's simulation waits for a key: a press along the largest error
        if presses[idx] != 0:
            _, value = next(v for v in KEY_MOTIONS.values() if v[0] == idx)
            want[idx] = math.copysign(abs(value), presses[idx])
        key = action_to_key(want, self.teleop.gripper) or "r"
        self.last_key = key
        return key


# --------------------------------------------------------------------------- peg insertion
# Geometry of robosuite 1.5.2 NutAssemblyRound (see docs/notes/supervisors.md for how measured).
PEG_XY = np.array([0.23, -0.10])  # round peg (body "peg2"), world frame
PEG_TOP_Z = 0.95  # cylinder radius 0.02, centre z 0.85, half-height 0.1
PEG_TABLE_Z = 0.82  # table top
NUT_HANDLE_OFFSET = 0.06  # handle site along the nut's x axis (round-nut.xml: handle_site)
NUT_HALF_THICKNESS = 0.01
PEG_ROBOSUITE_XY_TOL = 0.03  # robosuite's on_peg: |dx|, |dy| < 0.03 and z < table + 0.05

# Grasp: end-effector height above the handle centre when closing. The eef site sits ~1 cm below
# the finger pads' centres and the fingertips touch the table at eef z ~0.828.
PEG_GRASP_DZ = 0.0
PEG_HOVER_DZ = 0.06  # approach height above the handle before descending
PEG_APPROACH_XY_TOL = 0.015  # descend only when this close (m) over the handle ...
PEG_APPROACH_YAW_TOL = 0.15  # ... and this well aligned (rad)
PEG_GRASP_XY_TOL = 0.008  # close when within this (m) of the handle in xy ...
PEG_GRASP_Z_TOL = 0.006  # ... and this (m) of the grasp height
PEG_HOLD_XY = 0.03  # holding: fingers closed and the handle within this xy distance ...
PEG_HOLD_Z = 0.035  # ... and this z distance of the eef
PEG_CARRY_NUT_Z = 1.0  # nut centre height while carrying (its bottom clears the peg by 4 cm)
PEG_CARRY_MIN_CLEAR = 0.02  # sideways moves near the peg once the nut's bottom clears its top
PEG_CARRY_FREE_XY = 0.13  # nut this far (xy) from the peg may move sideways while still rising
PEG_LIFT_OFF_Z = 0.03  # ... once it is this far above its resting height
PEG_ALIGN_XY_TOL = 0.006  # lower onto the peg when the nut centre is this close (xy)
PEG_THREADED_XY = 0.014  # below the peg top, keep lowering while within this (xy)
PEG_LOWER_NUT_Z = 0.835  # lower the nut centre toward this height
PEG_PLACED_XY = 0.02  # nut counts as on the peg: within this xy of it ...
PEG_PLACED_NUT_Z = 0.86  # ... and its centre below this height -> release
PEG_RETREAT_DZ = 0.05  # after release, move up (success needs the gripper > 0.042 m away)


class PegSupervisor(RuleSupervisor):
    """Rule list for peg insertion (NutAssemblyRound, UR5e)."""

    TASK_NAME = "peg"
    REQUIRED_KEYS = RuleSupervisor.REQUIRED_KEYS + ("RoundNut_pos", "RoundNut_quat")

    def decide(self, obs: np.ndarray) -> Decision:
        p = self.get(obs, "robot0_eef_pos")
        g_head = heading(self.get(obs, "robot0_eef_quat"))
        nut = self.get(obs, "RoundNut_pos")
        nut_rot = quat_xyzw_to_matrix(self.get(obs, "RoundNut_quat"))
        handle = nut + nut_rot @ np.array([NUT_HANDLE_OFFSET, 0.0, 0.0])
        nut_head = math.atan2(nut_rot[1, 0], nut_rot[0, 0])
        closed = self.gripper_closed(obs)
        to_handle = handle - p
        holding = (
            closed
            and float(np.linalg.norm(to_handle[:2])) < PEG_HOLD_XY
            and abs(float(to_handle[2])) < PEG_HOLD_Z
        )
        nut_to_peg = PEG_XY - nut[:2]
        nut_peg_dist = float(np.linalg.norm(nut_to_peg))
        nut_peg_err = xy_error(nut_to_peg)

        # 1. Nut low around the peg: release, then move up and away.
        if nut_peg_dist < PEG_PLACED_XY and nut[2] < PEG_PLACED_NUT_Z:
            if closed:
                return Decision("release", (0.0, 0.0, 0.0), 0.0, GRIPPER_OPEN)
            return Decision("retreat", (0.0, 0.0, PEG_RETREAT_DZ), 0.0, GRIPPER_OPEN)

        # 2. Holding the nut: carry it above the peg, then lower it on.
        if holding:
            mx, my = float(nut_to_peg[0]), float(nut_to_peg[1])
            below_top = nut[2] - NUT_HALF_THICKNESS < PEG_TOP_Z
            threaded = below_top and nut_peg_dist < PEG_THREADED_XY
            aligned = nut_peg_err < self.pos_tol(PEG_ALIGN_XY_TOL)
            if threaded or (aligned and not below_top):
                dz = PEG_LOWER_NUT_Z - nut[2]
                return Decision("lower", (mx, my, dz), 0.0, GRIPPER_CLOSED)
            dz = PEG_CARRY_NUT_Z - nut[2]
            clear = nut[2] - NUT_HALF_THICKNESS > PEG_TOP_Z + PEG_CARRY_MIN_CLEAR
            if clear:
                return Decision("carry", (mx, my, dz), 0.0, GRIPPER_CLOSED)
            if nut_peg_dist > PEG_CARRY_FREE_XY and nut[2] > PEG_TABLE_Z + PEG_LIFT_OFF_Z:
                # Far from the peg: rise and move at once (keys: rise first).
                return Decision("lift", (mx, my, dz), 0.0, GRIPPER_CLOSED, priority=2)
            return Decision("lift", (0.0, 0.0, dz), 0.0, GRIPPER_CLOSED)

        # 3. Fingers closed on nothing (missed grasp, or a state left by a policy): open.
        if closed:
            return Decision("open", (0.0, 0.0, 0.0), 0.0, GRIPPER_OPEN)

        # 4. Approach the handle: align the fingers across it, hover above, descend, close.
        turn = wrap(nut_head - g_head, math.pi)
        xy_err = xy_error(to_handle)
        grasp_z = handle[2] + PEG_GRASP_DZ
        hover_z = handle[2] + PEG_HOVER_DZ
        mx, my = float(to_handle[0]), float(to_handle[1])
        if xy_err < self.pos_tol(PEG_APPROACH_XY_TOL) and abs(turn) < self.yaw_tol(PEG_APPROACH_YAW_TOL):
            dz = grasp_z - p[2]
            if (
                xy_err < self.pos_tol(PEG_GRASP_XY_TOL)
                and abs(dz) < self.pos_tol(PEG_GRASP_Z_TOL)
                and abs(turn) < self.yaw_tol(PEG_APPROACH_YAW_TOL)
            ):
                return Decision("grasp", (0.0, 0.0, 0.0), 0.0, GRIPPER_CLOSED)
            return Decision("descend", (mx, my, float(dz)), turn, GRIPPER_OPEN)
        if p[2] < hover_z - 0.02:
            # Too low to move sideways over the nut safely: rise first (yaw is harmless).
            return Decision("rise", (0.0, 0.0, float(hover_z - p[2])), turn, GRIPPER_OPEN)
        return Decision("approach", (mx, my, float(hover_z - p[2])), turn, GRIPPER_OPEN)


# --------------------------------------------------------------------------- block stacking
STACK_A_HALF = 0.02  # cube A (red) half size
STACK_B_HALF = 0.025  # cube B (green) half size
STACK_TABLE_Z = 0.80
STACK_GRASP_DZ = -0.005  # eef height relative to cube A's centre when closing
STACK_HOVER_DZ = 0.05
STACK_APPROACH_XY_TOL = 0.012
STACK_APPROACH_YAW_TOL = 0.15
STACK_GRASP_XY_TOL = 0.008
STACK_GRASP_Z_TOL = 0.006
STACK_HOLD_XY = 0.025
STACK_HOLD_Z = 0.03
STACK_CARRY_CLEAR = 0.03  # carry cube A's bottom this far above cube B's top
STACK_CARRY_MIN_CLEAR = 0.015  # sideways moves near B once A's bottom clears B's top by this
STACK_CARRY_FREE_XY = 0.10  # A this far (xy) from B may move sideways while still rising
STACK_ALIGN_XY_TOL = 0.006  # lower A onto B when this close (per axis, m)
STACK_LOWERING_XY = 0.012  # keep lowering while within this (per axis, m)
# Lower A's centre right to "resting on B" (B stops it), so the keys deadband around the target
# lies inside the placed tolerance and a key supervisor never ends up with nothing to press.
STACK_PLACE_DZ = 0.0
STACK_PLACED_XY = 0.02
STACK_PLACED_Z_TOL = 0.008
STACK_RETREAT_DZ = 0.05
STACK_NEAR_B = 0.11  # when B is this close, pick the finger axis that keeps the fingers off B


class StackSupervisor(RuleSupervisor):
    """Rule list for block stacking (Stack, UR5e): pick cube A, place it on cube B, release."""

    TASK_NAME = "stack"
    REQUIRED_KEYS = RuleSupervisor.REQUIRED_KEYS + (
        "cubeA_pos",
        "cubeA_quat",
        "cubeB_pos",
    )

    def _grasp_turn(self, g_head: float, a_head: float, a_xy: np.ndarray, b_xy: np.ndarray) -> float:
        """Heading change that aligns the fingers with cube A's faces (cubes: modulo pi/2)."""
        ab = b_xy - a_xy
        if float(np.linalg.norm(ab)) < STACK_NEAR_B:
            # Two distinct finger axes (modulo pi): take the one across the A->B line, so the
            # open fingers stay off cube B; this depends on the object poses only (stable).
            ab_head = math.atan2(ab[1], ab[0])
            best = max(
                (a_head, a_head + math.pi / 2),
                # fingers lie along the eef y axis, so heading along A->B puts them across it
                key=lambda h: abs(math.cos(h - ab_head)),
            )
            return wrap(best - g_head, math.pi)
        return wrap(a_head - g_head, math.pi / 2)

    def decide(self, obs: np.ndarray) -> Decision:
        p = self.get(obs, "robot0_eef_pos")
        g_head = heading(self.get(obs, "robot0_eef_quat"))
        a = self.get(obs, "cubeA_pos")
        b = self.get(obs, "cubeB_pos")
        a_head = heading(self.get(obs, "cubeA_quat"))
        closed = self.gripper_closed(obs)
        to_a = a - p
        holding = (
            closed and float(np.linalg.norm(to_a[:2])) < STACK_HOLD_XY and abs(float(to_a[2])) < STACK_HOLD_Z
        )
        rest_z = b[2] + STACK_B_HALF + STACK_A_HALF  # A's centre when resting on B
        a_to_b = b[:2] - a[:2]
        ab_dist = float(np.linalg.norm(a_to_b))

        # 1. A resting on B: release, then move up.
        if ab_dist < STACK_PLACED_XY and abs(a[2] - rest_z) < self.pos_tol(STACK_PLACED_Z_TOL):
            if closed:
                return Decision("release", (0.0, 0.0, 0.0), 0.0, GRIPPER_OPEN)
            return Decision("retreat", (0.0, 0.0, STACK_RETREAT_DZ), 0.0, GRIPPER_OPEN)

        # 2. Holding A: carry it above B, then lower it on.
        if holding:
            mx, my = float(a_to_b[0]), float(a_to_b[1])
            carry_z = rest_z + STACK_CARRY_CLEAR
            b_top = b[2] + STACK_B_HALF
            clear = a[2] - STACK_A_HALF > b_top + STACK_CARRY_MIN_CLEAR
            ab_err = xy_error(a_to_b)
            aligned = ab_err < self.pos_tol(STACK_ALIGN_XY_TOL)
            settling = ab_err < self.pos_tol(STACK_LOWERING_XY) and a[2] > rest_z - 0.005
            if (aligned and clear) or (settling and not clear):
                dz = rest_z + STACK_PLACE_DZ - a[2]
                return Decision("lower", (mx, my, float(dz)), 0.0, GRIPPER_CLOSED)
            dz = float(carry_z - a[2])
            if clear:
                return Decision("carry", (mx, my, dz), 0.0, GRIPPER_CLOSED)
            if ab_dist > STACK_CARRY_FREE_XY and a[2] > STACK_TABLE_Z + STACK_A_HALF + 0.02:
                return Decision("lift", (mx, my, dz), 0.0, GRIPPER_CLOSED, priority=2)
            return Decision("lift", (0.0, 0.0, dz), 0.0, GRIPPER_CLOSED)

        # 3. Fingers closed on nothing: open.
        if closed:
            return Decision("open", (0.0, 0.0, 0.0), 0.0, GRIPPER_OPEN)

        # 4. Approach A: align, hover, descend, close.
        turn = self._grasp_turn(g_head, a_head, a[:2], b[:2])
        xy_err = xy_error(to_a)
        grasp_z = a[2] + STACK_GRASP_DZ
        hover_z = a[2] + STACK_HOVER_DZ
        mx, my = float(to_a[0]), float(to_a[1])
        if xy_err < self.pos_tol(STACK_APPROACH_XY_TOL) and abs(turn) < self.yaw_tol(STACK_APPROACH_YAW_TOL):
            dz = grasp_z - p[2]
            if xy_err < self.pos_tol(STACK_GRASP_XY_TOL) and abs(dz) < self.pos_tol(STACK_GRASP_Z_TOL):
                return Decision("grasp", (0.0, 0.0, 0.0), 0.0, GRIPPER_CLOSED)
            return Decision("descend", (mx, my, float(dz)), turn, GRIPPER_OPEN)
        if p[2] < hover_z - 0.02:
            return Decision("rise", (0.0, 0.0, float(hover_z - p[2])), turn, GRIPPER_OPEN)
        return Decision("approach", (mx, my, float(hover_z - p[2])), turn, GRIPPER_OPEN)


# --------------------------------------------------------------------------- factory
_SUPERVISORS: dict[str, type[RuleSupervisor]] = {"peg": PegSupervisor, "stack": StackSupervisor}


def make_supervisor(
    task_name_or_spec: str | TaskSpec | Any, mode: str = "continuous", **opts: Any
) -> RuleSupervisor:
    """A scripted supervisor for a task.

    ``task_name_or_spec``: a :class:`TaskSpec`, or a task object with a ``spec``, or the name
    ``"peg"`` / ``"stack"`` (then the default spec layout is built without creating an env).
    ``mode``: ``"continuous"`` or ``"keys"``. ``opts``: ``action_scale`` (default: the spec's).
    """
    spec = task_name_or_spec
    if isinstance(spec, str):
        spec = default_spec(spec)
    elif not isinstance(spec, TaskSpec) and isinstance(getattr(spec, "spec", None), TaskSpec):
        spec = spec.spec
    if not isinstance(spec, TaskSpec):
        raise SupervisorError(
            f"make_supervisor needs a task name, TaskSpec or task, got {type(spec).__name__}"
        )
    cls = _SUPERVISORS.get(spec.name)
    if cls is None:
        raise UnknownNameError(
            f"no scripted supervisor for task {spec.name!r}; choose one of: {', '.join(_SUPERVISORS)}"
        )
    unknown = set(opts) - {"action_scale"}
    if unknown:
        raise SupervisorError(f"unknown supervisor option(s): {', '.join(sorted(unknown))}")
    return cls(spec, mode=mode, **opts)


def default_spec(name: str, action_scale: float = 1.0) -> TaskSpec:
    """The task's :class:`TaskSpec` without building a robosuite env (layouts are static)."""
    from thrifty_core.tasks.peg import PegInsertionTask
    from thrifty_core.tasks.robosuite_task import CONTROL_FREQ, PROPRIO_LAYOUT, SETTLE_STEPS
    from thrifty_core.tasks.stack import BlockStackingTask

    cls: type[PegInsertionTask] | type[BlockStackingTask]
    if name == "peg":
        cls = PegInsertionTask
    elif name == "stack":
        cls = BlockStackingTask
    else:
        raise UnknownNameError(
            f"no scripted supervisor for task {name!r}; choose one of: {', '.join(_SUPERVISORS)}"
        )
    layout = cls.OBJECT_LAYOUT + PROPRIO_LAYOUT
    return TaskSpec(
        name=cls.TASK_NAME,
        obs_dim=sum(w for _, w in layout),
        action_dim=5,
        horizon=cls.HORIZON,
        settle_steps=SETTLE_STEPS,
        control_freq=CONTROL_FREQ,
        obs_layout=layout,
        env_kwargs={"action_scale": float(action_scale)},
    )


__all__ = [
    "SUPERVISOR_MODES",
    "Decision",
    "PegSupervisor",
    "RuleSupervisor",
    "StackSupervisor",
    "Supervisor",
    "SupervisorError",
    "default_spec",
    "heading",
    "make_supervisor",
    "quat_xyzw_to_matrix",
    "tilt_degrees",
    "wrap",
]
