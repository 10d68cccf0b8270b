"""Stream MuJoCo robots into a viser scene: build the meshes once, then move body frames.

Layout of the scene tree (robot ``i`` of a :class:`FleetScene`)::

    /robots/r{i}                 root frame, offset so the robots stand side by side along +y
    /robots/r{i}/b{body}         one frame per body that carries visible geoms (world pose)
    /robots/r{i}/b{body}/m{k}    meshes: the body's visual geoms, merged by colour
    /robots/r{i}/label           "Robot i+1" text above the robot (text set by the app)
    /robots/r{i}/status          a thin plate along the table's front edge (colour set by the app)

Geometry comes from the compiled ``mujoco.MjModel``: visual geoms (robosuite puts them in group
1; collision geoms are group 0, targets group 2) minus planes and the arena walls, which would
hide the view. Mesh geoms use ``model.mesh_vert``/``mesh_face`` with duplicate vertices merged
and meshes over ``max_faces`` faces simplified by vertex clustering; boxes, cylinders, spheres,
capsules and ellipsoids are generated here. Colours follow MuJoCo's rule (a material wins unless
the geom sets its own rgba) and textured materials use the texture's mean colour.

``update(data)`` copies ``data.xpos`` / ``data.xquat`` (already wxyz) of the moving bodies into
the frames; bodies welded to the world are sent once. Everything here runs in the caller's
thread; :meth:`FleetScene.update` wraps the messages of all robots in one ``server.atomic()``.

Seen from the default camera (in front, at +x, looking toward -x) robot 1 is on the left, the
key ``w`` (-x) moves the gripper away from the viewer and ``a`` (-y) to the viewer's left.
"""

from __future__ import annotations

import hashlib
import re
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from thrifty_core.errors import ThriftyError

# mujoco.mjtGeom values (stable across MuJoCo 2.x/3.x); kept numeric so that the mesh helpers
# below work without importing mujoco.
GEOM_PLANE = 0
GEOM_HFIELD = 1
GEOM_SPHERE = 2
GEOM_CAPSULE = 3
GEOM_ELLIPSOID = 4
GEOM_CYLINDER = 5
GEOM_BOX = 6
GEOM_MESH = 7

_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)

Rgb = tuple[int, int, int]


class SceneError(ThriftyError):
    """A model or argument the viewer cannot show."""


# ---------------------------------------------------------------------------------------------
# Options and statistics
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneOptions:
    """What to draw and how much detail to send.

    ``color_overrides`` maps a regular expression (matched with ``re.search`` against
    ``"<body name>/<geom name>"``) to an RGB colour; the first match wins.
    """

    geom_groups: tuple[int, ...] = (1,)
    # Geoms whose "<body>/<geom>" name matches one of these are skipped (robosuite's arena).
    exclude_patterns: tuple[str, ...] = (r"(^|/)floor", r"wall")
    max_faces: int = 2000  # meshes with more faces than this are simplified ...
    decimate_ratio: float = 0.1  # ... to about this fraction of their faces
    min_faces: int = 200  # never simplify below this many faces
    cylinder_segments: int = 24
    sphere_subdivisions: int = 2
    # Bodies farther than this from their robot's world origin are hidden (robosuite parks the
    # unused square nut at (10, 10, 9)).
    cull_radius: float = 4.0
    color_overrides: tuple[tuple[str, Rgb], ...] = ()
    # Brighten colours a little: viser's lighting is dimmer than MuJoCo's headlight.
    gamma: float = 0.85
    min_brightness: int = 40  # lift near-black parts so the gripper stays visible

    def __post_init__(self) -> None:
        if self.max_faces < 4:
            raise SceneError(f"max_faces must be >= 4, got {self.max_faces}")
        if not 0.0 < self.decimate_ratio <= 1.0:
            raise SceneError(f"decimate_ratio must lie in (0, 1], got {self.decimate_ratio}")
        if self.cylinder_segments < 3:
            raise SceneError(f"cylinder_segments must be >= 3, got {self.cylinder_segments}")
        if not self.cull_radius > 0:
            raise SceneError(f"cull_radius must be positive, got {self.cull_radius}")
        for pattern in self.exclude_patterns:
            _compile(pattern, "exclude pattern")
        for pattern, _ in self.color_overrides:
            _compile(pattern, "colour override pattern")


