"""Distances between the robot's collision capsules and the world, computed by Coal through Pinocchio.

The pairs come in groups, each a small Pinocchio ``GeometryModel`` with its own ``GeometryData``: one per
obstacle (every robot capsule against that obstacle), and one model of the robot alone for the table and the
self-collision pairs (a group each). Coal computes a group in a few microseconds and returns its nearest
pair; memory and the cost of a rebuild grow linearly with the obstacle count.

* :meth:`CollisionModel.obstacle_distances` is the paper's ``d_obs`` feature: for each obstacle, the shortest
  distance to the robot's feature links (``robot.collision_layout.feature_links``; for a UR the paper's five
  moving links: upper arm, forearm, wrist 1, wrist 2, wrist 3 with any tool): one ``GeometryData`` per
  obstacle with only those pairs active, so Python reads one result per obstacle.
* :meth:`CollisionModel.all_distances`: every (capsule, obstacle), (capsule end, table) and self-collision
  pair with the signed distance, both witness points and the normal (reads every pair: for tests and tools).
  A capsule meets the table through the two spheres at the ends of its segment (two pairs, ``PairInfo.end``):
  the smaller of their distances is the capsule's, and each is smooth where the capsule's is not.
* :meth:`CollisionModel.near_set` is the safety filter's query: Python reads the rest of a group only when its
  nearest pair is inside the influence distance, and reads witness points only for the pairs inside it. The
  result is a :class:`NearSet` of arrays (what the filter's vectorised rows take);
  :meth:`CollisionModel.near_pairs` gives the same pairs as a list of :class:`NearPair`.
* :meth:`CollisionModel.min_distance`: the smallest distance over every pair (the final guard's check).

**Broadphase.** With more than :data:`BROADPHASE_FROM` obstacles, :meth:`~CollisionModel.near_set` and
:meth:`~CollisionModel.min_distance` first bound every obstacle's distance from below in numpy: the distance
from its ``center`` to each capsule's segment, less the capsule's radius and the obstacle's
``bounding_radius``. Only the obstacles whose bound is inside the influence distance (for ``near_set``) or
under the smallest exact distance found so far (for ``min_distance``, taken in the order of the bounds) reach
Coal, so the cost of a cycle follows the obstacles near the arm, not the scene's size.

**Point clouds.** A :class:`~ippo_ctrl.scene.shapes.PointCloud` has no Coal geometry: its group evaluates
the same pairs (every capsule against the cloud, rows ``c * n + k`` as for any obstacle) with the compiled
kernel of :mod:`ippo_ctrl.robot.cloud` over its voxel spheres, and hands the callers results that read as
Coal's do. Every query visits a group through one interface (:mod:`ippo_ctrl.robot.groups`: a
:class:`~ippo_ctrl.robot.groups.CoalGroup` or a :class:`~ippo_ctrl.robot.groups.CloudGroup`), so no query has
a branch of its own for clouds. A new cloud in place of a cloud (any other obstacle unchanged) swaps the
cloud's arrays in: no model is rebuilt and :attr:`CollisionModel.pairs` stays the same object.

Distances are between surfaces (capsule and sphere radii included) and signed: negative when the shapes
overlap (for overlapping convex shapes, minus the penetration depth). The paper measures from the obstacle
centre to the link's centre line; ours is that distance minus both radii, which is what a clearance means
(``tests/test_collision.py`` checks the identity).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import coal
import numpy as np
import pinocchio as pin

from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot.cloud import CapsuleSegments
from ippo_ctrl.robot.geometry import CapsuleGeometry
from ippo_ctrl.robot.groups import CloudGroup, CoalGroup, coal_shape, model_key, placement
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.robot.pairs import KINDS, Distances, NearPair, NearSet, PairInfo
from ippo_ctrl.scene.shapes import HalfSpace, Obstacle, PointCloud, check_obstacles

__all__ = ["KINDS", "TABLE_TOP", "CollisionModel", "Distances", "NearPair", "NearSet", "PairInfo"]

#: The default table: its top is the plane z = 0 that the robot base stands on.
TABLE_TOP = HalfSpace.table_top(0.0)

#: With more obstacles than this, queries bound each obstacle's distance in numpy first (module docstring);
#: with fewer, the bound costs more than the Coal calls it would save.
BROADPHASE_FROM = 8


def _closer(
    model: pin.Model, data: pin.Data, group: CoalGroup | CloudGroup, nearest: float, row: int
) -> tuple[float, int]:
    """``group``'s distances at the placements in ``data``: its smallest distance [m] and pair row where that
    is below ``nearest``, else ``(nearest, row)`` as given."""
    i = group.compute(model, data, nearest, True)
    d = group.results[i].min_distance
    return (d, group.row_of[i]) if d < nearest else (nearest, row)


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


class CollisionModel:
    """Coal geometry of a robot plus obstacles and a table half-space.

    Args:
        robot: The kinematic model; its ``data`` is shared (one FK serves both).
        obstacles: Obstacle shapes in the base frame (:mod:`ippo_ctrl.scene.shapes`). Change them any time with
            :meth:`set_obstacles`.
        table: The table as a half-space (default: the plane ``z = 0`` the base stands on); ``None`` for none.
            Change it with :meth:`set_table`.
        self_collision: Whether the wrist and tool are checked against the base and upper arm (the robot's
            ``collision_layout.self_pairs``).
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
        #: The pair of the last :meth:`min_distance` (a row of :attr:`pairs`; -1: none).
        self.nearest_pair = -1
        self._lever = _levers(robot)  # pair_speeds' table: it depends on the robot alone
        self._capsule_objects = [_capsule_object(robot, c) for c in robot.capsules]
        feature_links = {link for group in robot.collision_layout.feature_links.values() for link in group}
        self._feature_capsules = [i for i, c in enumerate(robot.capsules) if c.link in feature_links]
        # The broadphase's capsules: each one's joint, its placement there (segment along z), half-length, radius.
        self._capsule_joint = [obj.parentJoint for obj in self._capsule_objects]
        self._capsule_rot = np.array([obj.placement.rotation for obj in self._capsule_objects]).reshape(-1, 3, 3)
        self._capsule_pos = np.array([obj.placement.translation for obj in self._capsule_objects]).reshape(-1, 3)
        half = np.array([obj.geometry.halfLength for obj in self._capsule_objects])
        self._capsule_axis = self._capsule_rot[:, :, 2] * half[:, None]  # centre to an end, in the joint frame
        self._inv_uu = 1.0 / np.maximum(4.0 * half**2, 1e-18)
        self._capsule_radius = np.array([c.radius for c in robot.capsules])
        self._joints = sorted(set(self._capsule_joint))
        self._joint_of_capsule = np.array([self._joints.index(j) for j in self._capsule_joint], dtype=int)
        # The point clouds' kernels place the same segments (ippo_ctrl.robot.cloud), once per query's q.
        self._segments = CapsuleSegments(
            robot.model, np.array(self._capsule_joint), self._capsule_pos, self._capsule_axis, self._capsule_radius
        )
        self._build_robot()
        self._build(check_obstacles(obstacles))

    # -- construction -----------------------------------------------------------------------------------------

    def _build_robot(self) -> None:
        """The robot's own model: its capsules, the spheres at the ends of each capsule that meets the table,
        the table, and the table and self-collision pairs (rows after every obstacle pair)."""
        robot = self.robot
        layout = robot.collision_layout
        gm = pin.GeometryModel()
        capsule_ids = [gm.addGeometryObject(obj) for obj in self._capsule_objects]
        pairs: list[PairInfo] = []
        table_pairs: list[int] = []
        if self.table is not None:
            shape = coal.Halfspace(np.asarray(self.table.normal), float(self.table.offset))
            table_id = gm.addGeometryObject(pin.GeometryObject("table", 0, 0, pin.SE3.Identity(), shape))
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
                        table_pairs.append(len(pairs))
                        pairs.append(PairInfo("table", cap.link, cap.name, "table", end=end))
        self_pairs: list[int] = []
        if self.self_collision:
            checked = set(layout.self_pairs)  # (link, other link), each pair once in its layout's order
            for cid, cap in zip(capsule_ids, robot.capsules, strict=True):
                for oid, other in zip(capsule_ids, robot.capsules, strict=True):
                    if (cap.link, other.link) in checked:
                        gm.addCollisionPair(pin.CollisionPair(cid, oid))
                        self_pairs.append(len(pairs))
                        pairs.append(PairInfo("self", cap.link, cap.name, other.name, other_link=other.link))
        self._robot_gm = gm
        self._robot_pairs = tuple(pairs)
        self._robot_active = {"table": table_pairs, "self": self_pairs}

    def _obstacle_model(self, k: int, obstacle: Obstacle) -> pin.GeometryModel:
        """Obstacle ``k``'s model: every robot capsule (pair ``c`` is capsule ``c``) and the obstacle, last."""
        gm = pin.GeometryModel()
        for obj in self._capsule_objects:
            gm.addGeometryObject(obj)
        oid = gm.addGeometryObject(pin.GeometryObject(f"obstacle_{k}", 0, 0, placement(obstacle), coal_shape(obstacle)))
        for c in range(len(self._capsule_objects)):
            gm.addCollisionPair(pin.CollisionPair(c, oid))
        return gm

    def _build(self, obstacles: tuple[Obstacle, ...]) -> None:
        robot = self.robot
        n, n_caps = len(obstacles), len(robot.capsules)
        # Rows: the obstacle pairs capsule by capsule (row c * n + k: capsule c, obstacle k), then the robot's.
        pairs = [
            PairInfo("obstacle", cap.link, cap.name, f"obstacle_{k}", obstacle=k)
            for cap in robot.capsules
            for k in range(n)
        ]
        pairs.extend(self._robot_pairs)
        self.pairs: tuple[PairInfo, ...] = tuple(pairs)
        frame_of = robot.model.getFrameId
        self._pair_frame = np.array([frame_of(p.link) for p in pairs], dtype=int)
        self._pair_other_frame = np.array([frame_of(p.other_link) if p.other_link else -1 for p in pairs], dtype=int)
        self._pair_obstacle = np.array([p.obstacle for p in pairs], dtype=int)
        capsule_index = {c.name: i for i, c in enumerate(robot.capsules)}
        self._pair_capsule = np.array([capsule_index[p.capsule] for p in pairs], dtype=int)
        self._pair_other_capsule = np.array(
            [capsule_index.get(p.other, n_caps) if p.kind == "self" else n_caps for p in pairs], dtype=int
        )
        self._obstacle_groups = [self._obstacle_group(k, o, n) for k, o in enumerate(obstacles)]
        offset = n * n_caps
        robot_groups = []
        for kind in ("table", "self"):
            active = self._robot_active[kind]
            if active:
                members = [offset + i for i, p in enumerate(self._robot_pairs) if p.kind == kind]
                robot_groups.append(CoalGroup(self._robot_gm, active, members, kind, -1))
        self._robot_groups = robot_groups
        self._groups = [*self._obstacle_groups, *robot_groups]  # in KINDS order
        self._set_obstacle_state(obstacles)

    def _obstacle_group(self, k: int, obstacle: Obstacle, n: int) -> CoalGroup | CloudGroup:
        """Obstacle ``k``'s group (of ``n`` obstacles): every capsule ``c`` against it, rows ``c * n + k``, with
        the feature links' pairs for ``d_obs``; a cloud's is computed by its kernel, any other shape's by Coal."""
        every = range(len(self._capsule_objects))
        members = [c * n + k for c in every]
        if isinstance(obstacle, PointCloud):
            return CloudGroup(obstacle, self._segments, members, k, self._feature_capsules)
        return CoalGroup(self._obstacle_model(k, obstacle), every, members, "obstacle", k, self._feature_capsules)

    # -- obstacles and table ----------------------------------------------------------------------------------------

    @property
    def obstacles(self) -> tuple[Obstacle, ...]:
        """The current obstacles (their velocities also as :attr:`obstacle_velocities`, (n, 3) [m/s], and
        :attr:`obstacles_moving`, whether any is non-zero)."""
        return self._obstacles

    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Replace the obstacles. The same count, kinds and sizes (``geometry_key``; any point cloud in place of
        a point cloud): only the poses change, and a cloud's arrays (cheap: no model is rebuilt and
        :attr:`pairs` stays the same); else the obstacles' models are rebuilt (linear in their count)."""
        obstacles = check_obstacles(obstacles)
        same_shape = len(obstacles) == len(self._obstacles) and all(
            model_key(new) == model_key(old) for new, old in zip(obstacles, self._obstacles, strict=True)
        )
        if not same_shape:
            self._build(obstacles)
            return
        for group, obs in zip(self._obstacle_groups, obstacles, strict=True):
            group.place(obs)
        self._set_obstacle_state(obstacles)

    def _set_obstacle_state(self, obstacles: tuple[Obstacle, ...]) -> None:
        self._obstacles = obstacles
        self.obstacle_velocities = np.array([o.velocity for o in obstacles], dtype=float).reshape(-1, 3)
        self.obstacles_moving = bool(np.any(self.obstacle_velocities))
        self._centers = np.array([o.center for o in obstacles], dtype=float).reshape(-1, 3)
        self._bounds = np.array([o.bounding_radius for o in obstacles], dtype=float)

    def set_table(self, table: HalfSpace | None) -> None:
        """Replace the table (a half-space, e.g. ``HalfSpace.table_top(height)``; ``None`` for none): a rebuild."""
        if table is not None and not isinstance(table, HalfSpace):
            raise InvalidInputError(f"table must be a HalfSpace or None. Got: {type(table).__name__}")
        self.table = table
        self._build_robot()
        self._build(self._obstacles)

    def surface_distances(self, point: np.ndarray) -> np.ndarray:
        """Per obstacle, the signed distance [m] from ``point`` (3,) [m] to its surface (negative inside)."""
        return np.array([group.surface_distance(point) for group in self._obstacle_groups], dtype=float)

    # -- queries --------------------------------------------------------------------------------------------------

    def _lower_bounds(self) -> np.ndarray:
        """Per obstacle, a lower bound [m] on its distance to the arm at the configuration of the robot's
        ``data`` (after forward kinematics): centre to each capsule's segment, less both bounding radii."""
        oMi = self.robot.data.oMi
        pose = np.array([oMi[j].homogeneous for j in self._joints])[self._joint_of_capsule]  # (C, 4, 4)
        mid = np.einsum("cij,cj->ci", pose[:, :3, :3], self._capsule_pos) + pose[:, :3, 3]
        axis = np.einsum("cij,cj->ci", pose[:, :3, :3], self._capsule_axis)  # half-length included
        a, u = mid - axis, 2.0 * axis
        w = self._centers[:, None, :] - a
        t = np.clip(np.einsum("nci,ci->nc", w, u) * self._inv_uu, 0.0, 1.0)
        gap = w - t[..., None] * u
        d = np.sqrt(np.einsum("nci,nci->nc", gap, gap)) - self._capsule_radius
        return d.min(axis=1) - self._bounds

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
        capsule = self._nearest_capsules(q)
        nearest = [group.feature_results[c] for group, c in zip(self._obstacle_groups, capsule, strict=True)]
        n = len(capsule)
        rows = [c * n + k for k, c in enumerate(capsule)]
        return (
            [r.min_distance for r in nearest],
            [r.getNearestPoint1() for r in nearest],
            [r.normal for r in nearest],
            self._pair_frame[rows],
        )

    def _nearest_to_obstacles(self, q: np.ndarray) -> list[coal.DistanceResult]:
        """Per obstacle, Coal's result for its nearest (feature link, obstacle) pair at ``q`` (live views,
        valid until the next query)."""
        # results[k][capsule[k]] for each obstacle k; map is the cheapest form of it on this hot path
        every = [group.feature_results for group in self._obstacle_groups]
        return list(map(list.__getitem__, every, self._nearest_capsules(q)))

    def _nearest_capsules(self, q: np.ndarray) -> list[int]:
        """Per obstacle, the capsule of its nearest (feature link, obstacle) pair at ``q``; each group's
        ``feature_results`` hold their distances afterwards. The hot path of every env step and control
        cycle: one call per obstacle does the work (the first also runs FK into the robot's ``data``)."""
        model, data = self.robot.model, self.robot.data
        groups = self._obstacle_groups
        if not groups:
            pin.forwardKinematics(model, data, q)
            return []
        self._segments.at(q)
        index = [groups[0].nearest_feature(model, data, q)]
        for group in groups[1:]:
            index.append(group.nearest_feature(model, data))
        return index

    def all_distances(self, q: object) -> Distances:
        """Every pair's signed distance, witness points and normal at ``q`` [rad] (see :class:`Distances`)."""
        q = self.robot.check_q(q)
        model, data = self.robot.model, self.robot.data
        pin.forwardKinematics(model, data, q)
        self._segments.at(q)
        k = len(self.pairs)
        out = Distances(np.empty(k), np.empty((k, 3)), np.empty((k, 3)), np.empty((k, 3)), self.pairs)
        for group in self._groups:
            group.compute(model, data)
            for row, res in zip(group.members, group.own, strict=True):
                out.distance[row] = res.min_distance
                out.point_robot[row] = res.getNearestPoint1()
                out.point_other[row] = res.getNearestPoint2()
                out.normal[row] = res.normal
        return out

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
        Returns ``(inf, empty)`` without pairs. With the broadphase (module docstring), an obstacle it leaves
        out counts toward the smallest distance with its lower bound, which is beyond its influence distance:
        the smallest distance is exact whenever it is inside an influence distance.
        """
        q = self.robot.check_q(q)
        model, data = self.robot.model, self.robot.data
        if jacobians:
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
        else:
            pin.forwardKinematics(model, data, q)
        self._segments.at(q)
        nearest = math.inf
        groups = self._groups
        if len(self._obstacle_groups) > BROADPHASE_FROM:
            bound = self._lower_bounds()
            reach = np.full(bound.shape, influence_m)
            if obstacle_reach_m is not None:
                reach += obstacle_reach_m
            if pair_reach_m is not None:
                n = len(self._obstacle_groups)
                reach += pair_reach_m[: n * len(self._capsule_objects)].reshape(-1, n).max(axis=0)
            far = bound >= reach
            if far.any():
                nearest = float(bound[far].min())
                groups = [g for g, out in zip(self._obstacle_groups, far.tolist(), strict=True) if not out]
                groups += self._robot_groups
        index: list[int] = []
        dist: list[float] = []
        p_robot: list[np.ndarray] = []
        p_other: list[np.ndarray] = []
        normal: list[np.ndarray] = []
        bounds: dict[str, tuple[int, int]] = {}
        for group in groups:
            kind, obstacle = group.kind, group.obstacle
            reach_k = influence_m
            if obstacle_reach_m is not None and obstacle >= 0:
                reach_k += obstacle_reach_m[obstacle]
            own = None
            if pair_reach_m is not None:
                own = (pair_reach_m[list(group.members)] + reach_k).tolist()
                cutoff = max(own)
            else:
                cutoff = reach_k
            best = group.results[group.compute(model, data, cutoff)].min_distance
            if best < nearest:
                nearest = best
            if best >= cutoff:
                continue
            start = bounds[kind][0] if kind in bounds else len(index)
            both = kind == "self"  # the other witness point moves only for self pairs; else p_o = p_r + d n
            for m, (i, res) in enumerate(zip(group.members, group.own, strict=True)):
                d = res.min_distance
                if d < (reach_k if own is None else own[m]):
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
        """Smallest signed distance [m] over all pairs (``inf`` when there are none); exact, with or without
        the broadphase (which visits the obstacles in the order of their bounds and stops at the first whose
        bound is no smaller than the distance found). Its pair is then :attr:`nearest_pair` (a row of
        :attr:`pairs`, -1 for none) and :meth:`nearest_pair_name` names it."""
        q = self.robot.check_q(q)
        model, data = self.robot.model, self.robot.data
        pin.forwardKinematics(model, data, q)
        self._segments.at(q)
        nearest, row = math.inf, -1
        for group in self._robot_groups:
            nearest, row = _closer(model, data, group, nearest, row)
        groups = self._obstacle_groups
        if len(groups) <= BROADPHASE_FROM:
            for group in groups:
                nearest, row = _closer(model, data, group, nearest, row)
        else:
            bound = self._lower_bounds()
            for k in np.argsort(bound).tolist():
                if bound[k] >= nearest:
                    break
                nearest, row = _closer(model, data, groups[k], nearest, row)
        self.nearest_pair = row
        return float(nearest)

    def nearest_pair_name(self) -> str:
        """The pair of the last :meth:`min_distance`, as ``"<capsule>-<other>"`` (``"forearm_tube-obstacle_1"``,
        ``"wrist_3-table"``); '' when there was none."""
        if self.nearest_pair < 0:
            return ""
        info = self.pairs[self.nearest_pair]
        return f"{info.capsule}-{info.other}"
