"""The paper's keyboard teleoperation map, shared by the app, the bot and simulated humans.

========  ==========================  =============================
key       action                      5-D action component
========  ==========================  =============================
``w/s``   move -x / +x                ``a[0] = -1 / +1``
``a/d``   move -y / +y                ``a[1] = -1 / +1``
``r/f``   move +z / -z                ``a[2] = +1 / -1``
``c/v``   yaw - / +                   ``a[3] = -0.45 / +0.45``
``space`` toggle the gripper          ``a[4]`` flips between -1 (open) and +1 (closed)
========  ==========================  =============================

One key press is one env step: the action carries exactly one motion component (or none, for
``space``) and the current gripper state. Seen from the front camera (looking along -x),
``w`` moves the gripper away from the viewer.

Nothing here knows about browsers: the app translates browser ``KeyboardEvent.key`` values
with :func:`normalize_key` and feeds them to a :class:`KeyboardTeleop`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from thrifty_core.errors import ThriftyError

YAW_STEP = 0.45
GRIPPER_OPEN = -1.0
GRIPPER_CLOSED = 1.0

# key -> (action index, value); "space" is handled separately (toggle).
KEY_MOTIONS: dict[str, tuple[int, float]] = {
    "w": (0, -1.0),
    "s": (0, 1.0),
    "a": (1, -1.0),
    "d": (1, 1.0),
    "r": (2, 1.0),
    "f": (2, -1.0),
    "c": (3, -YAW_STEP),
    "v": (3, YAW_STEP),
}
TELEOP_KEYS: tuple[str, ...] = (*KEY_MOTIONS.keys(), "space")

KEY_HELP: tuple[tuple[str, str], ...] = (
    ("W / S", "move away / toward you (-x / +x)"),
    ("A / D", "move left / right (-y / +y)"),
    ("R / F", "move up / down (+z / -z)"),
    ("C / V", "rotate gripper (yaw - / +)"),
    ("Space", "open / close gripper"),
)


class UnknownKeyError(ThriftyError):
    """A key that is not part of the teleop map."""


def normalize_key(key: str) -> str | None:
    """Map a browser ``KeyboardEvent.key`` (or a plain name) to a teleop key, else None."""
    if not isinstance(key, str) or len(key) > 16:
        return None
    k = key.lower()
    if k in (" ", "space", "spacebar"):
        return "space"
    return k if k in KEY_MOTIONS else None


@dataclass
class KeyboardTeleop:
    """Turns key presses into 5-D actions, remembering the toggled gripper state."""

    gripper: float = GRIPPER_OPEN

    def reset(self, gripper: float = GRIPPER_OPEN) -> None:
        self.gripper = GRIPPER_CLOSED if gripper > 0 else GRIPPER_OPEN

    def action(self, key: str) -> np.ndarray:
        """The action for one press of ``key`` (after :func:`normalize_key`)."""
        k = normalize_key(key)
        if k is None:
            raise UnknownKeyError(f"unknown teleop key {key!r}; keys are {', '.join(TELEOP_KEYS)}")
        a = np.zeros(5)
        if k == "space":
            self.gripper = GRIPPER_OPEN if self.gripper > 0 else GRIPPER_CLOSED
        else:
            idx, val = KEY_MOTIONS[k]
            a[idx] = val
        a[4] = self.gripper
        return a


def action_to_key(action: np.ndarray, gripper_state: float) -> str | None:
    """The single key press that best realises ``action`` from ``gripper_state``.

    A gripper command that differs in sign from the current state wins (``space``); otherwise the
    motion component with the largest magnitude relative to its key step (1 for translation,
    0.45 for yaw). Returns None when the action asks for no motion and no gripper change.
    """
    a = np.asarray(action, dtype=np.float64)
    want_closed = a[4] > 0
    if want_closed != (gripper_state > 0):
        return "space"
    scaled = np.abs(a[:4]) / np.array([1.0, 1.0, 1.0, YAW_STEP])
    idx = int(np.argmax(scaled))
    if scaled[idx] < 1e-9:
        return None
    sign = 1.0 if a[idx] > 0 else -1.0
    for key, (i, val) in KEY_MOTIONS.items():
        if i == idx and np.sign(val) == sign:
            return key
    return None  # pragma: no cover - every (index, sign) pair has a key