def _compile(pattern: str, what: str) -> re.Pattern[str]:
    try:
        return re.compile(pattern)
    except re.error as exc:
        raise SceneError(f"bad {what} {pattern!r}: {exc}") from exc


# Peg task: make the nut and the pegs easy to tell apart from the steel/grey robot and table.
PEG_TASK_COLORS: tuple[tuple[str, Rgb], ...] = (
    (r"^RoundNut", (222, 120, 40)),  # the nut to move: orange
    (r"^peg2/", (70, 110, 200)),  # the round peg (the target): blue
    (r"^peg1/", (160, 140, 90)),  # the square peg: brass
    (r"^table/table_visual", (236, 232, 222)),
    (r"^table/", (150, 150, 155)),  # legs
)


@dataclass
class SceneStats:
    """Geometry sent for one robot scene."""

    geoms: int = 0  # visual geoms drawn
    meshes: int = 0  # viser mesh nodes (geoms merged by body and colour)
    bodies: int = 0  # body frames
    moving_bodies: int = 0  # frames updated on every update()
    vertices_raw: int = 0  # vertices in the model's visual geoms (mesh_vert + primitives)
    faces_raw: int = 0
    vertices_sent: int = 0  # after merging duplicates and decimation
    faces_sent: int = 0
    build_seconds: float = 0.0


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


# ---------------------------------------------------------------------------------------------
# Reading the model
# ---------------------------------------------------------------------------------------------


@dataclass
class MeshPart:
    """One viser mesh: geometry in its body's frame and a colour."""

    vertices: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, 3) uint32
    color: Rgb
    opacity: float | None
    geom_ids: tuple[int, ...]
    # Drawn double-sided: vertex clustering can flip or open a few thin faces.
    double_sided: bool = False


@dataclass
class BodyMeshes:
    body_id: int
    name: str
    static: bool  # welded to the world: its pose never changes
    parts: list[MeshPart] = field(default_factory=list)


def _name(model: Any, objtype: str, idx: int) -> str:
    import mujoco

    name = mujoco.mj_id2name(model, getattr(mujoco.mjtObj, objtype), int(idx))
    return name or ""


def _texture_mean_rgb(model: Any, tex_id: int) -> np.ndarray:
    adr = int(model.tex_adr[tex_id])
    n = int(model.tex_width[tex_id]) * int(model.tex_height[tex_id])
    c = int(model.tex_nchannel[tex_id])
    px = np.asarray(model.tex_data[adr : adr + n * c]).reshape(-1, c)
    rgb = px[:, :3].astype(np.float64).mean(axis=0) / 255.0
    return rgb


def geom_rgba(model: Any, geom_id: int) -> np.ndarray:
    """The colour MuJoCo draws a geom with (RGBA in 0..1).

    A geom's own rgba wins when it differs from the default (0.5, 0.5, 0.5, 1); otherwise its
    material's rgba, multiplied by the mean colour of the material's texture if it has one.
    """
    rgba = np.asarray(model.geom_rgba[geom_id], dtype=np.float64).copy()
    mat = int(model.geom_matid[geom_id])
    if mat < 0 or not np.allclose(rgba, _DEFAULT_GEOM_RGBA, atol=1e-4):
        return rgba
    rgba = np.asarray(model.mat_rgba[mat], dtype=np.float64).copy()
    tex_ids = np.atleast_1d(np.asarray(model.mat_texid[mat]))
    tex_ids = tex_ids[tex_ids >= 0]
    if len(tex_ids):
        rgba[:3] *= _texture_mean_rgb(model, int(tex_ids[0]))
    return rgba


def _to_rgb(rgba: np.ndarray, options: SceneOptions) -> Rgb:
    rgb = np.clip(rgba[:3], 0.0, 1.0) ** options.gamma * 255.0
    rgb = np.maximum(rgb, options.min_brightness)
    return (int(round(rgb[0])), int(round(rgb[1])), int(round(rgb[2])))


