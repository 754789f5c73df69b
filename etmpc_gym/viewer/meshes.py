"""The robot's own visual meshes, as `example-robot-data` ships them, for the 3-D views.

`robot_geometry` builds Pinocchio's visual `GeometryModel` from the robot's URDF (meshes resolved against
the folder that holds `example-robot-data`, or the URDF's own folder), reduced to the robot's joints when
the robot locks some (the paper's arm is the UR5 with four joints locked), exactly as
`etmpc_gym.robots.load_robot` locks them. `link_meshes` turns it into triangle soups in the frames of
their joints, simplified by vertex clustering, for the off-screen renderer; primitive shapes (boxes,
cylinders, spheres) of a URDF without meshes become coarse triangle meshes too.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from etmpc_gym.robots import Robot

__all__ = ["LinkMesh", "link_meshes", "robot_geometry"]

#: The colour of a URDF material-less mesh (Pinocchio's default), replaced by the palette below.
_DEFAULT_COLOR = (0.9, 0.9, 0.9)
#: Alternating link colours where the URDF gives none: a light and a darker steel grey-blue.
_PALETTE = ((0.78, 0.80, 0.84), (0.36, 0.52, 0.70))


@dataclass(frozen=True)
class LinkMesh:
    """One mesh of the robot, in the frame of the joint that carries it.

    Attributes:
        joint: The index of the joint in the robot's model (0: the base, fixed in the world).
        vertices: `(n, 3)` vertex positions in the joint's frame (m).
        triangles: `(m, 3)` vertex indices.
        color: RGB in `[0, 1]`.
    """

    joint: int
    vertices: np.ndarray
    triangles: np.ndarray
    color: tuple[float, float, float]


def _package_dirs(urdf_path: str) -> list[str]:
    path = Path(urdf_path).resolve()
    dirs = [str(path.parent)]
    for parent in path.parents:  # `package://example-robot-data/...` resolves against the folder above
        if parent.name == "example-robot-data":
            dirs.insert(0, str(parent.parent))
            break
    return dirs


def robot_geometry(robot: Robot) -> tuple[pin.Model, pin.GeometryModel]:
    """The robot's kinematic model and visual geometry, reduced to the robot's own joints.

    Raises:
        ValueError: The URDF's meshes cannot be found or loaded, or the URDF does not hold the robot's
            joints (a `Robot` built by hand).
    """
    return _geometry(robot.urdf_path, tuple(robot.model.names))


@functools.lru_cache(maxsize=8)
def _geometry(urdf_path: str, names: tuple[str, ...]) -> tuple[pin.Model, pin.GeometryModel]:
    full = pin.buildModelFromUrdf(urdf_path)
    try:
        geometry = pin.buildGeomFromUrdf(
            full, urdf_path, pin.GeometryType.VISUAL, package_dirs=_package_dirs(urdf_path)
        )
    except (ValueError, RuntimeError) as err:
        raise ValueError(f"cannot load the visual meshes of {urdf_path}: {err}") from err
    missing = [name for name in names[1:] if not full.existJointName(name)]
    if missing:
        raise ValueError(f"the URDF {urdf_path} has no joints {missing}: it is not this robot's")
    locked = [full.getJointId(name) for name in full.names[1:] if name not in names]
    if locked:  # as `etmpc_gym.robots` locks them: at the neutral configuration clipped into the limits
        q_lock = np.clip(pin.neutral(full), full.lowerPositionLimit, full.upperPositionLimit)
        full, geometry = pin.buildReducedModel(full, geometry, locked, q_lock)
    return full, geometry


def link_meshes(robot: Robot, cell: float | None = None) -> list[LinkMesh]:
    """The robot's meshes in their joints' frames, simplified by clustering vertices into cubes of `cell`.

    Args:
        robot: The robot.
        cell: The side of the clustering cubes (m); default 0.4 % of the robot's extent at the neutral
            configuration (4 mm for a UR5), about two pixels of a 480-pixel frame.

    Raises:
        ValueError: As `robot_geometry`, or the robot has no visual geometry at all.
    """
    return list(_link_meshes(robot.urdf_path, tuple(robot.model.names), robot.name, cell))


@functools.lru_cache(maxsize=8)
def _link_meshes(urdf_path: str, names: tuple[str, ...], name: str, cell: float | None) -> tuple:
    model, geometry = _geometry(urdf_path, names)
    raw: list[tuple[int, np.ndarray, np.ndarray, tuple[float, float, float]]] = []
    for index, obj in enumerate(geometry.geometryObjects):
        shape = _triangles(obj.geometry)
        if shape is None:
            continue
        vertices, triangles = shape
        vertices = vertices * np.asarray(obj.meshScale, dtype=float)
        placement = obj.placement
        vertices = vertices @ np.asarray(placement.rotation).T + np.asarray(placement.translation)
        color = tuple(float(c) for c in np.asarray(obj.meshColor)[:3])
        if np.allclose(color, _DEFAULT_COLOR):
            color = _PALETTE[index % 2]
        raw.append((int(obj.parentJoint), vertices, triangles, color))
    if not raw:
        raise ValueError(f"robot {name!r} has no visual geometry to draw: use renderer='stick'")
    if cell is None:
        data = model.createData()
        pin.forwardKinematics(model, data, pin.neutral(model))
        points = np.concatenate([_to_world(data.oMi[j], v) for j, v, _, _ in raw])
        cell = 0.004 * float(np.max(points.max(axis=0) - points.min(axis=0)))
    return tuple(LinkMesh(j, *_cluster(v, t, cell), c) for j, v, t, c in raw)


def _to_world(placement: pin.SE3, vertices: np.ndarray) -> np.ndarray:
    return vertices @ np.asarray(placement.rotation).T + np.asarray(placement.translation)


def _mesh_arrays(geometry: object) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.array(geometry.vertices(), dtype=float)
    triangles = np.array(
        [[t[0], t[1], t[2]] for t in map(geometry.tri_indices, range(geometry.num_tris))], dtype=np.int64
    ).reshape(-1, 3)
    return vertices, triangles


def _triangles(geometry: object) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and triangles of a coal geometry: a mesh, or a tessellated primitive (else None)."""
    name = type(geometry).__name__
    if hasattr(geometry, "tri_indices") and getattr(geometry, "num_tris", 0) > 0:
        return _mesh_arrays(geometry)
    if name == "Box":
        half = np.asarray(geometry.halfSide, dtype=float)
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
        faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        return corners, np.array([t for a, b, c, d in faces for t in ((a, b, c), (a, c, d))])
    if name in ("Cylinder", "Capsule", "Cone"):
        return _revolution(float(geometry.radius), float(geometry.halfLength), cone=name == "Cone")
    if name == "Sphere":
        return _sphere(float(geometry.radius))
    return None


