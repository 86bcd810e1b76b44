"""Distances between the robot's collision capsules and the world, computed by Coal through Pinocchio.

Two queries, one geometry model:

* :meth:`CollisionModel.obstacle_distances` is the paper's ``d_obs`` feature: for each obstacle, the shortest
  distance to the robot's feature links (``robot.collision_layout.feature_links``; for a UR the paper's five
  moving links: upper arm, forearm, wrist 1, wrist 2, wrist 3 with any tool). Each obstacle has its own
  ``GeometryData`` with only its pairs active, so Coal's ``computeDistances`` returns the nearest pair
  directly and Python reads one result per obstacle.
* :meth:`CollisionModel.all_distances`: every (capsule, obstacle), (capsule end, table) and self-collision
  pair with the signed distance, both witness points and the normal (reads every pair: for tests and tools).
  A capsule meets the table through the two spheres at the ends of its segment (two pairs, ``PairInfo.end``):
  the smaller of their distances is the capsule's, and each is smooth where the capsule's is not.
* :meth:`CollisionModel.near_set` is the safety filter's query: the same pairs, grouped (one
  ``GeometryData`` per obstacle, one for the table, one for self-collision). Coal computes a group in a few
  microseconds and returns its nearest pair; Python reads the rest of a group only when that nearest pair is
  inside the influence distance, and reads witness points only for the pairs inside it. The result is a
  :class:`NearSet` of arrays (what the filter's vectorised rows take); :meth:`CollisionModel.near_pairs` gives
  the same pairs as a list of :class:`NearPair`.

Distances are between surfaces (capsule and sphere radii included) and signed: negative when the shapes
overlap. The paper measures from the obstacle centre to the link's centre line; ours is that distance minus
both radii, which is what a clearance means (``tests/test_collision.py`` checks the identity).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import coal
import numpy as np
import pinocchio as pin

from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot.geometry import CapsuleGeometry
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.shapes import Box, Capsule, ConvexMesh, Cylinder, HalfSpace, Obstacle, Sphere, check_obstacles

#: The default table: its top is the plane z = 0 that the robot base stands on.
TABLE_TOP = HalfSpace.table_top(0.0)


#: One of near_set's groups: (GeometryData, its results, member pair indices, kind, the members' results,
#: the obstacle index or -1).
_Group = tuple[pin.GeometryData, list[coal.DistanceResult], tuple[int, ...], str, list[coal.DistanceResult], int]


@dataclass(frozen=True)
class PairInfo:
    """What a row of :class:`Distances` refers to.

    Attributes:
        kind: ``"obstacle"``, ``"table"`` or ``"self"``.
        link: Link of the robot capsule (the pair's first shape).
        capsule: Name of that capsule.
        other: ``"obstacle_<i>"``, ``"table"``, or the name of the other robot capsule.
        other_link: Link of the other capsule for ``"self"`` pairs, else ``None``.
        obstacle: Obstacle index for ``"obstacle"`` pairs, else -1.
        end: For ``"table"`` pairs, which end of the capsule's segment (``"a"`` or ``"b"``) the pair's sphere
            sits on (see :class:`CollisionModel`); else ``""``.
    """

    kind: str
    link: str
    capsule: str
    other: str
    other_link: str | None = None
    obstacle: int = -1
    end: str = ""


class NearPair(NamedTuple):
    """One pair inside the influence distance, from :meth:`CollisionModel.near_pairs`.

    Attributes:
        index: Row of the pair in :attr:`CollisionModel.pairs`.
        distance: Signed surface distance [m].
        point_robot: Witness point on the robot capsule [m], shape (3,).
        point_other: Witness point on the other shape [m], shape (3,).
        normal: Unit vector from the robot capsule toward the other shape, shape (3,).
        info: What the pair is.
    """

    index: int
    distance: float
    point_robot: np.ndarray
    point_other: np.ndarray
    normal: np.ndarray
    info: PairInfo


#: Pair kinds, in the order :class:`NearSet` keeps them.
KINDS = ("obstacle", "table", "self")


class NearSet(NamedTuple):
    """The pairs inside the influence distance as arrays (k pairs), from :meth:`CollisionModel.near_set`.

    Rows are ordered by kind (obstacle pairs, then table, then self-collision); :meth:`of` selects one kind.

    Attributes:
        index: Row of each pair in :attr:`CollisionModel.pairs`, shape (k,).
        distance: Signed surface distance [m], shape (k,).
        point_robot: Witness point on the robot capsule [m], shape (k, 3).
        point_other: Witness point on the other shape [m], shape (k, 3); read from Coal for self pairs, and
            ``point_robot + distance * normal`` (the same point, as Coal places it) for obstacle and table pairs.
        normal: Coal's normal from the robot capsule toward the other shape, shape (k, 3).
        frame: Frame id of the robot capsule's link, shape (k,).
        other_frame: Frame id of the other capsule's link for self pairs, else -1, shape (k,).
        obstacle: Obstacle index for obstacle pairs, else -1, shape (k,).
        bounds: ``{kind: (start, stop)}``: the rows of each kind.
    """

    index: np.ndarray
    distance: np.ndarray
    point_robot: np.ndarray
    point_other: np.ndarray
    normal: np.ndarray
    frame: np.ndarray
    other_frame: np.ndarray
    obstacle: np.ndarray
    bounds: dict[str, tuple[int, int]]

    @property
    def size(self) -> int:
        """Number of pairs."""
        return int(self.index.shape[0])

    def of(self, kind: str) -> NearSet:
        """The pairs of one kind (views, no copies)."""
        start, stop = self.bounds.get(kind, (0, 0))
        cut = slice(start, stop)
        return NearSet(
            self.index[cut],
            self.distance[cut],
            self.point_robot[cut],
            self.point_other[cut],
            self.normal[cut],
            self.frame[cut],
            self.other_frame[cut],
            self.obstacle[cut],
            {kind: (0, stop - start)},
        )

    @classmethod
    def from_pairs(cls, pairs: Sequence[NearPair], frame_ids: dict[str, int]) -> NearSet:
        """A NearSet of ``pairs`` (sorted by kind), with frame ids from ``frame_ids`` (link name -> id)."""
        ordered = sorted(pairs, key=lambda p: KINDS.index(p.info.kind))
        bounds: dict[str, tuple[int, int]] = {}
        for row, p in enumerate(ordered):
            start, _ = bounds.get(p.info.kind, (row, row))
            bounds[p.info.kind] = (start, row + 1)
        k = len(ordered)
        return cls(
            np.array([p.index for p in ordered], dtype=int),
            np.array([p.distance for p in ordered], dtype=float),
            np.array([p.point_robot for p in ordered], dtype=float).reshape(k, 3),
            np.array([p.point_other for p in ordered], dtype=float).reshape(k, 3),
            np.array([p.normal for p in ordered], dtype=float).reshape(k, 3),
            np.array([frame_ids[p.info.link] for p in ordered], dtype=int),
            np.array([frame_ids[p.info.other_link] if p.info.other_link else -1 for p in ordered], dtype=int),
            np.array([p.info.obstacle for p in ordered], dtype=int),
            bounds,
        )


class Distances(NamedTuple):
    """Result of :meth:`CollisionModel.all_distances`, one row per pair (P pairs).

    Attributes:
        distance: Signed surface distance [m], shape (P,); negative when overlapping.
        point_robot: Witness point on the robot capsule [m], shape (P, 3).
        point_other: Witness point on the other shape [m], shape (P, 3).
        normal: Unit vector from the robot capsule toward the other shape, shape (P, 3): moving the other
            shape by ``delta * normal`` increases the distance by ``delta``.
        pairs: What each row is.
    """

    distance: np.ndarray
    point_robot: np.ndarray
    point_other: np.ndarray
    normal: np.ndarray
    pairs: tuple[PairInfo, ...]


def _levers(robot: RobotModel) -> np.ndarray:
    """Per capsule and joint velocity, the farthest the capsule's surface can be from that joint's origin [m]
    (:meth:`CollisionModel.pair_speeds`): along the chain, the fixed distances between consecutive joint
    origins from the joint to the capsule's own joint, plus the capsule's reach from its joint's origin; 0 for
    a joint that does not move it."""
    model = robot.model
    lever = np.zeros((len(robot.capsules), model.nv))
    for c_index, capsule in enumerate(robot.capsules):
        frame = model.frames[model.getFrameId(capsule.link)]  # its placement is relative to its joint
        ends = [frame.placement.act(np.asarray(end, dtype=float)) for end in (capsule.a, capsule.b)]
        along = max(float(np.linalg.norm(e)) for e in ends) + capsule.radius
        chain = [j for j in model.supports[frame.parentJoint] if j > 0]  # base to the capsule's joint
        child = None
        for j in reversed(chain):  # from the capsule's joint back to the base
            if child is not None:  # a joint's origin lies fixed in its parent's body: this far from the parent's
                along += float(np.linalg.norm(model.jointPlacements[child].translation))
            lever[c_index, model.idx_vs[j] : model.idx_vs[j] + model.nvs[j]] = along
            child = j
    return lever


def _capsule_object(robot: RobotModel, capsule: CapsuleGeometry) -> pin.GeometryObject:
    a, b = np.asarray(capsule.a, dtype=float), np.asarray(capsule.b, dtype=float)
    axis = b - a
    half_length = float(np.linalg.norm(axis)) / 2
    z = np.array([0.0, 0.0, 1.0])
    rotation = np.eye(3) if half_length == 0.0 else pin.Quaternion.FromTwoVectors(z, axis / (2 * half_length)).matrix()
    frame_id = robot.model.getFrameId(capsule.link)
    frame = robot.model.frames[frame_id]
    placement = frame.placement * pin.SE3(rotation, (a + b) / 2)
    shape = coal.Capsule(capsule.radius, 2 * half_length)  # Coal takes the full length of the segment
    return pin.GeometryObject(capsule.name, frame.parentJoint, frame_id, placement, shape)


def _end_sphere_object(robot: RobotModel, capsule: CapsuleGeometry, end: str) -> pin.GeometryObject:
    """The sphere of radius ``capsule.radius`` around one end (``"a"`` or ``"b"``) of the capsule's segment."""
    frame_id = robot.model.getFrameId(capsule.link)
    frame = robot.model.frames[frame_id]
    point = np.asarray(capsule.a if end == "a" else capsule.b, dtype=float)
    placement = frame.placement * pin.SE3(np.eye(3), point)
    return pin.GeometryObject(
        f"{capsule.name}_{end}", frame.parentJoint, frame_id, placement, coal.Sphere(capsule.radius)
    )


def _world_object(name: str, shape: coal.ShapeBase, translation: np.ndarray) -> pin.GeometryObject:
    return pin.GeometryObject(name, 0, 0, pin.SE3(np.eye(3), translation), shape)


def coal_shape(obstacle: Obstacle) -> coal.ShapeBase:
    """The Coal shape of an obstacle, in the obstacle's own frame (:func:`placement` places it)."""
    if isinstance(obstacle, Sphere):
        return coal.Sphere(obstacle.radius)
    if isinstance(obstacle, Box):
        return coal.Box(*obstacle.size.tolist())  # Coal takes the full edge lengths
    if isinstance(obstacle, Capsule):
        return coal.Capsule(obstacle.radius, obstacle.length)  # and the full length of the segment
    if isinstance(obstacle, Cylinder):
        return coal.Cylinder(obstacle.radius, obstacle.length)
    if isinstance(obstacle, ConvexMesh):
        cloud = coal.StdVec_Vec3s()
        for p in obstacle.vertices:
            cloud.append(p)
        return coal.Convex.convexHull(cloud, False, None)
    if isinstance(obstacle, HalfSpace):
        return coal.Halfspace(np.asarray(obstacle.normal), float(obstacle.offset))
    raise InvalidInputError(f"not an obstacle shape: {type(obstacle).__name__}")


def placement(obstacle: Obstacle) -> pin.SE3:
    """Where an obstacle's Coal shape sits in the base frame (the identity for a half-space, which Coal places
    by its own normal and offset)."""
    if isinstance(obstacle, HalfSpace):
        return pin.SE3.Identity()
    return pin.SE3(np.asarray(obstacle.rotation), np.asarray(obstacle.center))


class CollisionModel:
    """Coal geometry of a robot plus obstacles and a table half-space.

    Args:
        robot: The kinematic model; its ``data`` is shared (one FK serves both).
        obstacles: Obstacle shapes in the base frame (:mod:`ippo_ctrl.scene.shapes`). Change them any time with
            :meth:`set_obstacles`.
        table: The table as a half-space (default: the plane ``z = 0`` the base stands on); ``None`` for none.
        self_collision: Whether :meth:`all_distances` includes the wrist/tool against base and upper arm.
    """

    def __init__(
        self,
        robot: RobotModel,
        obstacles: Sequence[Obstacle] = (),
        table: HalfSpace | None = TABLE_TOP,
        self_collision: bool = True,
    ) -> None:
        self.robot = robot
        self.table = table
        self.self_collision = self_collision
        self._obstacles: tuple[Obstacle, ...] = ()
        self._lever = _levers(robot)  # pair_speeds' table: it depends on the robot alone
        self._build(check_obstacles(obstacles))

    # -- construction -----------------------------------------------------------------------------------------

    def _build(self, obstacles: tuple[Obstacle, ...]) -> None:
        robot = self.robot
        layout = robot.collision_layout
        gm = pin.GeometryModel()
        capsule_ids = [gm.addGeometryObject(_capsule_object(robot, c)) for c in robot.capsules]
        obstacle_ids = [
            gm.addGeometryObject(pin.GeometryObject(f"obstacle_{i}", 0, 0, placement(o), coal_shape(o)))
            for i, o in enumerate(obstacles)
        ]
        table_id = None
        if self.table is not None:
            shape = coal.Halfspace(np.asarray(self.table.normal), float(self.table.offset))
            table_id = gm.addGeometryObject(_world_object("table", shape, np.zeros(3)))

        pairs: list[PairInfo] = []
        for cid, cap in zip(capsule_ids, robot.capsules, strict=True):
            for k, oid in enumerate(obstacle_ids):
                gm.addCollisionPair(pin.CollisionPair(cid, oid))
                pairs.append(PairInfo("obstacle", cap.link, cap.name, f"obstacle_{k}", obstacle=k))
        if table_id is not None:
            # Each capsule meets the table through the spheres at its two ends: a capsule's distance to a
            # half-space is the smaller of theirs (exactly: it is linear along the segment), and each end's
            # distance is smooth, where the capsule's jumps from one end to the other as the capsule tilts
            # past level (its gradient changes at once, and a distance row sees the far end's approach only
            # when it is already nearest, too late to brake within the jerk limit).
            for cap in robot.capsules:
                if cap.link not in layout.table_exempt:
                    for end in ("a", "b"):
                        sphere_id = gm.addGeometryObject(_end_sphere_object(robot, cap, end))
                        gm.addCollisionPair(pin.CollisionPair(sphere_id, table_id))
                        pairs.append(PairInfo("table", cap.link, cap.name, "table", end=end))
        if self.self_collision:
            checked = set(layout.self_pairs)  # (link, other link), each pair once in its layout's order
            for cid, cap in zip(capsule_ids, robot.capsules, strict=True):
                for oid, other in zip(capsule_ids, robot.capsules, strict=True):
                    if (cap.link, other.link) in checked:
                        gm.addCollisionPair(pin.CollisionPair(cid, oid))
                        pairs.append(PairInfo("self", cap.link, cap.name, other.name, other_link=other.link))

        self.geometry_model = gm
        self.pairs: tuple[PairInfo, ...] = tuple(pairs)
        frame_of = robot.model.getFrameId
        self._pair_frame = np.array([frame_of(p.link) for p in pairs], dtype=int)
        self._pair_other_frame = np.array([frame_of(p.other_link) if p.other_link else -1 for p in pairs], dtype=int)
        self._pair_obstacle = np.array([p.obstacle for p in pairs], dtype=int)
        capsule_index = {c.name: i for i, c in enumerate(robot.capsules)}
        none = len(robot.capsules)
        self._pair_capsule = np.array([capsule_index[p.capsule] for p in pairs], dtype=int)
        self._pair_other_capsule = np.array(
            [capsule_index.get(p.other, none) if p.kind == "self" else none for p in pairs], dtype=int
        )
        self._all_data = pin.GeometryData(gm)
        for req in self._all_data.distanceRequests:
            req.enable_signed_distance = True
        # One GeometryData per obstacle with only (feature-link capsule, that obstacle) pairs active.
        feature_links = {link for group in layout.feature_links.values() for link in group}
        self._feature_data: list[pin.GeometryData] = []
        for k in range(len(obstacles)):
            gd = pin.GeometryData(gm)
            gd.deactivateAllCollisionPairs()
            for index, info in enumerate(pairs):
                if info.kind == "obstacle" and info.obstacle == k and info.link in feature_links:
                    gd.activateCollisionPair(index)
            self._feature_data.append(gd)
        # Coal's result vectors are views into the GeometryData: fetch them once, read them every call.
        # Plain lists of the result objects: indexing a list is cheaper than indexing the bound vector.
        self._feature_results = [list(gd.distanceResults) for gd in self._feature_data]
        self._all_results = self._all_data.distanceResults
        self._obstacle_ids = obstacle_ids
        self._set_obstacle_state(obstacles)
        self._groups_built: list[_Group] | None = None  # near_set's, built on its first call (envs never ask)

    @property
    def _groups(self) -> list[_Group]:
        """near_set's groups: one GeometryData per group (each obstacle, the table, self-collision) with its
        pairs active, as (GeometryData, its results, members, kind, the members' results, obstacle index or -1),
        in KINDS order."""
        if self._groups_built is not None:
            return self._groups_built
        pairs, gm = self.pairs, self.geometry_model
        groups: list[list[int]] = [
            [i for i, p in enumerate(pairs) if p.obstacle == k] for k in range(len(self._obstacle_ids))
        ]
        groups.append([i for i, p in enumerate(pairs) if p.kind == "table"])
        groups.append([i for i, p in enumerate(pairs) if p.kind == "self"])
        built = []
        for members in groups:
            if not members:
                continue
            gd = pin.GeometryData(gm)
            for req in gd.distanceRequests:
                req.enable_signed_distance = True
            gd.deactivateAllCollisionPairs()
            for index in members:
                gd.activateCollisionPair(index)
            # Plain lists of the (live) result objects, all and the group's own: cheaper than the bound vector.
            results = list(gd.distanceResults)
            own = [results[i] for i in members]
            built.append((gd, results, tuple(members), pairs[members[0]].kind, own, pairs[members[0]].obstacle))
        self._groups_built = built
        return built

    # -- obstacles ------------------------------------------------------------------------------------------------

    @property
    def obstacles(self) -> tuple[Obstacle, ...]:
        """The current obstacles (their velocities also as :attr:`obstacle_velocities`, (n, 3) [m/s], and
        :attr:`obstacles_moving`, whether any is non-zero)."""
        return self._obstacles

    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Replace the obstacles. The same count, kinds and sizes (``geometry_key``): only the poses change
        (cheap); else the geometry is rebuilt."""
        obstacles = check_obstacles(obstacles)
        same_shape = len(obstacles) == len(self._obstacles) and all(
            new.geometry_key == old.geometry_key for new, old in zip(obstacles, self._obstacles, strict=True)
        )
        if not same_shape:
            self._build(obstacles)
            return
        objects = self.geometry_model.geometryObjects
        for gid, obs in zip(self._obstacle_ids, obstacles, strict=True):
            objects[gid].placement = placement(obs)
        self._set_obstacle_state(obstacles)

    def surface_distances(self, point: np.ndarray) -> np.ndarray:
        """Per obstacle, the signed distance [m] from ``point`` (3,) [m] to its surface (negative inside)."""
        probe = coal.Sphere(1e-9)
        where = coal.Transform3s(np.eye(3), np.asarray(point, dtype=float))
        request = coal.DistanceRequest()
        request.enable_signed_distance = True
        out = np.empty(len(self._obstacles))
        objects = self.geometry_model.geometryObjects
        for k, gid in enumerate(self._obstacle_ids):
            obj = objects[gid]
            result = coal.DistanceResult()
            pose = coal.Transform3s(obj.placement.rotation, obj.placement.translation)
            out[k] = coal.distance(obj.geometry, pose, probe, where, request, result) + 1e-9
        return out

    def _set_obstacle_state(self, obstacles: tuple[Obstacle, ...]) -> None:
        self._obstacles = obstacles
        self.obstacle_velocities = np.array([o.velocity for o in obstacles], dtype=float).reshape(-1, 3)
        self.obstacles_moving = bool(np.any(self.obstacle_velocities))

    # -- queries --------------------------------------------------------------------------------------------------

    def obstacle_distances(self, q: object) -> np.ndarray:
        """The paper's ``d_obs``: per obstacle, the shortest surface distance [m] to the five moving links.

        Returns shape (n_obstacles,); empty without obstacles. Runs forward kinematics into the robot's
        ``data``, so ``robot.tcp_position_now()`` afterwards reads the TCP at the same ``q``.
        """
        return np.array(self._obstacle_distances(self.robot.check_q(q)))

    def _obstacle_distances(self, q: np.ndarray) -> list[float]:
        return [result.min_distance for result in self._nearest_to_obstacles(q)]

    def _obstacle_witnesses(self, q: np.ndarray) -> tuple[list[float], list[np.ndarray]]:
        """:meth:`_obstacle_distances` and, per obstacle, the point of the five links nearest to it [m]."""
        results = self._nearest_to_obstacles(q)
        return [r.min_distance for r in results], [r.getNearestPoint1() for r in results]

    def _obstacle_witness_pairs(
        self, q: np.ndarray
    ) -> tuple[list[float], list[np.ndarray], list[np.ndarray], np.ndarray]:
        """Per obstacle, its nearest (feature link, obstacle) pair at ``q``: the distance [m], the witness point
        on the link [m], Coal's normal from the link toward the obstacle, and the link's frame id (array)."""
        index = self._nearest_pairs(q)
        nearest = [self._feature_results[k][i] for k, i in enumerate(index)]
        return (
            [r.min_distance for r in nearest],
            [r.getNearestPoint1() for r in nearest],
            [r.normal for r in nearest],
            self._pair_frame[index],
        )

    def _nearest_to_obstacles(self, q: np.ndarray) -> list[coal.DistanceResult]:
        """Per obstacle, Coal's result for its nearest (feature link, obstacle) pair at ``q`` (live views,
        valid until the next query)."""
        # results[k][index[k]] for each obstacle k; map is the cheapest form of it on this hot path
        return list(map(list.__getitem__, self._feature_results, self._nearest_pairs(q)))

    def _nearest_pairs(self, q: np.ndarray) -> list[int]:
        """Per obstacle, the index (in :attr:`pairs`) of its nearest (feature link, obstacle) pair at ``q``; the
        results of ``_feature_results`` hold their distances afterwards. The hot path of every env step and
        control cycle: one Pinocchio call per obstacle does the work (the first also runs FK into the robot's
        ``data``)."""
        model, data, gm = self.robot.model, self.robot.data, self.geometry_model
        if not self._feature_data:
            pin.forwardKinematics(model, data, q)
            return []
        first, *rest = self._feature_data
        index = [pin.computeDistances(model, data, gm, first, q)]
        for gd in rest:
            pin.updateGeometryPlacements(model, data, gm, gd)
            index.append(pin.computeDistances(gm, gd))
        return index

    def all_distances(self, q: object) -> Distances:
        """Every pair's signed distance, witness points and normal at ``q`` [rad] (see :class:`Distances`)."""
        q = self.robot.check_q(q)
        pin.computeDistances(self.robot.model, self.robot.data, self.geometry_model, self._all_data, q)
        results = self._all_results
        if not self.pairs:
            empty = np.empty((0, 3))
            return Distances(np.empty(0), empty, empty.copy(), empty.copy(), self.pairs)
        return Distances(
            np.array([r.min_distance for r in results]),
            np.array([r.getNearestPoint1() for r in results]),
            np.array([r.getNearestPoint2() for r in results]),
            np.array([r.normal for r in results]),
            self.pairs,
        )

    def near_set(
        self,
        q: object,
        influence_m: float,
        jacobians: bool = False,
        obstacle_reach_m: np.ndarray | None = None,
        pair_reach_m: np.ndarray | None = None,
    ) -> tuple[float, NearSet]:
        """The smallest signed distance [m] over all pairs and every pair closer than ``influence_m`` [m].

        Runs forward kinematics at ``q`` [rad] into the robot's ``data``; with ``jacobians`` it runs
        ``computeJointJacobians`` and ``updateFramePlacements`` instead, so that frame Jacobians can be read
        at ``q`` afterwards (what the safety filter needs next). ``obstacle_reach_m`` (n_obstacles,) widens
        the influence distance of each obstacle's pairs by that much [m] (a moving obstacle's);
        ``pair_reach_m`` (one per pair of :attr:`pairs`) widens each pair's by its own amount [m]
        (:meth:`pair_speeds` times a time: how far the arm closes it).
        Returns ``(inf, empty)`` without pairs.
        """
        q = self.robot.check_q(q)
        model, data, gm = self.robot.model, self.robot.data, self.geometry_model
        if jacobians:
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
        else:
            pin.forwardKinematics(model, data, q)
        nearest = math.inf
        index: list[int] = []
        dist: list[float] = []
        p_robot: list[np.ndarray] = []
        p_other: list[np.ndarray] = []
        normal: list[np.ndarray] = []
        bounds: dict[str, tuple[int, int]] = {}
        for gd, results, members, kind, mine, obstacle in self._groups:
            pin.updateGeometryPlacements(model, data, gm, gd)
            best = results[pin.computeDistances(gm, gd)].min_distance
            if best < nearest:
                nearest = best
            reach = influence_m
            if obstacle_reach_m is not None and obstacle >= 0:
                reach += obstacle_reach_m[obstacle]
            own = None
            if pair_reach_m is not None:
                own = (pair_reach_m[list(members)] + reach).tolist()
                if best >= max(own):
                    continue
            elif best >= reach:
                continue
            start = bounds[kind][0] if kind in bounds else len(index)
            both = kind == "self"  # the other witness point moves only for self pairs; else p_o = p_r + d n
            for m, (i, res) in enumerate(zip(members, mine, strict=True)):
                d = res.min_distance
                if d < (reach if own is None else own[m]):
                    index.append(i)
                    dist.append(d)
                    p_robot.append(res.getNearestPoint1())
                    normal.append(res.normal)
                    if both:
                        p_other.append(res.getNearestPoint2())
            bounds[kind] = (start, len(index))
        k = len(index)
        if k == 0:
            empty = np.empty((0, 3))
            none = np.empty(0, dtype=int)
            return nearest, NearSet(none, np.empty(0), empty, empty, empty, none, none, none, {})
        rows = np.array(index)
        distance, point, direction = np.array(dist), np.array(p_robot), np.array(normal)
        other = point + distance[:, None] * direction
        if p_other:
            start, stop = bounds["self"]
            other[start:stop] = p_other
        return nearest, NearSet(
            rows,
            distance,
            point,
            other,
            direction,
            self._pair_frame[rows],
            self._pair_other_frame[rows],
            self._pair_obstacle[rows],
            bounds,
        )

    def pair_speeds(self, qd: np.ndarray) -> np.ndarray:
        """Per pair of :attr:`pairs`, a bound [m/s] on how fast joint velocity ``qd`` [rad/s] can close it,
        whatever the configuration: the bound on its robot capsule's surface speed (and, for a self pair, the
        other capsule's too). Joint ``i`` moves a point at most ``|qd_i| r_i`` fast, ``r_i`` the point's
        distance from the joint's origin, which is at most the sum of the (fixed) distances from joint ``i``'s
        origin along the chain to the capsule's joint, plus the capsule's farthest surface point from that
        joint's origin; those sums are :attr:`_lever` (n capsules, nv), built once."""
        per_capsule = np.zeros(self._lever.shape[0] + 1)  # the last: no other capsule
        per_capsule[:-1] = self._lever @ np.abs(qd)
        return per_capsule[self._pair_capsule] + per_capsule[self._pair_other_capsule]

    def near_pairs(self, q: object, influence_m: float) -> tuple[float, list[NearPair]]:
        """:meth:`near_set` as a list of :class:`NearPair` (for tools and tests; the filter uses the arrays)."""
        nearest, near = self.near_set(q, influence_m)
        pairs = self.pairs
        return nearest, [
            NearPair(int(i), float(d), a, b, n, pairs[i])
            for i, d, a, b, n in zip(
                near.index.tolist(), near.distance, near.point_robot, near.point_other, near.normal, strict=True
            )
        ]

    def min_distance(self, q: object) -> float:
        """Smallest signed distance [m] over all pairs (``inf`` when there are none)."""
        q = self.robot.check_q(q)
        if not self.pairs:
            return float("inf")
        nearest = pin.computeDistances(self.robot.model, self.robot.data, self.geometry_model, self._all_data, q)
        return float(self._all_results[nearest].min_distance)