_MESH_CACHE: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
_MESH_CACHE_LOCK = threading.Lock()


def _model_mesh(model: Any, mesh_id: int, options: SceneOptions) -> tuple[np.ndarray, np.ndarray]:
    """Welded (and, if big, decimated) vertices/faces of one model mesh, in the mesh frame.

    Cached by content hash: N copies of the same robot model decimate each mesh once.
    """
    vadr, vnum = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
    fadr, fnum = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
    verts = np.asarray(model.mesh_vert[vadr : vadr + vnum], dtype=np.float64)
    faces = np.asarray(model.mesh_face[fadr : fadr + fnum], dtype=np.int64)
    digest = hashlib.blake2b(verts.tobytes() + faces.tobytes(), digest_size=16).hexdigest()
    target = fnum
    if fnum > options.max_faces:
        target = max(options.min_faces, int(round(fnum * options.decimate_ratio)))
    key = (digest + f"/{options.max_faces}/{options.decimate_ratio}/{options.min_faces}", target)
    with _MESH_CACHE_LOCK:
        hit = _MESH_CACHE.get(key)
    if hit is not None:
        return hit
    if fnum > options.max_faces:
        out = decimate_vertex_clustering(verts, faces, target)
    else:
        out = merge_duplicate_vertices(verts, faces)
    with _MESH_CACHE_LOCK:
        _MESH_CACHE[key] = out
    return out


def _primitive(gtype: int, size: np.ndarray, options: SceneOptions) -> tuple[np.ndarray, np.ndarray] | None:
    if gtype == GEOM_BOX:
        return box_mesh(size)
    if gtype == GEOM_CYLINDER:
        return cylinder_mesh(float(size[0]), float(size[1]), options.cylinder_segments)
    if gtype == GEOM_SPHERE:
        return sphere_mesh(float(size[0]), options.sphere_subdivisions)
    if gtype == GEOM_CAPSULE:
        return capsule_mesh(float(size[0]), float(size[1]), options.sphere_subdivisions)
    if gtype == GEOM_ELLIPSOID:
        v, f = sphere_mesh(1.0, options.sphere_subdivisions)
        return v * np.asarray(size[:3], dtype=np.float64), f
    return None


def collect_body_meshes(
    model: Any, options: SceneOptions | None = None
) -> tuple[list[BodyMeshes], SceneStats]:
    """Visual geometry of ``model`` grouped by body, merged by colour, in body frames."""
    options = options or SceneOptions()
    excludes = [_compile(p, "exclude pattern") for p in options.exclude_patterns]
    overrides = [(_compile(p, "colour override pattern"), c) for p, c in options.color_overrides]
    stats = SceneStats()
    # body id -> (colour, opacity, double-sided) -> list of (vertices, faces, geom id)
    grouped: dict[int, dict[tuple[Rgb, float | None, bool], list[tuple[np.ndarray, np.ndarray, int]]]] = {}
    for g in range(int(model.ngeom)):
        if int(model.geom_group[g]) not in options.geom_groups:
            continue
        gtype = int(model.geom_type[g])
        if gtype in (GEOM_PLANE, GEOM_HFIELD):
            continue
        body = int(model.geom_bodyid[g])
        full_name = f"{_name(model, 'mjOBJ_BODY', body)}/{_name(model, 'mjOBJ_GEOM', g)}"
        if any(p.search(full_name) for p in excludes):
            continue
        rgba = geom_rgba(model, g)
        if rgba[3] <= 0.01:
            continue
        decimated = False
        if gtype == GEOM_MESH:
            mesh_id = int(model.geom_dataid[g])
            decimated = int(model.mesh_facenum[mesh_id]) > options.max_faces
            stats.vertices_raw += int(model.mesh_vertnum[mesh_id])
            stats.faces_raw += int(model.mesh_facenum[mesh_id])
            local = _model_mesh(model, mesh_id, options)
        else:
            local = _primitive(gtype, np.asarray(model.geom_size[g]), options)
            if local is None:
                continue
            stats.vertices_raw += len(local[0])
            stats.faces_raw += len(local[1])
        rot = quat_to_matrix(np.asarray(model.geom_quat[g]))
        v_body = local[0] @ rot.T + np.asarray(model.geom_pos[g], dtype=np.float64)
        color = _to_rgb(rgba, options)
        for pattern, override in overrides:
            if pattern.search(full_name):
                color = tuple(int(c) for c in override)  # type: ignore[assignment]
                break
        opacity = None if rgba[3] >= 0.999 else float(rgba[3])
        key = (color, opacity, decimated)
        grouped.setdefault(body, {}).setdefault(key, []).append((v_body, local[1], g))
        stats.geoms += 1
    bodies: list[BodyMeshes] = []
    for body, by_color in grouped.items():
        bm = BodyMeshes(
            body_id=body,
            name=_name(model, "mjOBJ_BODY", body),
            static=int(model.body_weldid[body]) == 0 and int(model.body_mocapid[body]) < 0,
        )
        for (color, opacity, decimated), pieces in by_color.items():
            verts, faces, offset = [], [], 0
            for v, f, _ in pieces:
                verts.append(v)
                faces.append(f + offset)
                offset += len(v)
            part = MeshPart(
                vertices=np.vstack(verts).astype(np.float32),
                faces=np.vstack(faces).astype(np.uint32),
                color=color,
                opacity=opacity,
                geom_ids=tuple(g for _, _, g in pieces),
                double_sided=decimated,
            )
            stats.vertices_sent += len(part.vertices)
            stats.faces_sent += len(part.faces)
            bm.parts.append(part)
        bodies.append(bm)
    stats.meshes = sum(len(b.parts) for b in bodies)
    stats.bodies = len(bodies)
    stats.moving_bodies = sum(not b.static for b in bodies)
    return bodies, stats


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


