"""Distances between the robot's capsules and a point cloud's voxel spheres
(:class:`~ippo_ctrl.scene.shapes.PointCloud`) in compiled kernels: what Coal computes for the other shapes,
for a cloud of thousands of spheres.

A capsule ``c`` (the segment ``a_c``-``b_c`` [m], radius ``r_c``) and a sphere ``j`` (centre ``v_j``, radius
``R``, every sphere of a cloud alike) are ``|v_j - p| - r_c - R`` apart, ``p`` the point of the segment nearest
``v_j``; their unit normal from the capsule toward the sphere is ``n = (v_j - p) / |v_j - p|``, and the
witness points are ``p + r_c n`` on the capsule and ``v_j - R n`` on the sphere (negative distances where
they overlap, the witnesses then crossed over), as Coal gives them for a capsule and a sphere. A capsule's
distance to the cloud is its smallest over the spheres.

**Culling.** The cloud's spheres come in cells, and its cells in blocks
(:attr:`~ippo_ctrl.scene.shapes.PointCloud.cell_centers`, ``block_centers``), each with a radius that holds
its spheres, so ``|centre to the segment| - r_c - radius`` bounds the distance to every sphere in it from
below. Per capsule, :func:`cloud_distances` visits the blocks in the order of their bounds, and stops at the
first whose bound is no smaller than the distance found so far (or than the caller's ``cutoff``); in a
block, it visits the spheres of the cells whose bound is under that distance. So the spheres far from the
arm cost one bound per block, and those nearer one per cell. A capsule with no sphere nearer than
``cutoff`` gets a lower bound of at least ``cutoff`` as its distance (the larger of ``cutoff`` and its
smallest block bound) and NaN witnesses: a caller that asks for a cutoff reads witnesses only below it.

**Segments.** :class:`CapsuleSegments` places the capsules' segments at a configuration ``q``: by its own
compiled forward kinematics (:func:`joint_poses`) when every joint of the model turns about or slides along
a fixed axis (the UR arms and the Panda: reading Pinocchio's placements through its bindings costs more than
the whole cloud query), else from Pinocchio's ``data.oMi`` after its forward kinematics, as
:meth:`~ippo_ctrl.robot.collision.CollisionModel._lower_bounds` does in numpy.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pinocchio as pin
from numba import njit

from ippo_ctrl.scene.shapes import PointCloud

#: The joints :func:`joint_poses` knows, by Pinocchio's ``shortname()``: (kind, axis); kind 1 turns about the
#: axis, 2 slides along it (the unaligned joints carry their own axis).
_JOINTS = {
    "JointModelRX": (1, (1.0, 0.0, 0.0)),
    "JointModelRY": (1, (0.0, 1.0, 0.0)),
    "JointModelRZ": (1, (0.0, 0.0, 1.0)),
    "JointModelRevoluteUnaligned": (1, None),
    "JointModelPX": (2, (1.0, 0.0, 0.0)),
    "JointModelPY": (2, (0.0, 1.0, 0.0)),
    "JointModelPZ": (2, (0.0, 0.0, 1.0)),
    "JointModelPrismaticUnaligned": (2, None),
}


@njit(cache=True)
def joint_poses(
    q: np.ndarray,
    kind: np.ndarray,
    axis: np.ndarray,
    idx_q: np.ndarray,
    parent: np.ndarray,
    placement: np.ndarray,
    poses: np.ndarray,
) -> None:
    """Forward kinematics: every joint's placement in the base frame (4x4) into ``poses`` (J, 4, 4), as
    Pinocchio's ``data.oMi``: ``poses[j] = poses[parent[j]] placement[j] X_j(q[idx_q[j]])``, ``X_j`` a turn
    about (``kind`` 1) or a slide along (``kind`` 2) the unit ``axis[j]`` of the joint's frame; joint 0 (the
    universe) is the identity."""
    for r in range(4):
        for s in range(4):
            poses[0, r, s] = 1.0 if r == s else 0.0
    m = np.empty((4, 4))
    for j in range(1, kind.shape[0]):
        up = poses[parent[j]]
        for r in range(4):
            for s in range(4):
                m[r, s] = up[r, 0] * placement[j, 0, s] + up[r, 1] * placement[j, 1, s]
                m[r, s] += up[r, 2] * placement[j, 2, s] + up[r, 3] * placement[j, 3, s]
        x, y, z = axis[j, 0], axis[j, 1], axis[j, 2]
        v = q[idx_q[j]]
        out = poses[j]
        if kind[j] == 1:  # Rodrigues: R = cos I + sin [k]x + (1 - cos) k k^T
            c, s_ = math.cos(v), math.sin(v)
            w = 1.0 - c
            rot = np.empty((3, 3))
            rot[0, 0], rot[0, 1], rot[0, 2] = c + w * x * x, w * x * y - s_ * z, w * x * z + s_ * y
            rot[1, 0], rot[1, 1], rot[1, 2] = w * x * y + s_ * z, c + w * y * y, w * y * z - s_ * x
            rot[2, 0], rot[2, 1], rot[2, 2] = w * x * z - s_ * y, w * y * z + s_ * x, c + w * z * z
            for r in range(3):
                for s in range(3):
                    out[r, s] = m[r, 0] * rot[0, s] + m[r, 1] * rot[1, s] + m[r, 2] * rot[2, s]
                out[r, 3] = m[r, 3]
        else:
            for r in range(3):
                for s in range(3):
                    out[r, s] = m[r, s]
                out[r, 3] = m[r, 3] + v * (m[r, 0] * x + m[r, 1] * y + m[r, 2] * z)
        out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0


@njit(cache=True)
def capsule_segments(
    poses: np.ndarray, joint_of: np.ndarray, mid: np.ndarray, half_axis: np.ndarray, a: np.ndarray, b: np.ndarray
) -> None:
    """Each capsule's segment ends in the base frame [m] into ``a``, ``b`` (C, 3): capsule ``c`` sits on the
    joint whose placement is ``poses[joint_of[c]]`` (4x4, homogeneous), its segment's middle at ``mid[c]``
    and its half-axis (middle to end ``b``) ``half_axis[c]``, both in that joint's frame [m]."""
    for c in range(joint_of.shape[0]):
        t = poses[joint_of[c]]
        for i in range(3):
            m = t[i, 3] + t[i, 0] * mid[c, 0] + t[i, 1] * mid[c, 1] + t[i, 2] * mid[c, 2]
            h = t[i, 0] * half_axis[c, 0] + t[i, 1] * half_axis[c, 1] + t[i, 2] * half_axis[c, 2]
            a[c, i] = m - h
            b[c, i] = m + h


