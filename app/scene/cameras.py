"""Camera poses: where a viser camera sits and looks, the distance that fits a set of points
into a pinhole picture, and setting a client's camera (or the initial one) to a pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from app.scene.meshes import SceneError

# ---------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraPose:
    """Where a viser camera sits and looks (world frame, z up)."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov: float | None = None  # vertical field of view in radians; None keeps the client's

    def __post_init__(self) -> None:
        p, t = np.asarray(self.position, float), np.asarray(self.look_at, float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(t))):
            raise SceneError(f"camera pose must be finite, got {self.position} -> {self.look_at}")
        if np.linalg.norm(p - t) < 1e-6:
            raise SceneError("camera position and look-at point must differ")


def fit_distance(
    target: np.ndarray, back: np.ndarray, fov: float, aspect: float, corners: np.ndarray, margin: float = 0.95
) -> float:
    """The smallest distance along ``back`` (unit vector, target -> camera) at which every
    corner projects inside ``margin`` of a pinhole picture (vertical ``fov``, ``aspect``)."""
    fwd = -back
    right = np.cross(fwd, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    half_h = np.tan(fov / 2.0)

    def fits(dist: float) -> bool:
        d = corners - (target + dist * back)
        z = d @ fwd
        if np.any(z <= 0.05):
            return False
        u = (d @ right) / (z * half_h * aspect)
        v = (d @ up) / (z * half_h)
        return bool(np.all(np.abs(u) <= margin) and np.all(np.abs(v) <= margin))

    lo, hi = 0.5, 50.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if fits(mid):
            hi = mid
        else:
            lo = mid
    return hi


def apply_camera(target: Any, pose: CameraPose) -> None:
    """Move a client's camera (``client.camera``) or set ``server.initial_camera`` to ``pose``.

    For a client camera, call inside ``client.atomic()`` if the change must land in one frame.
    """
    if hasattr(target, "up_direction"):  # viser.CameraHandle
        target.up_direction = pose.up
        target.position = pose.position  # moves look_at along with it ...
        target.look_at = pose.look_at  # ... so set look_at second
        if pose.fov is not None:
            target.fov = pose.fov
    elif hasattr(target, "up"):  # viser.InitialCameraConfig
        target.up = pose.up
        target.position = pose.position
        target.look_at = pose.look_at
        if pose.fov is not None:
            target.fov = pose.fov
    else:
        raise SceneError(f"cannot point {type(target).__name__} at a camera pose")
