"""Obstacle shapes in the robot's base frame: spheres (the paper's obstacles), boxes, capsules, cylinders,
convex meshes, half-spaces (a table, a wall) and point clouds (a depth camera's, as voxel spheres).

Each shape is placed by a pose, its ``center`` [m] (the origin of the shape's own frame, in the base frame)
and its ``rotation`` (3x3, the shape's axes in the base frame), and moves with a linear ``velocity`` [m/s]:
every point of it moves at that velocity (a shape that turns is given as successive poses, each with its
linear velocity). The safety filter, the final guard and the policy's distance features see every shape
through Coal's distances (:mod:`ippo_ctrl.robot.collision`), and a point cloud through a compiled kernel of
its own (:mod:`ippo_ctrl.robot.cloud`).

Every shape has the same small interface, :data:`Obstacle`: ``center``, ``rotation``, ``velocity``,
``moved_to(center, rotation=None)``, ``with_velocity(velocity)``, ``bounding_radius`` (the radius of a
sphere around ``center`` that holds the shape; ``inf`` for a half-space) and ``geometry_key`` (equal for two
shapes of the same kind and size, so that a scene update that only moves them is cheap).

The module runs over 600 lines: every shape, its checks and its plain-data form (:func:`shape_to_dict`,
:func:`shape_from_dict`) are one concept and are read side by side; the point cloud, with its voxelisation,
is the longest of them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Self, Union

import numpy as np

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import InvalidInputError

_IDENTITY = np.eye(3)
_IDENTITY.setflags(write=False)


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def _rotation(value: object, name: str) -> np.ndarray:
    """``value`` as a rotation matrix: 3x3, orthonormal and right-handed within 1e-6."""
    if value is None or value is _IDENTITY:
        return _IDENTITY
    try:
        r = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a 3x3 rotation matrix. Got: {value!r}") from exc
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise InvalidInputError(f"{name} must be a finite 3x3 rotation matrix. Got shape {r.shape}: {r.tolist()}")
    if not np.allclose(r.T @ r, _IDENTITY, atol=1e-6) or np.linalg.det(r) < 0:
        raise InvalidInputError(f"{name} must be orthonormal with determinant +1. Got: {r.tolist()}")
    return _frozen(r.copy())


def _velocity(value: object, name: str) -> np.ndarray:
    return _frozen(_validate.vector(value, 3, name).copy())


def _zero() -> np.ndarray:
    return np.zeros(3)


def _center_text(center: np.ndarray) -> str:
    return ", ".join(f"{v:.3f}" for v in center)


class _Posed:
    """``moved_to`` and ``with_velocity`` for a shape whose fields are its dimensions, ``center``, ``rotation``
    (unless :attr:`_TURNS` is false: a sphere looks the same in every orientation) and ``velocity``: a copy
    through the constructor, which checks the new values."""

    _TURNS = True

    def moved_to(self, center: np.ndarray, rotation: np.ndarray | None = None) -> Self:
        """The same shape (dimensions, velocity) at a new centre [m], and orientation if given (a shape that
        does not turn ignores it)."""
        if rotation is None or not self._TURNS:
            return dataclasses.replace(self, center=center)  # type: ignore[type-var]
        return dataclasses.replace(self, center=center, rotation=rotation)  # type: ignore[type-var]

    def with_velocity(self, velocity: np.ndarray) -> Self:
        """The same shape moving at ``velocity`` [m/s]."""
        return dataclasses.replace(self, velocity=velocity)  # type: ignore[type-var]


@dataclass(frozen=True, eq=False)
class Sphere(_Posed):
    """A spherical obstacle.

    Attributes:
        center: Centre in the base frame [m], shape (3,).
        radius: Radius [m], > 0. The paper's obstacles have a 0.05 m diameter, so 0.025.
        velocity: Linear velocity of the centre [m/s], shape (3,); zero for a static obstacle. The safety
            filter uses it to brake ahead of an obstacle that moves toward the arm.
    """

    center: np.ndarray
    radius: float = 0.025
    velocity: np.ndarray = field(default_factory=_zero)
    _TURNS = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _frozen(_validate.vector(self.center, 3, "Sphere.center").copy()))
        object.__setattr__(self, "radius", _validate.positive(self.radius, "Sphere.radius"))
        object.__setattr__(self, "velocity", _velocity(self.velocity, "Sphere.velocity"))

    @property
    def rotation(self) -> np.ndarray:
        """The identity (a sphere looks the same in every orientation)."""
        return _IDENTITY

    @property
    def bounding_radius(self) -> float:
        """The radius [m]."""
        return self.radius

    @property
    def geometry_key(self) -> tuple:
        """``("sphere", radius)``."""
        return ("sphere", self.radius)

    def __repr__(self) -> str:
        return f"Sphere(center=({_center_text(self.center)}), radius={self.radius:.3f})"


@dataclass(frozen=True, eq=False)
class Box(_Posed):
    """A box: ``size`` [m] its full extents along its own x, y and z axes, centred on ``center``.

    Attributes:
        center: Centre in the base frame [m], shape (3,).
        size: Edge lengths [m], shape (3,), each > 0.
        rotation: The box's axes in the base frame, 3x3 (default: aligned with the base).
        velocity: Linear velocity [m/s], shape (3,).
    """

    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: _IDENTITY)
    velocity: np.ndarray = field(default_factory=_zero)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _frozen(_validate.vector(self.center, 3, "Box.center").copy()))
        size = _validate.vector(self.size, 3, "Box.size").copy()
        if np.any(size <= 0):
            raise InvalidInputError(f"Box.size must be positive along every axis. Got: {size.tolist()}")
        object.__setattr__(self, "size", _frozen(size))
        object.__setattr__(self, "rotation", _rotation(self.rotation, "Box.rotation"))
        object.__setattr__(self, "velocity", _velocity(self.velocity, "Box.velocity"))

    @property
    def bounding_radius(self) -> float:
        """Half the box's diagonal [m]."""
        return float(np.linalg.norm(self.size)) / 2

    @property
    def geometry_key(self) -> tuple:
        """``("box", *size)``."""
        return ("box", *self.size.tolist())

    def __repr__(self) -> str:
        s = ", ".join(f"{v:.3f}" for v in self.size)
        return f"Box(center=({_center_text(self.center)}), size=({s}))"


