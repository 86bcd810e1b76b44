"""Clearances from first principles, for tests only: the capsules placed by forward kinematics on a RobotModel of
the oracle's own, then point-segment (obstacles), end-height (table) and segment-segment (self) distances in
numpy. No Coal, no ``CollisionModel``: the library's distance machinery is what it checks.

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
from ippo_ctrl.scene.shapes import Sphere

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

    def clearances(self, q: np.ndarray, obstacles: Sequence[Sphere] = ()) -> Clearances:
        """The smallest obstacle, table and self clearance [m] at ``q`` [rad] (obstacles: every capsule)."""
        a, b = self.segments(q)
        obstacle = np.inf
        for o in obstacles:
            d = point_segment_distances(np.asarray(o.center, dtype=float), a, b) - self.radius - o.radius
            obstacle = min(obstacle, float(d.min()))
        low = np.minimum(a[:, 2], b[:, 2]) - self.radius
        table = float(low[self._table].min())
        i, j = self._self_i, self._self_j
        self_d = segment_distances(a[i], b[i], a[j], b[j]) - self.radius[i] - self.radius[j]
        return Clearances(obstacle, table, float(self_d.min()) if self_d.size else np.inf)