@njit(cache=True)
def _segment_gap(
    ax: float, ay: float, az: float, ux: float, uy: float, uz: float, inv_uu: float, vx: float, vy: float, vz: float
) -> tuple[float, float]:
    """For the segment from ``a`` along ``u`` (``inv_uu`` = 1 / |u|^2, 0 for a point), the parameter ``t`` in
    [0, 1] of its point nearest ``v`` and the squared distance [m^2] from there to ``v``."""
    wx, wy, wz = vx - ax, vy - ay, vz - az
    t = (wx * ux + wy * uy + wz * uz) * inv_uu
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    gx, gy, gz = wx - t * ux, wy - t * uy, wz - t * uz
    return t, gx * gx + gy * gy + gz * gz


@njit(cache=True)
def placed_segments(
    q: np.ndarray,
    kind: np.ndarray,
    axis: np.ndarray,
    idx_q: np.ndarray,
    parent: np.ndarray,
    placement: np.ndarray,
    poses: np.ndarray,
    joint_of: np.ndarray,
    mid: np.ndarray,
    half_axis: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
) -> None:
    """:func:`joint_poses` at ``q``, then :func:`capsule_segments` from them: one compiled call."""
    joint_poses(q, kind, axis, idx_q, parent, placement, poses)
    capsule_segments(poses, joint_of, mid, half_axis, a, b)


@njit(cache=True)
def _row(points: np.ndarray, i: int) -> tuple[float, float, float]:
    """Row ``i`` of ``points`` (n, 3) as three floats."""
    return points[i, 0], points[i, 1], points[i, 2]