@dataclass(frozen=True, eq=False)
class Capsule(_Posed):
    """A capsule: the points within ``radius`` of a segment of ``length`` along its own z axis, centred on
    ``center`` (its cap centres at ``center +- rotation[:, 2] * length / 2``).

    Attributes:
        center: Centre of the segment in the base frame [m], shape (3,).
        radius: Radius [m], > 0.
        length: Length of the segment between the cap centres [m], >= 0 (0: a sphere).
        rotation: The capsule's axes in the base frame, 3x3; its segment runs along the third column.
        velocity: Linear velocity [m/s], shape (3,).
    """

    center: np.ndarray
    radius: float
    length: float
    rotation: np.ndarray = field(default_factory=lambda: _IDENTITY)
    velocity: np.ndarray = field(default_factory=_zero)

    def __post_init__(self) -> None:
        _axial_init(self, "Capsule", allow_zero_length=True)

    @property
    def bounding_radius(self) -> float:
        """Half the length plus the radius [m]."""
        return self.length / 2 + self.radius

    @property
    def geometry_key(self) -> tuple:
        """``("capsule", radius, length)``."""
        return ("capsule", self.radius, self.length)

    def __repr__(self) -> str:
        return f"Capsule(center=({_center_text(self.center)}), radius={self.radius:.3f}, length={self.length:.3f})"


@dataclass(frozen=True, eq=False)
class Cylinder(_Posed):
    """A solid cylinder of ``radius`` and ``length`` along its own z axis, centred on ``center``.

    Attributes:
        center: Centre in the base frame [m], shape (3,).
        radius: Radius [m], > 0.
        length: Length along the axis [m], > 0.
        rotation: The cylinder's axes in the base frame, 3x3; its axis is the third column.
        velocity: Linear velocity [m/s], shape (3,).
    """

    center: np.ndarray
    radius: float
    length: float
    rotation: np.ndarray = field(default_factory=lambda: _IDENTITY)
    velocity: np.ndarray = field(default_factory=_zero)

    def __post_init__(self) -> None:
        _axial_init(self, "Cylinder", allow_zero_length=False)

    @property
    def bounding_radius(self) -> float:
        """The distance from the centre to a rim [m]."""
        return math.hypot(self.radius, self.length / 2)

    @property
    def geometry_key(self) -> tuple:
        """``("cylinder", radius, length)``."""
        return ("cylinder", self.radius, self.length)

    def __repr__(self) -> str:
        return f"Cylinder(center=({_center_text(self.center)}), radius={self.radius:.3f}, length={self.length:.3f})"


def _axial_init(shape: Capsule | Cylinder, kind: str, allow_zero_length: bool) -> None:
    object.__setattr__(shape, "center", _frozen(_validate.vector(shape.center, 3, f"{kind}.center").copy()))
    object.__setattr__(shape, "radius", _validate.positive(shape.radius, f"{kind}.radius"))
    length = float(_validate.vector([shape.length], 1, f"{kind}.length")[0])
    if length < 0 or (length == 0 and not allow_zero_length):
        need = ">= 0" if allow_zero_length else "> 0"
        raise InvalidInputError(f"{kind}.length must be {need}. Got: {length}")
    object.__setattr__(shape, "length", length)
    object.__setattr__(shape, "rotation", _rotation(shape.rotation, f"{kind}.rotation"))
    object.__setattr__(shape, "velocity", _velocity(shape.velocity, f"{kind}.velocity"))


