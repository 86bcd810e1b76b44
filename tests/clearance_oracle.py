"""Clearances from first principles, for tests only: the capsules placed by forward kinematics on a RobotModel of
the oracle's own, then point-segment (spheres), end-height (table) and segment-segment (self) distances in
numpy, and for every other obstacle shape its signed distance function (:func:`shape_sdf`) minimised along
each capsule's segment (:func:`segment_shape_distances`). No Coal, no ``CollisionModel``: the library's
distance machinery is what it checks.

Which capsules meet the table and which pairs can collide with each other is typed in again here on purpose
(not imported from ``ippo_ctrl.robot.collision``), so a change there that drops a pair shows up as a
disagreement instead of being inherited.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.shapes import Box, Capsule, ConvexMesh, Cylinder, HalfSpace, Obstacle, Sphere

#: Links that stand on the table by design (the base and the shoulder): never checked against it.
TABLE_EXEMPT = ("base_link", "shoulder_link")
#: Self-collision: any capsule on the wrist (and tool) against any on the base, shoulder or upper arm.
WRIST = ("wrist_1_link", "wrist_2_link", "wrist_3_link", "tool_link")
BODY = ("base_link", "shoulder_link", "upper_arm_link")
#: The Panda (``RobotModel.from_name("panda")``): the base, the first link (it turns about the vertical) and
#: the second (its capsule lies on joint 2's axis, so its height never changes) stand clear of the table; the
#: SRDF of example-robot-data leaves the hand, the fingers and links 5-7 checked against links 0-2, and the
#: fingers against link 5.
PANDA_TABLE_EXEMPT = ("panda_link0", "panda_link1", "panda_link2")
PANDA_MOVING = ("panda_link5", "panda_link6", "panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger")
PANDA_SELF = (
    *((a, b) for a in ("panda_link0", "panda_link1", "panda_link2") for b in PANDA_MOVING),
    ("panda_link5", "panda_leftfinger"),
    ("panda_link5", "panda_rightfinger"),
)


class Clearances(NamedTuple):
    """Smallest signed surface distance of each kind [m] (``inf`` when the kind has no pair)."""

    obstacle: float
    table: float
    self: float


def segment_distances(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance [m] between segments ``a``-``b`` and ``c``-``d``, row by row (k, 3) -> (k,).

    Ericson, Real-Time Collision Detection, 5.1.9: the closest points ``a + s (b - a)`` and ``c + t (d - c)``,
    clamped to both segments.
    """
    u, v, w = b - a, d - c, a - c
    uu, vv, uv = np.einsum("ij,ij->i", u, u), np.einsum("ij,ij->i", v, v), np.einsum("ij,ij->i", u, v)
    uw, vw = np.einsum("ij,ij->i", u, w), np.einsum("ij,ij->i", v, w)
    denom = uu * vv - uv * uv
    parallel = denom <= 1e-12 * uu * vv
    s = np.where(parallel, 0.0, np.clip((uv * vw - vv * uw) / np.where(parallel, 1.0, denom), 0.0, 1.0))
    t = (uv * s + vw) / vv
    below, above = t < 0.0, t > 1.0
    s = np.where(below, np.clip(-uw / uu, 0.0, 1.0), np.where(above, np.clip((uv - uw) / uu, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    gap = (a + s[:, None] * u) - (c + t[:, None] * v)
    return np.sqrt(np.einsum("ij,ij->i", gap, gap))


def point_segment_distances(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance [m] from the point ``p`` (3,) to each segment ``a``-``b`` (k, 3) -> (k,)."""
    u = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, u) / np.einsum("ij,ij->i", u, u), 0.0, 1.0)
    gap = p - (a + t[:, None] * u)
    return np.sqrt(np.einsum("ij,ij->i", gap, gap))


def _triangle_distances(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Distance [m] from each point ``p`` (m, 3) to each triangle ``a b c`` (f, 3) -> (m, f): to its plane where
    the point's projection falls inside it, else to the nearest of its edges."""
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rel = p[:, None, :] - a[None]  # (m, f, 3)
    height = np.einsum("mfi,fi->mf", rel, n)
    proj = p[:, None, :] - height[..., None] * n[None]
    inside = np.ones(height.shape, dtype=bool)
    for u, v in ((a, b), (b, c), (c, a)):  # the projection is on the inner side of every edge
        inside &= np.einsum("mfi,fi->mf", np.cross(v - u, proj - u[None]), n) >= 0
    edges = np.full(height.shape, np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        w = v - u
        t = np.clip(np.einsum("mfi,fi->mf", p[:, None, :] - u[None], w) / np.einsum("fi,fi->f", w, w), 0.0, 1.0)
        gap = p[:, None, :] - (u[None] + t[..., None] * w[None])
        edges = np.minimum(edges, np.linalg.norm(gap, axis=2))
    return np.where(inside, np.abs(height), edges)


def shape_sdf(obstacle: Obstacle, points: np.ndarray) -> np.ndarray:
    """Signed distance [m] from each point (m, 3) to ``obstacle``'s surface (negative inside), from its
    definition in :mod:`ippo_ctrl.scene.shapes`: textbook formulas in the shape's own frame."""
    p = np.atleast_2d(np.asarray(points, dtype=float))
    if isinstance(obstacle, HalfSpace):
        return p @ obstacle.normal - obstacle.offset
    local = (p - obstacle.center) @ obstacle.rotation  # rows: R^T (p - c)
    if isinstance(obstacle, Sphere):
        return np.linalg.norm(local, axis=1) - obstacle.radius
    if isinstance(obstacle, Box):
        q = np.abs(local) - obstacle.size / 2
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    if isinstance(obstacle, Capsule):
        half = obstacle.length / 2
        axis = np.zeros_like(local)
        axis[:, 2] = np.clip(local[:, 2], -half, half)
        return np.linalg.norm(local - axis, axis=1) - obstacle.radius
    if isinstance(obstacle, Cylinder):
        q = np.stack(
            [np.hypot(local[:, 0], local[:, 1]) - obstacle.radius, np.abs(local[:, 2]) - obstacle.length / 2], 1
        )
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    if isinstance(obstacle, ConvexMesh):
        v, f = obstacle.vertices, obstacle.faces
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        n = np.cross(b - a, c - a)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        planes = np.einsum("mi,fi->mf", local, n) - np.einsum("fi,fi->f", a, n)[None]
        inner = planes.max(axis=1)
        outside = _triangle_distances(local, a, b, c).min(axis=1)
        return np.where(inner <= 0, inner, outside)
    raise TypeError(f"not an obstacle shape: {type(obstacle).__name__}")


def segment_shape_distances(obstacle: Obstacle, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The smallest signed distance [m] from each segment ``a``-``b`` (k, 3) to ``obstacle``, and the point of
    each segment where it is reached (k, 3). The signed distance of a convex shape is convex along a segment, so
    a golden-section search over the segment's parameter finds its minimum (to 2e-7 of the segment's length);
    a half-space's is linear, so one of the ends."""
    u = b - a
    if isinstance(obstacle, HalfSpace):
        fa, fb = shape_sdf(obstacle, a), shape_sdf(obstacle, b)
        return np.minimum(fa, fb), np.where((fa <= fb)[:, None], a, b)
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    lo, hi = np.zeros(a.shape[0]), np.ones(a.shape[0])
    t1, t2 = hi - ratio, lo + ratio
    f1, f2 = shape_sdf(obstacle, a + t1[:, None] * u), shape_sdf(obstacle, a + t2[:, None] * u)
    for _ in range(32):
        left = f1 <= f2  # the minimum lies in [lo, t2]: t2 moves to t1, a new t1 is evaluated
        hi = np.where(left, t2, hi)
        lo = np.where(left, lo, t1)
        new_t = np.where(left, hi - ratio * (hi - lo), lo + ratio * (hi - lo))
        f_new = shape_sdf(obstacle, a + new_t[:, None] * u)
        t2, f2, t1, f1 = (
            np.where(left, t1, new_t),
            np.where(left, f1, f_new),
            np.where(left, new_t, t2),
            np.where(left, f_new, f2),
        )
    t = (lo + hi) / 2
    point = a + t[:, None] * u
    return shape_sdf(obstacle, point), point


class ClearanceOracle:
    """Surface distances of a robot's capsules to obstacle spheres, the table ``z = 0`` and each other.

    Args:
        name: A shipped robot (``RobotModel.from_name``: a UR, or ``"panda"``); the oracle loads its own copy.
    """

    def __init__(self, name: str = "ur5e") -> None:
        self.robot = RobotModel.from_name(name)
        caps = self.robot.capsules
        self._frames = [self.robot.model.getFrameId(c.link) for c in caps]
        self._a = np.array([c.a for c in caps], dtype=float)
        self._b = np.array([c.b for c in caps], dtype=float)
        self.radius = np.array([c.radius for c in caps])
        self.links = tuple(c.link for c in caps)
        self.names = tuple(c.name for c in caps)
        if name == "panda":
            exempt, checked = PANDA_TABLE_EXEMPT, set(PANDA_SELF)
        else:
            exempt, checked = TABLE_EXEMPT, {(a, b) for a in WRIST for b in BODY}
        self._table = np.array([link not in exempt for link in self.links])
        pairs = [(i, j) for i, li in enumerate(self.links) for j, lj in enumerate(self.links) if (li, lj) in checked]
        self._self_i = np.array([i for i, _ in pairs], dtype=int)
        self._self_j = np.array([j for _, j in pairs], dtype=int)

    def segments(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both ends of every capsule's segment in the base frame [m], each (k, 3), at ``q`` [rad]."""
        model, data = self.robot.model, self.robot.data
        pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
        rot = np.array([data.oMf[f].rotation for f in self._frames])
        pos = np.array([data.oMf[f].translation for f in self._frames])
        return np.einsum("kij,kj->ki", rot, self._a) + pos, np.einsum("kij,kj->ki", rot, self._b) + pos

    def obstacle_distances(self, q: np.ndarray, obstacle: Obstacle) -> np.ndarray:
        """Each capsule's signed surface distance [m] to one obstacle at ``q`` [rad], (k,)."""
        return self._to_obstacle(*self.segments(q), obstacle, np.inf)

    def _to_obstacle(self, a: np.ndarray, b: np.ndarray, obstacle: Obstacle, exact_below_m: float) -> np.ndarray:
        """Each capsule's distance to ``obstacle``: exact where it is under ``exact_below_m``, else a lower bound
        that is at least that (from the sphere around the shape's centre that holds it)."""
        if isinstance(obstacle, Sphere):
            return point_segment_distances(obstacle.center, a, b) - self.radius - obstacle.radius
        if isinstance(obstacle, HalfSpace):  # exact and cheap: the nearer end
            return segment_shape_distances(obstacle, a, b)[0] - self.radius
        bound = point_segment_distances(obstacle.center, a, b) - obstacle.bounding_radius - self.radius
        out = bound.copy()
        near = bound < exact_below_m
        if near.any():
            out[near] = segment_shape_distances(obstacle, a[near], b[near])[0] - self.radius[near]
        return out

    def clearances(
        self, q: np.ndarray, obstacles: Sequence[Obstacle] = (), exact_below_m: float = np.inf
    ) -> Clearances:
        """The smallest obstacle, table and self clearance [m] at ``q`` [rad] (obstacles: every capsule). An
        obstacle clearance of ``exact_below_m`` [m] or more may be a lower bound (cheaper: exact distances to
        non-spheres are a search)."""
        a, b = self.segments(q)
        obstacle = np.inf
        for o in obstacles:
            obstacle = min(obstacle, float(self._to_obstacle(a, b, o, exact_below_m).min()))
        low = np.minimum(a[:, 2], b[:, 2]) - self.radius
        table = float(low[self._table].min())
        i, j = self._self_i, self._self_j
        self_d = segment_distances(a[i], b[i], a[j], b[j]) - self.radius[i] - self.radius[j]
        return Clearances(obstacle, table, float(self_d.min()) if self_d.size else np.inf)
