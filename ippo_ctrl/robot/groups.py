"""The groups of pairs :class:`~ippo_ctrl.robot.collision.CollisionModel` evaluates, behind one interface.

A group is one obstacle's pairs (every robot capsule against it; pair ``c`` is capsule ``c``) or the robot's own
table or self pairs. Every query of the collision model visits its groups through the same few members, so no
query has a branch of its own for any shape:

* ``compute(model, data, cutoff, nearest_only)``: the distances at the joint placements after forward kinematics,
  into ``results`` (one per pair, read as Coal's ``DistanceResult``: ``min_distance``, ``getNearestPoint1()``,
  ``getNearestPoint2()``, ``normal``); returns the index of the nearest;
* ``nearest_feature(model, data, q)``: the feature links' pairs alone, into ``feature_results`` (the ``d_obs``
  feature);
* ``place(obstacle)``: the obstacle moved, or another of the same :func:`model_key`;
* ``surface_distance(point)``: from a point to the obstacle's surface;
* ``members`` (each pair's row of ``CollisionModel.pairs``), ``own`` (the active pairs' results, in that
  order), ``row_of`` (per result, its row), ``kind`` and ``obstacle`` (the obstacle's index, -1 for the robot's).

:class:`CoalGroup` is a small Pinocchio ``GeometryModel`` with its ``GeometryData``, computed by Coal;
:class:`CloudGroup` a :class:`~ippo_ctrl.scene.shapes.PointCloud`'s, computed by the compiled kernel of
:mod:`ippo_ctrl.robot.cloud` over the cloud's voxel spheres (a capsule outside a ``cutoff`` gets a lower bound
and no witness points; Coal computes every pair exactly and ignores it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import coal
import numpy as np
import pinocchio as pin

from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot.cloud import CapsuleSegments, CloudResults
from ippo_ctrl.scene.shapes import Box, Capsule, ConvexMesh, Cylinder, HalfSpace, Obstacle, PointCloud, Sphere


class CoalGroup:
    """One group of pairs: its geometry model and data, the Coal results of its active pairs (``own``, in
    order) and their rows in :attr:`CollisionModel.pairs` (``members``); ``obstacle`` is the obstacle's
    index, or -1 for the table and self groups. An obstacle's group also has ``feature_data`` (a
    ``GeometryData`` with only the feature links' pairs on, unsigned: the ``d_obs`` feature) and its results
    (``feature_results``, one per capsule)."""

    __slots__ = (
        "data",
        "feature_data",
        "feature_results",
        "gm",
        "kind",
        "members",
        "obstacle",
        "own",
        "results",
        "row_of",
    )

    def __init__(
        self,
        gm: pin.GeometryModel,
        active: Sequence[int],
        members: Sequence[int],
        kind: str,
        obstacle: int,
        features: Sequence[int] = (),
    ) -> None:
        self.gm = gm
        self.data = geometry_data(gm, active, signed=True)
        self.results = list(self.data.distanceResults)  # a plain list: cheaper to index than the bound vector
        self.members = tuple(members)
        self.row_of = [-1] * len(self.results)  # per pair of gm: its row of CollisionModel.pairs (-1: inactive)
        for a, m in zip(active, members, strict=True):
            self.row_of[a] = m
        self.own = [self.results[a] for a in active]
        self.kind = kind
        self.obstacle = obstacle
        self.feature_data = geometry_data(gm, features, signed=False) if obstacle >= 0 else None
        self.feature_results = list(self.feature_data.distanceResults) if self.feature_data is not None else []

    def compute(self, model: pin.Model, data: pin.Data, cutoff: float = math.inf, nearest_only: bool = False) -> int:
        """Coal's distances of the active pairs at the joint placements in ``data`` (after forward kinematics)
        into :attr:`results`; returns the index in :attr:`results` of the nearest (``cutoff`` [m] and
        ``nearest_only`` are the cloud group's; Coal computes every pair exactly)."""
        pin.updateGeometryPlacements(model, data, self.gm, self.data)
        return pin.computeDistances(self.gm, self.data)

    def nearest_feature(self, model: pin.Model, data: pin.Data, q: np.ndarray | None = None) -> int:
        """The feature links' pairs alone into :attr:`feature_results`; returns the nearest one's capsule. With
        ``q`` [rad] it runs forward kinematics at ``q`` first (in the same Pinocchio call)."""
        if q is not None:
            return pin.computeDistances(model, data, self.gm, self.feature_data, q)
        pin.updateGeometryPlacements(model, data, self.gm, self.feature_data)
        return pin.computeDistances(self.gm, self.feature_data)

    def place(self, obstacle: Obstacle) -> None:
        """Move the obstacle to ``obstacle``'s pose (one of the same ``geometry_key``)."""
        self.gm.geometryObjects[self.gm.ngeoms - 1].placement = placement(obstacle)  # the obstacle is last

    def surface_distance(self, point: np.ndarray) -> float:
        """The signed distance [m] from ``point`` (3,) [m] to the obstacle's surface (negative inside)."""
        obj = self.gm.geometryObjects[self.gm.ngeoms - 1]
        pose = coal.Transform3s(obj.placement.rotation, obj.placement.translation)
        probe = coal.Sphere(1e-9)
        where = coal.Transform3s(np.eye(3), np.asarray(point, dtype=float))
        request = coal.DistanceRequest()
        request.enable_signed_distance = True
        return coal.distance(obj.geometry, pose, probe, where, request, coal.DistanceResult()) + 1e-9


class CloudGroup:
    """A point cloud's group: the pairs of every capsule with the cloud (pair ``c`` is capsule ``c``), as
    :class:`CoalGroup` has them, computed by the kernel of :mod:`ippo_ctrl.robot.cloud` over the cloud's voxel
    spheres instead of by Coal. ``results`` (and ``feature_results``, a second set for the ``d_obs`` feature)
    read as Coal's results do; a capsule outside a ``cutoff`` has a lower bound and no witness points."""

    __slots__ = (
        "_every",
        "_feature_rows",
        "_rows",
        "cloud",
        "feature_results",
        "features",
        "kind",
        "members",
        "obstacle",
        "own",
        "results",
        "row_of",
        "segments",
    )

    def __init__(
        self,
        cloud: PointCloud,
        segments: CapsuleSegments,
        members: Sequence[int],
        obstacle: int,
        features: Sequence[int],
    ) -> None:
        self.cloud = cloud
        self.segments = segments
        count = len(segments.radius)
        self._rows = CloudResults(count)
        self._feature_rows = CloudResults(count)
        self._every = np.arange(count, dtype=np.int64)
        self.features = np.asarray(features, dtype=np.int64)
        self.results = self._rows.results
        self.feature_results = self._feature_rows.results
        self.members = tuple(members)
        self.row_of = list(self.members)
        self.own = list(self.results)
        self.kind = "obstacle"
        self.obstacle = obstacle

    def compute(self, model: pin.Model, data: pin.Data, cutoff: float = math.inf, nearest_only: bool = False) -> int:
        """Every capsule's distance to the cloud at the joint placements in ``data`` into :attr:`results`, exact
        below ``cutoff`` [m] (a lower bound of at least ``cutoff`` elsewhere; with ``nearest_only``, exact for
        the nearest capsule alone, which is all its caller reads); returns the nearest capsule."""
        s = self.segments
        s.place(data)
        return self._rows.evaluate(s.a, s.b, s.radius, self._every, self.cloud, cutoff, nearest_only)

    def nearest_feature(self, model: pin.Model, data: pin.Data, q: np.ndarray | None = None) -> int:
        """The feature links' capsules alone into :attr:`feature_results`; returns the nearest one, whose row is
        exact (its callers read no other). With ``q`` [rad] it runs forward kinematics at ``q`` first. Every
        query sets the configuration of :attr:`segments` (``at``) before it visits a group."""
        s = self.segments
        if q is not None:
            pin.forwardKinematics(model, data, q)
        s.place(data)
        return self._feature_rows.evaluate(s.a, s.b, s.radius, self.features, self.cloud, math.inf, True)

    def place(self, obstacle: Obstacle) -> None:
        """Take ``obstacle`` (a cloud: moved, or a new one) in place of the cloud."""
        self.cloud = obstacle  # type: ignore[assignment]

    def surface_distance(self, point: np.ndarray) -> float:
        """The signed distance [m] from ``point`` (3,) [m] to the nearest voxel sphere (negative inside)."""
        at = np.asarray(point, dtype=float).reshape(1, 3)
        out = CloudResults(1)
        out.evaluate(at, at, np.zeros(1), np.zeros(1, dtype=np.int64), self.cloud, math.inf, True)
        return float(out.distance[0])


def geometry_data(gm: pin.GeometryModel, active: Sequence[int], signed: bool) -> pin.GeometryData:
    """A ``GeometryData`` of ``gm`` with only the pairs ``active`` on (signed distances if asked)."""
    gd = pin.GeometryData(gm)
    if signed:
        for req in gd.distanceRequests:
            req.enable_signed_distance = True
    gd.deactivateAllCollisionPairs()
    for index in active:
        gd.activateCollisionPair(index)
    return gd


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
    if isinstance(obstacle, PointCloud):
        raise InvalidInputError("a point cloud has no Coal shape: its distances are ippo_ctrl.robot.cloud's")
    raise InvalidInputError(f"not an obstacle shape: {type(obstacle).__name__}")


def model_key(obstacle: Obstacle) -> tuple:
    """What an obstacle's group depends on beyond its pose: its ``geometry_key``, and for a point cloud only its
    kind (a cloud's group takes any cloud in place of its own, :meth:`CloudGroup.place`)."""
    return ("cloud",) if isinstance(obstacle, PointCloud) else obstacle.geometry_key


def placement(obstacle: Obstacle) -> pin.SE3:
    """Where an obstacle's Coal shape sits in the base frame (the identity for a half-space, which Coal places
    by its own normal and offset)."""
    if isinstance(obstacle, HalfSpace):
        return pin.SE3.Identity()
    return pin.SE3(np.asarray(obstacle.rotation), np.asarray(obstacle.center))