@dataclass(frozen=True, eq=False)
class ConvexMesh:
    """The convex hull of ``vertices`` (in the shape's own frame), placed at ``center`` with ``rotation``.

    The hull is computed on construction (Coal's, through Qhull): :attr:`vertices` keeps only the hull's
    corners and :attr:`faces` its triangles (indices into :attr:`vertices`, outward by the right-hand rule).
    A non-convex part is covered by its hull, which holds it: the filter keeps clearance to the hull. Load
    one from an STL, OBJ, PLY or DAE file with :meth:`from_file`.

    Attributes:
        vertices: Points in the shape's frame [m], shape (n, 3), n >= 4, not all in one plane.
        center: Origin of the shape's frame in the base frame [m], shape (3,).
        rotation: The shape's axes in the base frame, 3x3.
        velocity: Linear velocity [m/s], shape (3,).
        faces: The hull's triangles, shape (m, 3) (computed).
    """

    vertices: np.ndarray
    center: np.ndarray = field(default_factory=_zero)
    rotation: np.ndarray = field(default_factory=lambda: _IDENTITY)
    velocity: np.ndarray = field(default_factory=_zero)
    faces: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        try:
            points = np.asarray(self.vertices, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"ConvexMesh.vertices must be an (n, 3) array. Got: {self.vertices!r}") from exc
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 4 or not np.all(np.isfinite(points)):
            raise InvalidInputError(
                f"ConvexMesh.vertices must be a finite (n, 3) array with n >= 4. Got shape {points.shape}"
            )
        spread = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
        if spread[-1] < 1e-9 * max(spread[0], 1e-12):
            raise InvalidInputError("ConvexMesh.vertices lie in one plane (or on a line): the hull has no volume")
        hull_points, faces = convex_hull(points)
        object.__setattr__(self, "vertices", _frozen(hull_points))
        object.__setattr__(self, "faces", _frozen(faces))
        object.__setattr__(self, "center", _frozen(_validate.vector(self.center, 3, "ConvexMesh.center").copy()))
        object.__setattr__(self, "rotation", _rotation(self.rotation, "ConvexMesh.rotation"))
        object.__setattr__(self, "velocity", _velocity(self.velocity, "ConvexMesh.velocity"))

    @classmethod
    def from_file(
        cls,
        path: str | Path,
        scale: float = 1.0,
        center: np.ndarray | None = None,
        rotation: np.ndarray | None = None,
        velocity: np.ndarray | None = None,
    ) -> ConvexMesh:
        """The hull of a mesh file's vertices (any format Coal's loader reads: STL, OBJ, PLY, DAE ...), in
        the file's units times ``scale`` (e.g. 0.001 for a CAD file in millimetres)."""
        import coal

        file = Path(path)
        if not file.is_file():
            raise InvalidInputError(f"mesh file {str(file)!r} does not exist")
        scale = _validate.positive(scale, "scale")
        try:
            mesh = coal.MeshLoader().load(str(file), np.full(3, scale))
        except Exception as exc:  # Coal raises its own error types for a file it cannot parse
            raise InvalidInputError(f"mesh file {str(file)!r} could not be read: {exc}") from exc
        vertices = np.array(mesh.vertices(), dtype=np.float64).reshape(-1, 3)
        return cls(
            vertices,
            np.zeros(3) if center is None else center,
            _IDENTITY if rotation is None else rotation,
            np.zeros(3) if velocity is None else velocity,
        )

    @property
    def bounding_radius(self) -> float:
        """The farthest hull corner from ``center`` [m]."""
        return float(np.max(np.linalg.norm(self.vertices, axis=1)))

    @property
    def geometry_key(self) -> tuple:
        """``("mesh", id of the vertex array)``: two meshes share a key when one was moved from the other."""
        return ("mesh", id(self.vertices))

    def moved_to(self, center: np.ndarray, rotation: np.ndarray | None = None) -> ConvexMesh:
        """The same hull at a new centre [m] (and orientation, if given); it shares the vertex array."""
        return _replace_mesh(self, center, self.rotation if rotation is None else rotation, self.velocity)

    def with_velocity(self, velocity: np.ndarray) -> ConvexMesh:
        """The same hull moving at ``velocity`` [m/s]."""
        return _replace_mesh(self, self.center, self.rotation, velocity)

    def __repr__(self) -> str:
        return f"ConvexMesh(center=({_center_text(self.center)}), vertices={len(self.vertices)})"


def _replace_mesh(mesh: ConvexMesh, center: object, rotation: object, velocity: object) -> ConvexMesh:
    """A copy of ``mesh`` with a new pose and velocity that shares its (already convex) vertices and faces."""
    out = object.__new__(ConvexMesh)
    object.__setattr__(out, "vertices", mesh.vertices)
    object.__setattr__(out, "faces", mesh.faces)
    object.__setattr__(out, "center", _frozen(_validate.vector(center, 3, "ConvexMesh.center").copy()))
    object.__setattr__(out, "rotation", _rotation(rotation, "ConvexMesh.rotation"))
    object.__setattr__(out, "velocity", _velocity(velocity, "ConvexMesh.velocity"))
    return out