@njit(cache=True)
def cloud_distances(
    a: np.ndarray,
    b: np.ndarray,
    radius: np.ndarray,
    capsules: np.ndarray,
    spheres: np.ndarray,
    sphere_radius: float,
    cell_start: np.ndarray,
    cell_centers: np.ndarray,
    cell_radii: np.ndarray,
    block_start: np.ndarray,
    block_centers: np.ndarray,
    block_radii: np.ndarray,
    cutoff: float,
    nearest_only: bool,
    distance: np.ndarray,
    point_robot: np.ndarray,
    point_other: np.ndarray,
    normal: np.ndarray,
) -> int:
    """For each capsule ``c`` of ``capsules`` (indices into ``a``, ``b``, ``radius``: the segments [m] and
    radii [m]), its signed distance [m] to the nearest sphere of the cloud (``spheres`` (m, 3) [m], all of
    radius ``sphere_radius``, grouped into cells by ``cell_start``, with their ``cell_centers`` and
    ``cell_radii``, and the cells into blocks by ``block_start``, with ``block_centers`` and ``block_radii``)
    into ``distance[c]``, the witness points [m] into ``point_robot[c]`` (on the capsule) and
    ``point_other[c]`` (on the sphere) and the unit normal from the capsule toward the sphere into
    ``normal[c]``; module docstring for the culling and ``cutoff`` [m]. With ``nearest_only`` the capsules
    are taken in the order of their smallest block bound and each one's cutoff is also the smallest distance
    found so far: only the nearest capsule's row is then sure to be exact. Returns the capsule of the smallest
    distance (-1 when ``capsules`` is empty)."""
    n_blocks = block_centers.shape[0]
    n_caps = capsules.shape[0]
    bound = np.empty((n_caps, n_blocks))
    low = np.empty(n_caps)
    for k in range(n_caps):
        c = capsules[k]
        ax, ay, az = a[c, 0], a[c, 1], a[c, 2]
        ux, uy, uz = b[c, 0] - ax, b[c, 1] - ay, b[c, 2] - az
        uu = ux * ux + uy * uy + uz * uz
        inv_uu = 1.0 / uu if uu > 1e-18 else 0.0
        smallest = math.inf
        for i in range(n_blocks):
            _, g2 = _segment_gap(ax, ay, az, ux, uy, uz, inv_uu, *_row(block_centers, i))
            bound[k, i] = math.sqrt(g2) - radius[c] - block_radii[i]
            smallest = min(smallest, bound[k, i])
        low[k] = smallest
    best_capsule = -1
    best_overall = math.inf
    for k in np.argsort(low) if nearest_only else np.arange(n_caps):
        c = capsules[k]
        ax, ay, az = a[c, 0], a[c, 1], a[c, 2]
        ux, uy, uz = b[c, 0] - ax, b[c, 1] - ay, b[c, 2] - az
        uu = ux * ux + uy * uy + uz * uz
        inv_uu = 1.0 / uu if uu > 1e-18 else 0.0
        reach = radius[c] + sphere_radius
        own_cutoff = min(cutoff, best_overall) if nearest_only else cutoff
        best = own_cutoff
        best_j = -1
        best_t = 0.0
        row = bound[k]
        while True:  # the block of the nearest bound not yet visited: over once a bound reaches the best
            i = np.argmin(row)
            if not row[i] < best:
                break
            row[i] = math.inf
            for cell in range(block_start[i], block_start[i + 1]):
                near = best + radius[c] + cell_radii[cell]  # the cell's centre must be nearer than this
                if near <= 0.0:
                    continue
                _, g2 = _segment_gap(ax, ay, az, ux, uy, uz, inv_uu, *_row(cell_centers, cell))
                if not g2 < near * near:
                    continue
                limit = best + reach  # a sphere nearer than best has its centre within this of the segment
                if limit <= 0.0:
                    break
                limit2 = limit * limit
                for j in range(cell_start[cell], cell_start[cell + 1]):
                    t, g2 = _segment_gap(ax, ay, az, ux, uy, uz, inv_uu, *_row(spheres, j))
                    if g2 < limit2:
                        limit2 = g2
                        best_j = j
                        best_t = t
                if best_j >= 0:
                    best = math.sqrt(limit2) - reach
        if best_j < 0:  # no sphere within the cutoff: a lower bound of at least it stands in, no witnesses
            distance[c] = max(low[k], own_cutoff)
            for i in range(3):
                point_robot[c, i] = math.nan
                point_other[c, i] = math.nan
                normal[c, i] = math.nan
        else:
            px, py, pz = ax + best_t * ux, ay + best_t * uy, az + best_t * uz
            nx, ny, nz = spheres[best_j, 0] - px, spheres[best_j, 1] - py, spheres[best_j, 2] - pz
            gap = math.sqrt(nx * nx + ny * ny + nz * nz)
            if gap > 1e-12:
                nx, ny, nz = nx / gap, ny / gap, nz / gap
            else:  # the sphere's centre on the segment: any direction across it
                nx, ny, nz = uy, -ux, 0.0  # u x (0, 0, 1)
                s = math.sqrt(nx * nx + ny * ny)
                if s > 1e-12:
                    nx, ny = nx / s, ny / s
                else:
                    nx, ny, nz = 1.0, 0.0, 0.0
            distance[c] = gap - reach
            r = radius[c]
            point_robot[c, 0], point_robot[c, 1], point_robot[c, 2] = px + r * nx, py + r * ny, pz + r * nz
            point_other[c, 0] = spheres[best_j, 0] - sphere_radius * nx
            point_other[c, 1] = spheres[best_j, 1] - sphere_radius * ny
            point_other[c, 2] = spheres[best_j, 2] - sphere_radius * nz
            normal[c, 0], normal[c, 1], normal[c, 2] = nx, ny, nz
        if distance[c] < best_overall:
            best_overall = distance[c]
            best_capsule = c
    return best_capsule


