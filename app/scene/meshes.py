"""Mesh preparation (pure numpy): quaternions, welding duplicate vertices, simplifying big meshes
by vertex clustering, and the primitive shapes MuJoCo draws (box, cylinder, sphere, capsule).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from thrifty_core.errors import ThriftyError

Rgb = tuple[int, int, int]


class SceneError(ThriftyError):
    """A model or argument the viewer cannot show."""


# ---------------------------------------------------------------------------------------------
# Mesh helpers (pure numpy)
# ---------------------------------------------------------------------------------------------


def quat_to_matrix(wxyz: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _as_mesh(vertices: Any, faces: Any) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise SceneError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise SceneError(f"faces must have shape (F, 3), got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise SceneError(f"faces index vertices outside 0..{len(v) - 1}")
    return v, f


def _drop_degenerate_and_duplicate_faces(f: np.ndarray) -> np.ndarray:
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    if len(f) == 0:
        return f
    # Faces with the same vertex set (either winding) are duplicates: keep the first.
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return f[np.sort(first)]


def _compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices no face uses and renumber."""
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return v[used], remap[f]


def merge_duplicate_vertices(vertices: Any, faces: Any, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Weld vertices closer than ``tol`` (grid-rounded), drop degenerate faces and unused vertices.

    MuJoCo keeps one vertex per face corner for meshes with normals; welding them shares corners
    so the browser computes smooth normals and receives ~3x fewer vertices.
    """
    v, f = _as_mesh(vertices, faces)
    if len(v) == 0 or len(f) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    keys = np.round(v / tol).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    merged_v = v[first]
    merged_f = _drop_degenerate_and_duplicate_faces(inverse[f])
    return _compact(merged_v, merged_f)


def _cluster_once(v: np.ndarray, f: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    lo = v.min(axis=0)
    cells = np.floor((v - lo) / cell).astype(np.int64)
    dims = cells.max(axis=0) + 1
    linear = cells[:, 0] + dims[0] * (cells[:, 1] + dims[1] * cells[:, 2])
    uniq, inverse = np.unique(linear, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)
    centroids = np.zeros((len(uniq), 3))
    for axis in range(3):
        centroids[:, axis] = np.bincount(inverse, weights=v[:, axis], minlength=len(uniq))
    centroids /= counts[:, None]
    new_f = _drop_degenerate_and_duplicate_faces(inverse[f])
    if len(new_f) == 0:
        return centroids[:0], new_f
    return _compact(centroids, new_f)


def decimate_vertex_clustering(
    vertices: Any, faces: Any, target_faces: int, *, iterations: int = 14
) -> tuple[np.ndarray, np.ndarray]:
    """Simplify a mesh to about ``target_faces`` faces by vertex clustering.

    Vertices are snapped to a uniform grid and each occupied cell becomes one vertex (the mean of
    its members); faces that collapse are dropped. The cell size is found by bisection on a log
    scale so the result has at most ``target_faces`` faces and as close to it as the grid allows.
    Returns the input (welded) unchanged when it already has no more than ``target_faces`` faces.
    """
    v, f = merge_duplicate_vertices(vertices, faces)
    if target_faces < 1:
        raise SceneError(f"target_faces must be >= 1, got {target_faces}")
    if len(f) <= target_faces:
        return v, f
    extent = float(np.max(v.max(axis=0) - v.min(axis=0)))
    if extent <= 0:
        return v, f
    lo_cell, hi_cell = extent * 1e-5, extent  # lo: too many faces, hi: too few
    best: tuple[np.ndarray, np.ndarray] | None = None
    for _ in range(iterations):
        cell = float(np.sqrt(lo_cell * hi_cell))
        cv, cf = _cluster_once(v, f, cell)
        if len(cf) > target_faces:
            lo_cell = cell
        else:
            hi_cell = cell
            if best is None or len(cf) > len(best[1]):
                best = (cv, cf)
            if len(cf) >= 0.85 * target_faces:
                break
    if best is None or len(best[1]) == 0:
        best = _cluster_once(v, f, hi_cell)
    return best


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces of a convex, origin-centred mesh wound counter-clockwise seen from outside."""
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64).copy()
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), (a + b + c) / 3.0) < 0
    f[inward] = f[inward][:, ::-1]
    return f


def box_mesh(half_sizes: Any) -> tuple[np.ndarray, np.ndarray]:
    """A box with 24 vertices (4 per side) so the browser shades each side flat."""
    half = np.asarray([float(s) for s in half_sizes], dtype=np.float64)
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    for axis in range(3):
        u, w = [a for a in range(3) if a != axis]
        for sign in (-1.0, 1.0):
            base = len(verts)
            for cu, cw in ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)):
                p = [0.0, 0.0, 0.0]
                p[axis], p[u], p[w] = sign, cu, cw
                verts.append(p)
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    v = np.array(verts) * half
    return v, orient_outward(v, np.array(faces, dtype=np.int64))


def cylinder_mesh(radius: float, half_length: float, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A z-axis cylinder: smooth side, flat caps (caps get their own vertex rings)."""
    n = int(segments)
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], axis=1)
    bottom = np.column_stack([ring, np.full(n, -half_length)])
    top = np.column_stack([ring, np.full(n, half_length)])
    # side: vertices 0..n-1 bottom, n..2n-1 top
    side_v = np.vstack([bottom, top])
    i = np.arange(n)
    j = (i + 1) % n
    side_f = np.vstack([np.column_stack([i, j, n + j]), np.column_stack([i, n + j, n + i])])
    # caps: separate rings plus centres
    base = 2 * n
    cap_v = np.vstack([bottom, top, [[0, 0, -half_length], [0, 0, half_length]]])
    cb, ct = base + 2 * n, base + 2 * n + 1
    bottom_f = np.column_stack([np.full(n, cb), base + j, base + i])
    top_f = np.column_stack([np.full(n, ct), base + n + i, base + n + j])
    v = np.vstack([side_v, cap_v])
    f = np.vstack([side_f, bottom_f, top_f]).astype(np.int64)
    return v, orient_outward(v, f)


def sphere_mesh(radius: float, subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere of the given radius."""
    t = (1.0 + 5**0.5) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )  # fmt: skip
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )  # fmt: skip
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(int(subdivisions)):
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        edges = np.sort(np.vstack([np.column_stack([a, b]), np.column_stack([b, c]),
                                   np.column_stack([c, a])]), axis=1)  # fmt: skip
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(f)
        ab, bc, ca = inv[:m] + len(v), inv[m : 2 * m] + len(v), inv[2 * m :] + len(v)
        v = np.vstack([v, mid])
        f = np.vstack([np.column_stack([a, ab, ca]), np.column_stack([b, bc, ab]),
                       np.column_stack([c, ca, bc]), np.column_stack([ab, bc, ca])])  # fmt: skip
    return v * float(radius), orient_outward(v, f)


def capsule_mesh(radius: float, half_length: float, subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """A z-axis capsule: an icosphere split at its equator and stretched by ``half_length``."""
    v, f = sphere_mesh(radius, subdivisions)
    v = v.copy()
    v[:, 2] += np.where(v[:, 2] >= 0, half_length, -half_length)
    return v, f