def convex_hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The convex hull of ``points`` (n, 3) as (corners (k, 3), outward triangles (m, 3) into the corners),
    computed by Coal (Qhull)."""
    import coal

    cloud = coal.StdVec_Vec3s()
    for p in points:
        cloud.append(p)
    hull = coal.Convex.convexHull(cloud, True, None)
    corners = np.array(hull.points(), dtype=np.float64).reshape(-1, 3)
    faces = np.array(
        [[tri[0], tri[1], tri[2]] for tri in (hull.polygons(i) for i in range(hull.num_polygons))], dtype=np.int64
    ).reshape(-1, 3)
    # Orient every triangle outward: its normal points away from the hull's centroid.
    mid = corners.mean(axis=0)
    a, b, c = corners[faces[:, 0]], corners[faces[:, 1]], corners[faces[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - mid) < 0
    faces[inward] = faces[inward][:, ::-1]
    return corners, faces


@dataclass(frozen=True, eq=False)
class HalfSpace:
    """The solid ``{x : normal . x <= offset}`` [m], e.g. a table whose top is the plane ``z = height``, or
    a wall.

    Attributes:
        normal: Outward unit normal of the boundary plane, shape (3,); normalised on construction.
        offset: Signed distance of the plane from the origin along ``normal`` [m].
        velocity: Linear velocity [m/s], shape (3,) (an obstacle's; the table does not move).
    """

    normal: np.ndarray
    offset: float = 0.0
    velocity: np.ndarray = field(default_factory=_zero)

    def __post_init__(self) -> None:
        n = _validate.vector(self.normal, 3, "HalfSpace.normal")
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            raise InvalidInputError(f"HalfSpace.normal must be non-zero. Got: {n.tolist()}")
        object.__setattr__(self, "normal", _frozen(n.copy() if norm == 1.0 else n / norm))
        object.__setattr__(self, "offset", float(_validate.vector([self.offset], 1, "HalfSpace.offset")[0]))
        object.__setattr__(self, "velocity", _velocity(self.velocity, "HalfSpace.velocity"))

    @classmethod
    def table_top(cls, height: float = 0.0) -> HalfSpace:
        """A table occupying ``z <= height`` [m]; the robot base stands on it at ``height = 0``."""
        return cls(np.array([0.0, 0.0, 1.0]), height)

    def signed_distance(self, point: np.ndarray) -> float:
        """Distance of ``point`` [m] above the boundary (negative inside the solid)."""
        return float(self.normal @ np.asarray(point, dtype=float) - self.offset)

    @property
    def center(self) -> np.ndarray:
        """The point of the boundary plane nearest the origin [m]."""
        return self.normal * self.offset

    @property
    def rotation(self) -> np.ndarray:
        """The identity (Coal places a half-space by its normal and offset)."""
        return _IDENTITY

    @property
    def bounding_radius(self) -> float:
        """``inf``: a half-space is unbounded."""
        return math.inf

    @property
    def geometry_key(self) -> tuple:
        """``("halfspace", *normal, offset)``: moving a half-space changes its geometry."""
        return ("halfspace", *self.normal.tolist(), self.offset)

    def moved_to(self, center: np.ndarray, rotation: np.ndarray | None = None) -> HalfSpace:
        """The half-space whose boundary passes through ``center`` [m], with the same normal."""
        point = _validate.vector(center, 3, "HalfSpace.center")
        return HalfSpace(self.normal, float(self.normal @ point), self.velocity)

    def with_velocity(self, velocity: np.ndarray) -> HalfSpace:
        """The same half-space moving at ``velocity`` [m/s]."""
        return HalfSpace(self.normal, self.offset, velocity)


#: A point cloud's cells are cubes of this many voxels along each axis, and its blocks cubes of this many
#: cells (:class:`PointCloud`).
CELL_VOXELS = 2
BLOCK_CELLS = 4


class _Voxels(NamedTuple):
    """What a :class:`PointCloud` and its moved copies share: the voxel centres in the cloud's own frame,
    sorted by block and by cell within a block, and the cells and blocks (own frame too)."""

    offsets: np.ndarray  # (m, 3) [m]: voxel centres relative to the cloud's centre, in its own axes
    cell_start: np.ndarray  # (c + 1,): cell i holds offsets[cell_start[i] : cell_start[i + 1]]
    cell_offsets: np.ndarray  # (c, 3) [m]: each cell's centre, like offsets
    cell_radii: np.ndarray  # (c,) [m]: the radius about it that holds the cell's voxel spheres
    block_start: np.ndarray  # (b + 1,): block i holds the cells block_start[i] to block_start[i + 1]
    block_offsets: np.ndarray  # (b, 3) [m]: each block's centre, like offsets
    block_radii: np.ndarray  # (b,) [m]: the radius about it that holds the block's voxel spheres
    radius: float  # [m]: every voxel sphere's
    bounding_radius: float  # [m]: about the cloud's centre, holding every sphere
    resolution_m: float
    inflation_m: float
    point_count: int


class PointCloud:
    """A depth camera's (or any) point cloud as a set of voxel spheres: the obstacle the cloud's points are.

    **Resolution.** The points are binned once, on construction, into the base frame's grid of cubes of edge
    ``resolution_m``, whose corners lie at integer multiples of it (cube ``i`` along x holds the points with
    ``floor(x / resolution_m) = i``). Each occupied cube (a *voxel*) becomes a sphere about its centre.

    **Inflation.** Every sphere has the radius :attr:`sphere_radius` = ``resolution_m * sqrt(3) / 2 +
    inflation_m``: a voxel's circumscribed sphere, grown by ``inflation_m`` (a margin for the sensor's noise,
    or for what it cannot see). So every input point lies inside some sphere, at least ``inflation_m`` from
    its surface (the cloud is conservative), and the spheres reach at most ``resolution_m * sqrt(3) +
    inflation_m`` beyond the nearest point. The filter's clearance is kept to the spheres.

    The cloud's own frame has its origin :attr:`center` at the middle of the voxel centres' bounding box and
    its axes :attr:`rotation` (the base frame's at construction); :meth:`moved_to` carries the spheres along
    rigidly, and every one moves at :attr:`velocity`. For the distance queries the voxels are also grouped
    into cells of :data:`CELL_VOXELS` voxels per edge and the cells into blocks of :data:`BLOCK_CELLS` cells
    per edge, each cell and block with a sphere that holds its voxel spheres (:attr:`cell_centers`,
    :attr:`cell_radii`, :attr:`block_centers`, :attr:`block_radii`), so that a block far from the arm costs
    one bound, and a cell far from it one more. Build a cloud off the control loop's thread (tens of ms for
    100,000 points); handing it to ``set_obstacles`` then only swaps its arrays in when the scene's other
    obstacles are unchanged. The distance kernels compile on a process's first cloud query: call
    :func:`ippo_ctrl.robot.cloud.warm_up` before a real-time loop that will be handed clouds.

    Args:
        points: The points [m], shape (n, 3), n >= 1, finite, in the base frame.
        resolution_m: The voxel edge [m], > 0 (default 0.02).
        inflation_m: Added to every sphere's radius [m], >= 0 (default 0).
        velocity: Linear velocity of every point [m/s], shape (3,) (default zero).
    """

    __slots__ = ("_blocks", "_cells", "_center", "_rotation", "_spheres", "_velocity", "_voxels")

    def __init__(
        self,
        points: np.ndarray,
        resolution_m: float = 0.02,
        inflation_m: float = 0.0,
        velocity: np.ndarray | None = None,
    ) -> None:
        try:
            pts = np.asarray(points, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"PointCloud.points must be an (n, 3) array of numbers. Got: {points!r}") from exc
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InvalidInputError(f"PointCloud.points must have shape (n, 3). Got shape {pts.shape}")
        if pts.shape[0] == 0:
            raise InvalidInputError("PointCloud.points is empty: a cloud needs at least one point")
        if not np.all(np.isfinite(pts)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(pts), axis=1))[0])
            raise InvalidInputError(f"PointCloud.points must be finite. Got {pts[bad].tolist()} at row {bad}")
        res = _validate.positive(resolution_m, "PointCloud.resolution_m")
        inflation = _non_negative(inflation_m, "PointCloud.inflation_m")
        # Column by column: numpy's reductions and broadcasts over a trailing axis of 3 are slow.
        columns = [pts[:, i] / res for i in range(3)]
        low = np.floor([c.min() for c in columns])
        dims = np.floor([c.max() for c in columns]) - low + 1.0
        if float(np.prod(dims)) >= 2.0**62:
            raise InvalidInputError(
                f"PointCloud.points span {(dims * res).tolist()} m: too many voxels of {res} m to index; "
                "give a coarser resolution_m or drop the far points"
            )
        # floor(x / res) - low: x / res - low >= 0, so truncation is the floor (an integer less cannot round across).
        ix, iy, iz = ((c - k).astype(np.int64) for c, k in zip(columns, low.tolist(), strict=True))
        ny, nz = int(dims[1]), int(dims[2])
        key = np.sort((ix * ny + iy) * nz + iz)  # one int64 per point: sorting it is fast, np.unique(axis=0) not
        key = key[np.concatenate([[True], key[1:] != key[:-1]])]  # the occupied voxels, each once
        occupied = np.stack([key // (ny * nz), (key // nz) % ny, key % nz], axis=1)
        centers = (occupied + low + 0.5) * res
        mid = (centers.min(axis=0) + centers.max(axis=0)) / 2
        radius = res * math.sqrt(3.0) / 2 + inflation
        voxels = _voxel_tree(centers - mid, res, radius, inflation, pts.shape[0])
        speed = _velocity(np.zeros(3) if velocity is None else velocity, "PointCloud.velocity")
        self._set(voxels, _frozen(mid), _IDENTITY, speed)

    @classmethod
    def from_voxels(
        cls,
        voxels: np.ndarray,
        resolution_m: float = 0.02,
        inflation_m: float = 0.0,
        center: np.ndarray | None = None,
        rotation: np.ndarray | None = None,
        velocity: np.ndarray | None = None,
    ) -> PointCloud:
        """The cloud whose voxel centres are ``voxels`` [m] (m, 3), in its own frame (:attr:`voxels`), placed
        at ``center`` [m] with ``rotation``: what :func:`shape_to_dict` writes. The voxels are taken as they
        are (not binned again), so a moved cloud reads back the same."""
        try:
            local = np.asarray(voxels, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"PointCloud voxels must be an (m, 3) array. Got: {voxels!r}") from exc
        if local.ndim != 2 or local.shape[1] != 3 or local.shape[0] == 0 or not np.all(np.isfinite(local)):
            raise InvalidInputError(f"PointCloud voxels must be a finite (m, 3) array, m >= 1. Got shape {local.shape}")
        res = _validate.positive(resolution_m, "PointCloud.resolution_m")
        inflation = _non_negative(inflation_m, "PointCloud.inflation_m")
        radius = res * math.sqrt(3.0) / 2 + inflation
        out = object.__new__(cls)
        out._set(
            _voxel_tree(local.copy(), res, radius, inflation, local.shape[0]),
            _frozen(_validate.vector(np.zeros(3) if center is None else center, 3, "PointCloud.center").copy()),
            _rotation(rotation, "PointCloud.rotation"),
            _velocity(np.zeros(3) if velocity is None else velocity, "PointCloud.velocity"),
        )
        return out

    def _set(self, voxels: _Voxels, center: np.ndarray, rotation: np.ndarray, velocity: np.ndarray) -> None:
        """Fill the slots: ``voxels`` shared, placed at ``center`` with ``rotation`` (the base-frame arrays)."""
        self._voxels, self._center, self._rotation, self._velocity = voxels, center, rotation, velocity
        for name, local in (
            ("_spheres", voxels.offsets),
            ("_cells", voxels.cell_offsets),
            ("_blocks", voxels.block_offsets),
        ):
            placed = local + center if rotation is _IDENTITY else local @ rotation.T + center
            setattr(self, name, _frozen(np.ascontiguousarray(placed)))

    # -- the shape interface --------------------------------------------------------------------------------------

    @property
    def center(self) -> np.ndarray:
        """The origin of the cloud's frame [m]: the middle of its voxel centres' bounding box when built."""
        return self._center

    @property
    def rotation(self) -> np.ndarray:
        """The cloud's axes in the base frame, 3x3 (the identity when built from points)."""
        return self._rotation

    @property
    def velocity(self) -> np.ndarray:
        """Linear velocity of every point [m/s], shape (3,)."""
        return self._velocity

    @property
    def bounding_radius(self) -> float:
        """The radius [m] about :attr:`center` that holds every voxel sphere."""
        return self._voxels.bounding_radius

    @property
    def geometry_key(self) -> tuple:
        """``("cloud", id of the voxel array)``: two clouds share a key when one was moved from the other (a
        new cloud, even of the same points, has its own)."""
        return ("cloud", id(self._voxels.offsets))

    def moved_to(self, center: np.ndarray, rotation: np.ndarray | None = None) -> PointCloud:
        """The same spheres carried rigidly to a new centre [m] (and orientation, if given); it shares the
        voxel arrays."""
        out = object.__new__(PointCloud)
        out._set(
            self._voxels,
            _frozen(_validate.vector(center, 3, "PointCloud.center").copy()),
            self._rotation if rotation is None else _rotation(rotation, "PointCloud.rotation"),
            self._velocity,
        )
        return out

    def with_velocity(self, velocity: np.ndarray) -> PointCloud:
        """The same cloud moving at ``velocity`` [m/s]."""
        out = object.__new__(PointCloud)
        for name in ("_voxels", "_center", "_rotation", "_spheres", "_cells", "_blocks"):
            setattr(out, name, getattr(self, name))
        out._velocity = _velocity(velocity, "PointCloud.velocity")
        return out

    # -- the spheres ------------------------------------------------------------------------------------------

    @property
    def resolution_m(self) -> float:
        """The voxel edge [m]."""
        return self._voxels.resolution_m

    @property
    def inflation_m(self) -> float:
        """What every sphere's radius has beyond a voxel's circumscribed sphere [m]."""
        return self._voxels.inflation_m

    @property
    def sphere_radius(self) -> float:
        """Every voxel sphere's radius [m]: ``resolution_m * sqrt(3) / 2 + inflation_m``."""
        return self._voxels.radius

    @property
    def sphere_centers(self) -> np.ndarray:
        """The voxel spheres' centres in the base frame [m], shape (m, 3), grouped by block."""
        return self._spheres

    @property
    def voxels(self) -> np.ndarray:
        """The voxel centres in the cloud's own frame [m], shape (m, 3) (relative to :attr:`center`, along
        :attr:`rotation`'s axes), in the order of :attr:`sphere_centers`."""
        return self._voxels.offsets

    @property
    def voxel_count(self) -> int:
        """The number of voxels (spheres)."""
        return int(self._voxels.offsets.shape[0])

    @property
    def point_count(self) -> int:
        """The number of points the cloud was built from (its voxel count when read back from voxels)."""
        return self._voxels.point_count

    @property
    def cell_start(self) -> np.ndarray:
        """Cell ``i`` holds the spheres ``cell_start[i]`` to ``cell_start[i + 1]`` of :attr:`sphere_centers`,
        shape (c + 1,)."""
        return self._voxels.cell_start

    @property
    def cell_centers(self) -> np.ndarray:
        """Each cell's centre in the base frame [m], shape (c, 3)."""
        return self._cells

    @property
    def cell_radii(self) -> np.ndarray:
        """Each cell's radius [m] about its centre, holding its voxel spheres, shape (c,)."""
        return self._voxels.cell_radii

    @property
    def block_start(self) -> np.ndarray:
        """Block ``i`` holds the cells ``block_start[i]`` to ``block_start[i + 1]``, shape (b + 1,)."""
        return self._voxels.block_start

    @property
    def block_centers(self) -> np.ndarray:
        """Each block's centre in the base frame [m], shape (b, 3)."""
        return self._blocks

    @property
    def block_radii(self) -> np.ndarray:
        """Each block's radius [m] about its centre, holding its voxel spheres, shape (b,)."""
        return self._voxels.block_radii

    def cube_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The voxels as cubes, in the cloud's own frame: vertices [m] (8 m, 3) and outward triangles (12 m, 3),
        each cube of half-edge ``resolution_m / 2 + inflation_m / sqrt(3)``, so it holds its voxel's points and
        lies inside its sphere (its corners on it): a body between the points and the spheres (a simulator's)."""
        half = self.resolution_m / 2 + self.inflation_m / math.sqrt(3.0)
        vertices = (self._voxels.offsets[:, None, :] + half * _CUBE_CORNERS[None]).reshape(-1, 3)
        return vertices, (_CUBE_TRIANGLES[None] + 8 * np.arange(self.voxel_count)[:, None, None]).reshape(-1, 3)

    def __repr__(self) -> str:
        return (
            f"PointCloud(center=({_center_text(self._center)}), voxels={self.voxel_count}, "
            f"resolution_m={self.resolution_m:.3f}, inflation_m={self.inflation_m:.3f})"
        )


#: A cube's corners by the bits (x, y, z) of their index, and its 12 triangles, outward by the right-hand rule:
#: two for each face, x = -1, x = +1, y = -1, y = +1, z = -1, z = +1.
_CUBE_CORNERS = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
_CUBE_TRIANGLES = np.array(
    [0, 1, 3, 0, 3, 2, 4, 6, 7, 4, 7, 5, 0, 4, 5, 0, 5, 1, 2, 3, 7, 2, 7, 6, 0, 2, 6, 0, 6, 4, 1, 5, 7, 1, 7, 3]
).reshape(12, 3)


def _non_negative(value: object, name: str) -> float:
    """``value`` as a finite float >= 0, else :class:`InvalidInputError`."""
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number >= 0. Got: {value!r}") from exc
    if not math.isfinite(out) or out < 0.0:
        raise InvalidInputError(f"{name} must be a finite number >= 0. Got: {value!r}")
    return out


def _voxel_tree(offsets: np.ndarray, resolution_m: float, radius: float, inflation_m: float, points: int) -> _Voxels:
    """The voxel centres ``offsets`` (m, 3) [m] (the cloud's own frame) sorted into cells of
    :data:`CELL_VOXELS` voxels per edge and those into blocks of :data:`BLOCK_CELLS` cells per edge, with each
    cell's and block's centre (the middle of its voxel centres' bounding box) and the radius about it that
    holds its spheres of ``radius`` [m]."""
    cell = np.floor(offsets / (CELL_VOXELS * resolution_m)).astype(np.int64)
    cell -= cell.min(axis=0)
    block = cell // BLOCK_CELLS  # on integers: every cell lies in one block
    cell_key, block_key = _grid_key(cell), _grid_key(block)
    order = np.lexsort((cell_key, block_key))
    offsets, cell_key, block_key = offsets[order], cell_key[order], block_key[order]
    cell_first = np.flatnonzero(np.diff(cell_key) != 0) + 1
    cell_starts = np.concatenate([[0], cell_first]).astype(np.int64)
    block_first = np.flatnonzero(np.diff(block_key[cell_starts]) != 0) + 1  # in cells
    block_starts = np.concatenate([[0], block_first]).astype(np.int64)
    cell_mid, cell_radii = _bounding_spheres(offsets, cell_starts, radius)
    block_mid, block_radii = _bounding_spheres(offsets, cell_starts[block_starts], radius)
    return _Voxels(
        _frozen(offsets),
        _frozen(np.append(cell_starts, offsets.shape[0])),
        _frozen(cell_mid),
        _frozen(cell_radii),
        _frozen(np.append(block_starts, cell_starts.shape[0])),
        _frozen(block_mid),
        _frozen(block_radii),
        radius,
        float(np.linalg.norm(offsets, axis=1).max()) + radius,
        resolution_m,
        inflation_m,
        points,
    )


def _grid_key(index: np.ndarray) -> np.ndarray:
    """One int64 per row of non-negative grid indices ``index`` (n, 3), equal for equal rows."""
    dims = index.max(axis=0) + 1
    return (index[:, 0] * dims[1] + index[:, 1]) * dims[2] + index[:, 2]


def _bounding_spheres(points: np.ndarray, starts: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """For the runs of ``points`` (m, 3) [m] that begin at ``starts``, each run's middle (of its bounding box)
    and the radius [m] about it that holds the spheres of ``radius`` [m] around its points."""
    low = np.minimum.reduceat(points, starts, axis=0)
    high = np.maximum.reduceat(points, starts, axis=0)
    middle = (low + high) / 2
    counts = np.diff(np.append(starts, points.shape[0]))
    spread = np.linalg.norm(points - np.repeat(middle, counts, axis=0), axis=1)
    return middle, np.maximum.reduceat(spread, starts) + radius


#: Any obstacle shape.
Obstacle = Union[Sphere, Box, Capsule, Cylinder, ConvexMesh, HalfSpace, PointCloud]  # noqa: UP007 (isinstance needs it)

#: The obstacle classes, for ``isinstance`` checks.
OBSTACLE_TYPES: tuple[type, ...] = (Sphere, Box, Capsule, Cylinder, ConvexMesh, HalfSpace, PointCloud)


def check_obstacles(obstacles: object, name: str = "obstacles") -> tuple[Obstacle, ...]:
    """``obstacles`` as a tuple of shapes, or :class:`InvalidInputError` naming the first that is not one."""
    out = tuple(obstacles)  # type: ignore[call-overload]
    for i, obs in enumerate(out):
        if not isinstance(obs, OBSTACLE_TYPES):
            known = ", ".join(t.__name__ for t in OBSTACLE_TYPES)
            raise InvalidInputError(f"{name}[{i}] must be an obstacle shape ({known}). Got: {type(obs).__name__}")
    return out


#: Each shape's name in :func:`shape_to_dict`'s ``"type"`` (and in cell files).
SHAPE_NAMES: dict[type, str] = {
    Sphere: "sphere",
    Box: "box",
    Capsule: "capsule",
    Cylinder: "cylinder",
    ConvexMesh: "mesh",
    HalfSpace: "halfspace",
    PointCloud: "cloud",
}


def shape_to_dict(obstacle: Obstacle) -> dict:
    """An obstacle as plain JSON-able data: ``type`` (:data:`SHAPE_NAMES`), its dimensions, ``center``,
    ``rotation`` (3x3 rows, left out when it is the identity) and ``velocity`` [m, m/s];
    :func:`shape_from_dict` reads it back. A point cloud is its voxel spheres: ``voxels`` (their centres in the
    cloud's own frame, :attr:`PointCloud.voxels`), ``radius`` (:attr:`PointCloud.sphere_radius`),
    ``resolution_m`` and ``inflation_m``."""
    kind = SHAPE_NAMES[type(obstacle)]
    out: dict = {"type": kind}
    if isinstance(obstacle, HalfSpace):
        out.update(normal=obstacle.normal.tolist(), offset=obstacle.offset)
    elif isinstance(obstacle, PointCloud):
        out.update(
            voxels=obstacle.voxels.tolist(),
            radius=obstacle.sphere_radius,
            resolution_m=obstacle.resolution_m,
            inflation_m=obstacle.inflation_m,
            center=obstacle.center.tolist(),
        )
        if obstacle.rotation is not _IDENTITY and not np.array_equal(obstacle.rotation, _IDENTITY):
            out["rotation"] = obstacle.rotation.tolist()
    else:
        out["center"] = obstacle.center.tolist()
        if isinstance(obstacle, Sphere):
            out["radius"] = obstacle.radius
        elif isinstance(obstacle, Box):
            out["size"] = obstacle.size.tolist()
        elif isinstance(obstacle, Capsule | Cylinder):
            out.update(radius=obstacle.radius, length=obstacle.length)
        else:
            out["vertices"] = obstacle.vertices.tolist()
        if obstacle.rotation is not _IDENTITY and not np.array_equal(obstacle.rotation, _IDENTITY):
            out["rotation"] = obstacle.rotation.tolist()
    out["velocity"] = obstacle.velocity.tolist()
    return out


def shape_from_dict(data: dict) -> Obstacle:
    """The obstacle :func:`shape_to_dict` wrote; without ``"type"``, a sphere (``center``, ``radius``).

    Raises :class:`InvalidInputError` for an unknown type, a missing or unknown key, or bad dimensions.
    """
    if not isinstance(data, dict):
        raise InvalidInputError(f"an obstacle must be a table of its type and dimensions. Got: {data!r}")
    fields = dict(data)
    kind = fields.pop("type", "sphere")
    makers = {
        "sphere": (Sphere, ("center", "radius"), ("velocity",)),
        "box": (Box, ("center", "size"), ("rotation", "velocity")),
        "capsule": (Capsule, ("center", "radius", "length"), ("rotation", "velocity")),
        "cylinder": (Cylinder, ("center", "radius", "length"), ("rotation", "velocity")),
        "mesh": (ConvexMesh, ("vertices",), ("center", "rotation", "velocity")),
        "halfspace": (HalfSpace, ("normal", "offset"), ("velocity",)),
        "cloud": (
            _cloud_from_dict,
            ("voxels", "resolution_m"),
            ("radius", "inflation_m", "center", "rotation", "velocity"),
        ),
    }
    if kind not in makers:
        raise InvalidInputError(f"unknown obstacle type {kind!r}; known: {', '.join(makers)}")
    cls, required, optional = makers[kind]
    missing = [k for k in required if k not in fields]
    unknown = sorted(set(fields) - set(required) - set(optional))
    if missing or unknown:
        raise InvalidInputError(
            f"a {kind} needs {', '.join(required)} (optional: {', '.join(optional)}); "
            + (f"missing {', '.join(missing)}" if missing else f"unknown {', '.join(unknown)}")
        )
    return cls(**fields)


def _cloud_from_dict(
    voxels: object,
    resolution_m: float,
    radius: float | None = None,
    inflation_m: float = 0.0,
    center: object = None,
    rotation: object = None,
    velocity: object = None,
) -> PointCloud:
    """:meth:`PointCloud.from_voxels` of :func:`shape_to_dict`'s data; a ``radius`` that is given must be the
    one ``resolution_m`` and ``inflation_m`` make."""
    cloud = PointCloud.from_voxels(voxels, resolution_m, inflation_m, center, rotation, velocity)  # type: ignore[arg-type]
    if radius is not None and not math.isclose(float(radius), cloud.sphere_radius, rel_tol=1e-9, abs_tol=1e-12):
        raise InvalidInputError(
            f"a cloud's radius must be resolution_m * sqrt(3) / 2 + inflation_m = {cloud.sphere_radius!r}. "
            f"Got: {radius!r}"
        )
    return cloud
