"""Stream MuJoCo robots into a viser scene: build the meshes once, then move body frames.

The package, in layers (as mjlab's viewer splits it): :mod:`app.scene.meshes` (mesh
preparation, pure numpy), :mod:`app.scene.geometry` (the model's visual geometry),
:mod:`app.scene.cameras` (camera poses and fitting) and :mod:`app.scene.fleet` (the robots' scene
nodes, the side view, camera presets). Everything public is re-exported here, so
``from app.scene import FleetScene`` keeps working.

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

from app.scene.cameras import CameraPose, apply_camera, fit_distance
from app.scene.fleet import FleetLayout, FleetScene, RobotScene
from app.scene.geometry import (
    GEOM_BOX,
    GEOM_CAPSULE,
    GEOM_CYLINDER,
    GEOM_ELLIPSOID,
    GEOM_HFIELD,
    GEOM_MESH,
    GEOM_PLANE,
    GEOM_SPHERE,
    PEG_TASK_COLORS,
    BodyMeshes,
    MeshPart,
    SceneOptions,
    SceneStats,
    collect_body_meshes,
    geom_rgba,
)
from app.scene.meshes import (
    Rgb,
    SceneError,
    box_mesh,
    capsule_mesh,
    cylinder_mesh,
    decimate_vertex_clustering,
    merge_duplicate_vertices,
    orient_outward,
    quat_to_matrix,
    sphere_mesh,
)

__all__ = [
    "GEOM_BOX",
    "GEOM_CAPSULE",
    "GEOM_CYLINDER",
    "GEOM_ELLIPSOID",
    "GEOM_HFIELD",
    "GEOM_MESH",
    "GEOM_PLANE",
    "GEOM_SPHERE",
    "PEG_TASK_COLORS",
    "BodyMeshes",
    "CameraPose",
    "FleetLayout",
    "FleetScene",
    "MeshPart",
    "Rgb",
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
    "fit_distance",
    "geom_rgba",
    "merge_duplicate_vertices",
    "orient_outward",
    "quat_to_matrix",
    "sphere_mesh",
]
