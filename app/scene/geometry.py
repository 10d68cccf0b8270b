"""Model geometry: the visual geoms of a compiled ``mujoco.MjModel`` (robosuite puts them in
group 1), grouped by body and merged by colour, with MuJoCo's colour rule; what to draw
(:class:`SceneOptions`) and what was sent (:class:`SceneStats`).
"""

from __future__ import annotations

import hashlib
import re
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.scene.meshes import (
    Rgb,
    SceneError,
    box_mesh,
    capsule_mesh,
    cylinder_mesh,
    decimate_vertex_clustering,
    merge_duplicate_vertices,
    quat_to_matrix,
    sphere_mesh,
)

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
            prim = _primitive(gtype, np.asarray(model.geom_size[g]), options)
            if prim is None:
                continue
            local = prim
            stats.vertices_raw += len(local[0])
            stats.faces_raw += len(local[1])
        rot = quat_to_matrix(np.asarray(model.geom_quat[g]))
        v_body = local[0] @ rot.T + np.asarray(model.geom_pos[g], dtype=np.float64)
        color = _to_rgb(rgba, options)
        for pattern, override in overrides:
            if pattern.search(full_name):
                color = tuple(int(c) for c in override)  # type: ignore[assignment]  # an RGB triple, checked in SceneOptions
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