class CapsuleSegments:
    """The robot's capsule segments in the base frame at the configuration of the last :meth:`at` (module
    docstring), placed on demand by :meth:`place` and kept until the next :meth:`at`.

    Args:
        model: The robot's Pinocchio model.
        joint_of: Per capsule, the joint that carries it (an index of ``model.joints``), shape (C,).
        mid: Per capsule, its segment's middle in its joint's frame [m], shape (C, 3).
        half_axis: Per capsule, from the middle to the segment's end ``b`` in its joint's frame [m], (C, 3).
        radius: Per capsule, its radius [m], shape (C,).
    """

    def __init__(
        self, model: pin.Model, joint_of: np.ndarray, mid: np.ndarray, half_axis: np.ndarray, radius: np.ndarray
    ) -> None:
        self.joint_of = np.ascontiguousarray(joint_of, dtype=np.int64)
        self.mid = np.ascontiguousarray(mid, dtype=np.float64)
        self.half_axis = np.ascontiguousarray(half_axis, dtype=np.float64)
        self.radius = np.ascontiguousarray(radius, dtype=np.float64)
        #: The segments' ends [m], (C, 3) each, as of the last :meth:`place`.
        self.a = np.zeros((len(self.radius), 3))
        self.b = np.zeros((len(self.radius), 3))
        n = model.njoints
        self._poses = np.zeros((n, 4, 4))
        self._kind = np.zeros(n, dtype=np.int64)
        self._axis = np.zeros((n, 3))
        self._idx_q = np.zeros(n, dtype=np.int64)
        self._parent = np.array([max(p, 0) for p in model.parents], dtype=np.int64)
        self._placement = np.array([m.homogeneous for m in model.jointPlacements]).reshape(n, 4, 4)
        #: Whether :func:`joint_poses` places every joint (else Pinocchio's ``data.oMi`` is read).
        self.compiled = True
        for j in range(1, n):
            joint = model.joints[j]
            kind, axis = _JOINTS.get(joint.shortname(), (0, None))
            if kind == 0:
                self.compiled = False
                break
            self._kind[j] = kind
            self._axis[j] = axis if axis is not None else np.asarray(joint.extract().axis, dtype=float)
            self._idx_q[j] = joint.idx_q
        self._q = np.zeros(model.nq)  # the kernels' own copy: one array type, however the caller's q comes
        self._placed = False

    def at(self, q: np.ndarray) -> None:
        """The configuration [rad] of the next :meth:`place` (the robot's ``data`` holds its forward kinematics
        by then); nothing is computed yet."""
        self._q[:] = q
        self._placed = False

    def place(self, data: pin.Data) -> None:
        """The segments at the configuration of the last :meth:`at`, once per :meth:`at` (``data``: the robot's
        Pinocchio data after forward kinematics at it, read only where :attr:`compiled` is false)."""
        if self._placed:
            return
        if self.compiled:
            placed_segments(
                self._q,
                self._kind,
                self._axis,
                self._idx_q,
                self._parent,
                self._placement,
                self._poses,
                self.joint_of,
                self.mid,
                self.half_axis,
                self.a,
                self.b,
            )
        else:
            oMi = data.oMi
            for j in set(self.joint_of.tolist()):
                self._poses[j] = oMi[j].homogeneous
            capsule_segments(self._poses, self.joint_of, self.mid, self.half_axis, self.a, self.b)
        self._placed = True