def _revolution(radius: float, half: float, cone: bool = False, sides: int = 24) -> tuple:
    angles = 2 * math.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    bottom = np.column_stack([ring, np.full(sides, -half)])
    top = np.column_stack([0 * ring if cone else ring, np.full(sides, half)])
    vertices = np.vstack([bottom, top, [[0, 0, -half], [0, 0, half]]])
    i = np.arange(sides)
    j = (i + 1) % sides
    triangles = np.concatenate(
        [
            np.stack([i, j, sides + j], 1),
            np.stack([i, sides + j, sides + i], 1),
            np.stack([np.full(sides, 2 * sides), j, i], 1),
            np.stack([np.full(sides, 2 * sides + 1), sides + i, sides + j], 1),
        ]
    )
    return vertices, triangles


def _sphere(radius: float, rings: int = 10, sides: int = 20) -> tuple:
    theta = math.pi * np.arange(1, rings) / rings
    phi = 2 * math.pi * np.arange(sides) / sides
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    vertices = radius * np.vstack([[0, 0, 1], ring, [0, 0, -1]])
    tris = []
    for r in range(rings - 1):
        for s in range(sides):
            a, b = 1 + r * sides + s, 1 + r * sides + (s + 1) % sides
            if r == 0:
                tris.append((0, a, b))
            if r == rings - 2:
                tris.append((len(vertices) - 1, b, a))
            else:
                tris += [(a, a + sides, b), (b, a + sides, b + sides)]
    return vertices, np.array(tris)


def _cluster(vertices: np.ndarray, triangles: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: one vertex (the mean) per occupied cube of side `cell`; collapsed faces dropped."""
    if cell <= 0 or len(vertices) == 0:
        return vertices, triangles
    keys = np.floor(vertices / cell).astype(np.int64)
    _, labels, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    labels = labels.reshape(-1)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, labels, vertices)
    merged /= counts[:, None]
    tris = labels[triangles]
    keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    tris = np.unique(np.sort(tris[keep], axis=1), axis=0) if keep.any() else tris[keep]
    return merged, tris