def _fit_distance(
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


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------


class RobotScene:
    """The meshes of one MuJoCo model under one root frame.

    ``server`` is a ``viser.ViserServer`` (or anything with ``.scene``); the nodes go to every
    client. ``offset`` places the model's world origin in the viser world.
    """

    # Table top centre in robosuite's arena (world frame of the model), for labels and cameras.
    TABLE_CENTER = (0.0, 0.0, 0.8)
    # Pose changes smaller than this are not sent (metres; quaternion components).
    POS_TOL = 2e-5
    QUAT_TOL = 2e-5

    def __init__(
        self,
        server: Any,
        model: Any,
        *,
        root: str = "/robots/r0",
        offset: Sequence[float] = (0.0, 0.0, 0.0),
        label: str | None = None,
        options: SceneOptions | None = None,
        data: Any = None,
        table_center: Sequence[float] | None = None,
        wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
        visible: bool = True,
    ) -> None:
        t0 = time.perf_counter()
        if not root.startswith("/") or root.endswith("/") or len(root) < 2:
            raise SceneError(f"scene root must look like '/name', got {root!r}")
        off = np.asarray(offset, dtype=np.float64)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise SceneError(f"offset must be 3 finite numbers, got {offset!r}")
        self.options = options or SceneOptions()
        self.model = model
        self.root = root
        self.offset = off
        self.table_center = np.asarray(table_center or self.TABLE_CENTER, dtype=np.float64)
        scene = server.scene
        self._scene = scene
        self.bodies, self.stats = collect_body_meshes(model, self.options)
        self.root_frame = scene.add_frame(
            root,
            show_axes=False,
            position=tuple(off),
            wxyz=tuple(float(v) for v in wxyz),
            visible=bool(visible),
        )
        self._body_ids = np.array([b.body_id for b in self.bodies], dtype=np.int64)
        self._frames = []
        self._meshes = []
        for b in self.bodies:
            frame = scene.add_frame(f"{root}/b{b.body_id}", show_axes=False)
            self._frames.append(frame)
            for k, part in enumerate(b.parts):
                self._meshes.append(
                    scene.add_mesh_simple(
                        f"{root}/b{b.body_id}/m{k}",
                        part.vertices,
                        part.faces,
                        color=part.color,
                        opacity=part.opacity,
                        flat_shading=False,
                        side="double" if part.double_sided else "front",
                        cast_shadow=False,
                        receive_shadow=False,
                    )
                )
        self._static = np.array([b.static for b in self.bodies], dtype=bool)
        self._moving_idx = np.flatnonzero(~self._static)
        self._visible = np.ones(len(self.bodies), dtype=bool)
        self._last_pos = np.full((len(self.bodies), 3), np.nan)
        self._last_quat = np.full((len(self.bodies), 4), np.nan)
        self._sent_static = False
        top = self.table_center
        self.label = scene.add_label(
            f"{root}/label",
            label if label is not None else root.rsplit("/", 1)[-1],
            position=(float(top[0]), float(top[1]), float(top[2]) + 0.85),
            anchor="bottom-center",
            font_screen_scale=1.3,
        )
        # Status plate along the table's front (+x) edge: the app colours it (e.g. "needs help").
        plate_v, plate_f = box_mesh((0.012, 0.40, 0.03))
        self.status_plate = scene.add_mesh_simple(
            f"{root}/status",
            plate_v.astype(np.float32),
            plate_f.astype(np.uint32),
            color=(120, 120, 120),
            position=(float(top[0]) + 0.412, float(top[1]), float(top[2]) - 0.03),
            cast_shadow=False,
            receive_shadow=False,
            visible=False,
        )
        if data is not None:
            self.update(data)
        self.stats.build_seconds = time.perf_counter() - t0

    # -------------------------------------------------------------- status hooks
    def set_label(self, text: str) -> None:
        """Replace the text above the robot (e.g. "Robot 2 - needs help")."""
        self.label.text = str(text)

    def set_status_color(self, color: Rgb | None) -> None:
        """Show the status plate in ``color`` (RGB 0..255), or hide it with None."""
        if color is None:
            self.status_plate.visible = False
            return
        rgb = tuple(int(c) for c in color)
        if len(rgb) != 3 or any(c < 0 or c > 255 for c in rgb):
            raise SceneError(f"status colour must be three integers 0..255, got {color!r}")
        self.status_plate.color = rgb
        self.status_plate.visible = True

    @property
    def world_table_center(self) -> np.ndarray:
        """The table-top centre in viser's world frame."""
        return self.table_center + self.offset

    # -------------------------------------------------------------- streaming
    def update(self, data: Any) -> int:
        """Copy body poses from ``data`` (a ``mujoco.MjData`` of this model). Returns frames sent.

        Only bodies that moved by more than ``POS_TOL`` / ``QUAT_TOL`` since the last message are
        sent; bodies welded to the world only on the first call. Call inside ``server.atomic()``
        to group the messages (``FleetScene.update`` does).
        """
        xpos = np.asarray(data.xpos)
        xquat = np.asarray(data.xquat)
        if xpos.shape[0] != int(self.model.nbody):
            raise SceneError(f"data has {xpos.shape[0]} bodies but the scene's model has {self.model.nbody}")
        idx = np.arange(len(self.bodies)) if not self._sent_static else self._moving_idx
        self._sent_static = True
        if len(idx) == 0:
            return 0
        ids = self._body_ids[idx]
        pos = xpos[ids]
        quat = xquat[ids]
        visible = np.linalg.norm(pos, axis=1) <= self.options.cull_radius
        # Vectorised change test first: viser's per-setter check (np.allclose) costs ~40 us, and
        # resting bodies (idle robots, the nut on the table) need no message at all.
        last_p, last_q = self._last_pos[idx], self._last_quat[idx]
        dq = np.minimum(np.abs(quat - last_q).max(axis=1), np.abs(quat + last_q).max(axis=1))
        pos_changed = ~(np.abs(pos - last_p).max(axis=1) <= self.POS_TOL)
        quat_changed = ~(dq <= self.QUAT_TOL)
        sent = 0
        for j in np.flatnonzero(pos_changed | quat_changed | (visible != self._visible[idx])):
            k = int(idx[j])
            frame = self._frames[k]
            if visible[j] != self._visible[k]:
                frame.visible = bool(visible[j])
                self._visible[k] = visible[j]
            if not visible[j]:
                continue
            if pos_changed[j]:
                frame.position = pos[j]
                self._last_pos[k] = pos[j]
            if quat_changed[j]:
                frame.wxyz = quat[j]
                self._last_quat[k] = quat[j]
            sent += 1
        return sent

    def remove(self) -> None:
        """Remove every node of this robot from the scene."""
        self.root_frame.remove()


@dataclass(frozen=True)
class FleetLayout:
    """Where robot i stands: ``y = (i - (n - 1) / 2) * spacing`` (robot 1 on the viewer's left)."""

    n: int
    spacing: float = 1.25

    def offset(self, i: int) -> tuple[float, float, float]:
        if not 0 <= i < self.n:
            raise SceneError(f"robot index must be in 0..{self.n - 1}, got {i}")
        return (0.0, (i - (self.n - 1) / 2.0) * self.spacing, 0.0)


class FleetScene:
    """N robots side by side, a floor grid, lights, labels, and camera presets.

    ``models`` are the tasks' ``mujoco.MjModel`` objects (``task.model``); pass the matching
    ``task.data`` objects to :meth:`update`.
    """

    def __init__(
        self,
        server: Any,
        models: Sequence[Any],
        *,
        spacing: float = 1.25,
        labels: Sequence[str] | None = None,
        options: SceneOptions | None = None,
        datas: Sequence[Any] | None = None,
        root: str = "/robots",
        lights: bool = True,
        floor: bool = True,
        side_view: bool = False,
    ) -> None:
        if len(models) == 0:
            raise SceneError("a fleet scene needs at least one model")
        if not spacing > 0:
            raise SceneError(f"spacing must be positive, got {spacing}")
        if labels is not None and len(labels) != len(models):
            raise SceneError(f"got {len(labels)} labels for {len(models)} robots")
        if datas is not None and len(datas) != len(models):
            raise SceneError(f"got {len(datas)} data objects for {len(models)} robots")
        self.server = server
        self.layout = FleetLayout(len(models), float(spacing))
        self._lock = threading.Lock()
        if lights:
            self._add_lights()
        self.floor = None
        if floor:
            width = self.layout.n * spacing + 2.0
            self.floor = server.scene.add_grid(
                f"{root}_floor",
                width=width,
                height=3.0,
                cell_size=0.25,
                section_size=1.0,
                cell_color=(205, 205, 210),
                section_color=(170, 170, 180),
                plane_color=(232, 232, 236),
                plane_opacity=1.0,
                shadow_opacity=0.0,
                position=(-0.2, 0.0, 0.0),
            )
        self.robots: list[RobotScene] = []
        for i, model in enumerate(models):
            self.robots.append(
                RobotScene(
                    server,
                    model,
                    root=f"{root}/r{i}",
                    offset=self.layout.offset(i),
                    label=labels[i] if labels is not None else f"Robot {i + 1}",
                    options=options,
                    data=None if datas is None else datas[i],
                )
            )
        self.last_update_seconds = 0.0
        self._last_data: list[Any | None] = [None] * len(models) if datas is None else list(datas)
        # The teleop view's second viewpoint: one more copy of the model, turned so the camera
        # sees the served robot's right (+y) side, mirroring that robot's poses (show_side).
        self.side: RobotScene | None = None
        self.side_robot: int | None = None
        if side_view:
            opts = options or SceneOptions()
            # the arm, gripper, table top, pegs and nut; not the pedestal nor the table legs
            opts = replace(opts, exclude_patterns=opts.exclude_patterns + self.SIDE_EXCLUDE)
            self.side = RobotScene(
                server, models[0], root=f"{root}_side", label="Side view", options=opts, visible=False
            )
            # a pale backdrop behind it (its -y side) frames it like a picture-in-picture
            cx, cz = self.SIDE_ANCHOR[0], self.SIDE_ANCHOR[2]
            bv, bf = box_mesh((0.66, 0.01, 0.56))
            self.side_backdrop = server.scene.add_mesh_simple(
                f"{root}_side/backdrop",
                bv.astype(np.float32),
                bf.astype(np.uint32),
                color=(206, 216, 228),
                position=(cx, -0.55, cz),
                cast_shadow=False,
                receive_shadow=False,
            )

    # Where the side view sits in the teleop camera's picture: its table centre at these
    # fractions of the half width / half height right of / above the centre, this many times
    # farther than the served robot (so it looks smaller, like a picture-in-picture). It is
    # turned about z so that its right (+y) side faces the camera: depth in the front view
    # (x: W/S) is left/right in the side view (W moves the gripper to the right).
    SIDE_SCREEN = (0.55, 0.47)
    SIDE_DEPTH = 2.55
    SIDE_ANCHOR = (-0.12, 0.0, 1.2)  # the side view's centre in its model frame (table to arm)
    SIDE_EXCLUDE = (r"^fixed_mount", r"^mount", r"^table/.*leg")

    def _add_lights(self) -> None:
        scene = self.server.scene
        scene.configure_default_lights(enabled=False, cast_shadow=False)
        scene.add_light_hemisphere(
            "/lights/sky", sky_color=(255, 255, 255), ground_color=(120, 115, 110), intensity=1.6
        )
        # Key light from the front-left-top, fill from the front-right, rim from behind.
        for name, direction, intensity in (
            ("key", (1.0, -0.6, 1.6), 1.8),
            ("fill", (1.0, 0.9, 0.6), 0.8),
            ("rim", (-1.0, 0.2, 1.0), 0.6),
        ):
            d = np.asarray(direction, dtype=np.float64)
            scene.add_light_directional(
                f"/lights/{name}",
                intensity=intensity,
                position=tuple(3.0 * d / np.linalg.norm(d)),
                cast_shadow=False,
            )

    # -------------------------------------------------------------- streaming
    def update(self, datas: Sequence[Any | None]) -> float:
        """Send body poses of every robot whose data is not None, atomically. Returns seconds."""
        if len(datas) != len(self.robots):
            raise SceneError(f"got {len(datas)} data objects for {len(self.robots)} robots")
        t0 = time.perf_counter()
        with self._lock, self.server.atomic():
            for i, (robot, data) in enumerate(zip(self.robots, datas)):
                if data is not None:
                    robot.update(data)
                    self._last_data[i] = data
            side = self.side_robot
            if self.side is not None and side is not None and datas[side] is not None:
                self.side.update(datas[side])
        self.last_update_seconds = time.perf_counter() - t0
        return self.last_update_seconds

    @property
    def stats(self) -> SceneStats:
        """Totals over all robots."""
        total = SceneStats()
        for r in self.robots:
            for name in total.__dataclass_fields__:
                setattr(total, name, getattr(total, name) + getattr(r.stats, name))
        return total

    # -------------------------------------------------------------- cameras
    def overview_pose(self, fov: float = 0.9, aspect: float = 16.0 / 9.0) -> CameraPose:
        """In front of the fleet (+x), a little above the tables, every robot in view and as
        large as the canvas allows (for a canvas of the given width/height ``aspect``): the
        closest camera, on a fixed viewing direction, that has every robot's table, base and
        arm inside the picture."""
        n = self.layout.n
        half_y = (n - 1) / 2.0 * self.layout.spacing + 0.45  # outer tables' edges
        aspect = float(min(max(aspect, 0.4), 3.0)) if np.isfinite(aspect) else 16.0 / 9.0
        target = np.array([-0.15, 0.0, 1.05])
        el = 0.38  # radians above the horizon
        back = np.array([np.cos(el), 0.0, np.sin(el)])
        corners = np.array(
            [[x, y, z] for x in (-0.75, 0.45) for y in (-half_y, half_y) for z in (0.55, 1.75)]
        )
        dist = _fit_distance(target, back, fov, aspect, corners, margin=0.94)
        return CameraPose(
            position=tuple(float(v) for v in target + dist * back),
            look_at=tuple(float(v) for v in target),
            fov=fov,
        )

    def robot_pose(self, i: int, fov: float = 0.8, aspect: float = 16.0 / 9.0) -> CameraPose:
        """Close behind-the-table view of robot ``i`` (for the teleoperated robot); farther
        back on narrow canvases so the whole table stays in view."""
        c = self.robots[i].world_table_center if 0 <= i < len(self.robots) else None
        if c is None:
            raise SceneError(f"robot index must be in 0..{len(self.robots) - 1}, got {i}")
        # Close to robosuite's "frontview" camera (pos (1.6, 0, 1.45), looking at the table).
        target = (float(c[0]) - 0.1, float(c[1]), float(c[2]) + 0.15)
        aspect = float(min(max(aspect, 0.4), 3.0))
        dist = max(1.45, 0.7 / (np.tan(fov / 2.0) * aspect))
        return CameraPose(
            position=(target[0] + dist, target[1], target[2] + 0.6 * dist / 1.45), look_at=target, fov=fov
        )

    def side_pose(
        self, i: int, aspect: float = 16.0 / 9.0
    ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """Position and orientation (wxyz) of the side view's root when robot ``i`` is in the
        teleop view: up and to the right of it in the teleop camera's picture
        (:attr:`SIDE_SCREEN`), farther away, its +y side facing the camera."""
        pose = self.robot_pose(i, aspect=aspect)
        p, t = np.asarray(pose.position, float), np.asarray(pose.look_at, float)
        fwd = (t - p) / np.linalg.norm(t - p)
        right = np.cross(fwd, (0.0, 0.0, 1.0))
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        aspect = float(min(max(aspect, 0.4), 3.0)) if np.isfinite(aspect) else 16.0 / 9.0
        half_h = np.tan((pose.fov or 0.8) / 2.0)
        d = self.SIDE_DEPTH * float(np.linalg.norm(t - p))
        su, sv = self.SIDE_SCREEN
        centre = p + d * (fwd + su * half_h * aspect * right + sv * half_h * up)
        # yaw: the model's +y axis points at the camera (seen level, from the side)
        to_cam = p - centre
        yaw = float(np.arctan2(to_cam[1], to_cam[0])) - np.pi / 2.0
        wxyz = (float(np.cos(yaw / 2.0)), 0.0, 0.0, float(np.sin(yaw / 2.0)))
        anchor = quat_to_matrix(np.asarray(wxyz)) @ np.asarray(self.SIDE_ANCHOR, float)
        return tuple(float(v) for v in centre - anchor), wxyz

    def show_side(self, robot: int | None, aspect: float = 16.0 / 9.0) -> None:
        """Show the side view of robot ``robot`` (0-based) beside the teleop view, or hide it."""
        if self.side is None:
            return
        if robot is not None and not 0 <= robot < len(self.robots):
            raise SceneError(f"robot index must be in 0..{len(self.robots) - 1}, got {robot}")
        with self._lock, self.server.atomic():
            self.side_robot = robot
            if robot is None:
                self.side.root_frame.visible = False
                return
            self.side.root_frame.position, self.side.root_frame.wxyz = self.side_pose(robot, aspect)
            self.side.set_label(f"Robot {robot + 1} · side view")
            last = self._last_data[robot]
            if last is not None and getattr(last, "xpos", None) is not None:
                self.side.update(last)
            self.side.root_frame.visible = True

    def set_initial_camera(self) -> None:
        """Make the overview the camera of new clients and of the page's "Reset View"."""
        apply_camera(self.server.initial_camera, self.overview_pose())

    def focus_client(self, client: Any, robot: int | None) -> None:
        """Point one client's camera at robot ``robot`` (0-based), or back at the overview."""
        try:
            aspect = float(client.camera.aspect)
        except Exception:  # noqa: BLE001 - the page has not reported its canvas yet
            aspect = 16.0 / 9.0
        pose = self.overview_pose(aspect=aspect) if robot is None else self.robot_pose(robot, aspect=aspect)
        with client.atomic():
            apply_camera(client.camera, pose)


__all__ = [
    "BodyMeshes",
    "CameraPose",
    "FleetLayout",
    "FleetScene",
    "MeshPart",
    "PEG_TASK_COLORS",
    "RobotScene",
    "SceneError",
    "SceneOptions",
    "SceneStats",
    "apply_camera",
    "box_mesh",
    "capsule_mesh",
    "collect_body_meshes",
    "cylinder_mesh",
    "decimate_vertex_clustering",
    "geom_rgba",
    "merge_duplicate_vertices",
    "quat_to_matrix",
    "sphere_mesh",
]