class CloudResults:
    """One evaluation's per-capsule results against a cloud (C capsules): ``distance`` [m] (C,), the witness
    points ``point_robot`` and ``point_other`` [m] (C, 3) and ``normal`` (C, 3), rows valid for the capsules
    last evaluated (:func:`cloud_distances`); ``results`` views each row as Coal's ``DistanceResult`` reads."""

    def __init__(self, capsules: int) -> None:
        self.distance = np.full(capsules, np.inf)
        self.point_robot = np.zeros((capsules, 3))
        self.point_other = np.zeros((capsules, 3))
        self.normal = np.zeros((capsules, 3))
        self.results = [CloudResult(self, c) for c in range(capsules)]

    def evaluate(
        self,
        a: np.ndarray,
        b: np.ndarray,
        radius: np.ndarray,
        capsules: np.ndarray,
        cloud: object,
        cutoff: float,
        nearest_only: bool,
    ) -> int:
        """:func:`cloud_distances` of ``capsules`` (indices into the segments ``a``-``b`` [m] and ``radius``
        [m]) against ``cloud`` (a :class:`~ippo_ctrl.scene.shapes.PointCloud`); returns the nearest capsule."""
        return cloud_distances(
            a,
            b,
            radius,
            capsules,
            cloud.sphere_centers,  # type: ignore[attr-defined]
            cloud.sphere_radius,  # type: ignore[attr-defined]
            cloud.cell_start,  # type: ignore[attr-defined]
            cloud.cell_centers,  # type: ignore[attr-defined]
            cloud.cell_radii,  # type: ignore[attr-defined]
            cloud.block_start,  # type: ignore[attr-defined]
            cloud.block_centers,  # type: ignore[attr-defined]
            cloud.block_radii,  # type: ignore[attr-defined]
            cutoff,
            nearest_only,
            self.distance,
            self.point_robot,
            self.point_other,
            self.normal,
        )


class CloudResult:
    """Row ``c`` of a :class:`CloudResults`, read as a Coal ``DistanceResult`` is: ``min_distance`` [m],
    ``getNearestPoint1()`` (on the capsule), ``getNearestPoint2()`` (on the cloud) [m] and ``normal`` (copies)."""

    __slots__ = ("_c", "_of")

    def __init__(self, of: CloudResults, c: int) -> None:
        self._of = of
        self._c = c

    @property
    def min_distance(self) -> float:
        """The signed distance [m]."""
        return float(self._of.distance[self._c])

    def getNearestPoint1(self) -> np.ndarray:  # noqa: N802 (Coal's name)
        """The witness point on the capsule [m], (3,)."""
        return self._of.point_robot[self._c].copy()

    def getNearestPoint2(self) -> np.ndarray:  # noqa: N802 (Coal's name)
        """The witness point on the cloud's nearest sphere [m], (3,)."""
        return self._of.point_other[self._c].copy()

    @property
    def normal(self) -> np.ndarray:
        """The unit normal from the capsule toward the cloud, (3,)."""
        return self._of.normal[self._c].copy()


def warm_up() -> float:
    """Compile (or load from numba's disk cache) every kernel of this module, on a throwaway one-joint model and a
    two-point cloud, with the array types the collision model passes; returns the time it took [s]. The first
    cloud query of a process costs this otherwise (about a second from the cache on a busy machine, several on a
    fresh install): call it before a real-time loop that will be handed point clouds."""
    start = time.perf_counter()
    model = pin.Model()
    model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "turn")
    segments = CapsuleSegments(model, np.ones(1), np.zeros((1, 3)), np.array([[0.0, 0.0, 0.1]]), np.full(1, 0.05))
    data = model.createData()
    pin.forwardKinematics(model, data, np.zeros(1))
    for compiled in (True, False):
        segments.compiled = compiled
        segments.at(np.zeros(1))
        segments.place(data)
    cloud = PointCloud(np.array([[0.3, 0.0, 0.0], [0.5, 0.1, 0.0]]))
    every = np.zeros(1, dtype=np.int64)
    for cutoff, nearest_only in ((math.inf, False), (0.1, True)):
        CloudResults(1).evaluate(segments.a, segments.b, segments.radius, every, cloud, cutoff, nearest_only)
    return time.perf_counter() - start
