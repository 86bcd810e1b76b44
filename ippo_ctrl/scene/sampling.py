"""The paper's task scenes: a target in the robot's workspace and three sphere obstacles around it.

Frames and regions (all in the robot's base frame, the UR controller's base frame, z up, table top z = 0):

* Targets lie in a quarter spherical annulus centred at the base, radii 0.40-0.95 m (paper, Sec. IV-A). The
  paper does not say which quarter. The authors' code draws ``y >= 0, z >= 0.05`` in a PyBullet world whose
  base is UR's ROS ``base_link``, turned by pi about z from the controller frame used here; the same region is
  therefore ``y <= 0, z >= 0.05`` here. It is the quarter in front of the start pose (whose TCP is at
  y = -0.49 m), above the table with 5 cm to spare.
* Obstacles (three spheres, 0.05 m diameter) have their centres in a quarter spherical annulus of radii
  0.20-0.60 m centred at the target. The paper does not name this quarter either; we take the one that faces
  the robot (``u . h <= 0`` with ``h`` the horizontal direction from the base axis to the target) and lies
  at or below the target (``u_z <= 0``), so obstacles sit between the arm and the target. That is the only
  reading in which the paper's "obstacle positions that fall under the table are regenerated" can happen.
  A draw is also redone when the sphere is not wholly above the table top or comes closer than
  ``start_clearance`` to the robot at its start pose.

Every sampler takes a ``numpy.random.Generator``; the same seed gives the same scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.shapes import Sphere

#: Start configuration of the authors' code [rad]: shoulder pan a quarter turn, elbow up, tool down.
START_Q = (1.57, -1.57, 1.57, -1.57, -1.57, 0.0)


def _uniform_direction(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _annulus_radius(rng: np.random.Generator, r_min: float, r_max: float) -> float:
    """A radius that makes points uniform in volume between the spheres r_min and r_max."""
    return float(np.cbrt(r_min**3 + rng.uniform() * (r_max**3 - r_min**3)))


@dataclass(frozen=True)
class Workspace:
    """Target region: ``r_min <= |p| <= r_max``, ``y <= 0``, ``z_min <= z <= z_max`` [m] (see the module
    docstring).

    Defaults are the paper's radii and the authors' 5 cm above the table, with no upper bound on the height.
    """

    r_min: float = 0.40
    r_max: float = 0.95
    z_min: float = 0.05
    z_max: float = math.inf

    def __post_init__(self) -> None:
        if not 0.0 <= self.r_min < self.r_max:
            raise ConfigurationError(f"Workspace needs 0 <= r_min < r_max. Got: r_min={self.r_min}, r_max={self.r_max}")
        if not 0.0 <= self.z_min < min(self.r_max, self.z_max):
            raise ConfigurationError(
                f"Workspace needs 0 <= z_min < min(r_max, z_max). Got: z_min={self.z_min}, z_max={self.z_max}"
            )

    def contains(self, point: np.ndarray, tol: float = 1e-9) -> bool:
        """Whether ``point`` [m] lies in the region (boundaries included, widened by ``tol``)."""
        p = _validate.vector(point, 3, "point")
        r = float(np.linalg.norm(p))
        inside = self.r_min - tol <= r <= self.r_max + tol and p[1] <= tol
        return inside and self.z_min - tol <= p[2] <= self.z_max + tol

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """A target uniform in volume over the region [m], shape (3,)."""
        while True:
            u = _uniform_direction(rng)
            u[1], u[2] = -abs(u[1]), abs(u[2])  # fold the sphere onto the quarter: uniformity is kept
            p = _annulus_radius(rng, self.r_min, self.r_max) * u
            if self.z_min <= p[2] <= self.z_max:
                return p


@dataclass(frozen=True)
class ObstacleRegion:
    """Where obstacle centres are drawn around a target (see the module docstring).

    Attributes:
        radius: Obstacle radius [m]; the paper's spheres have a 0.05 m diameter.
        r_min, r_max: Distance of the centre from the target [m] (paper: 0.20-0.60).
        table_height: Height of the table top [m]; the whole sphere must be above it.
        start_clearance: Smallest allowed surface distance to the robot at the start pose [m].
        max_tries: Draws per obstacle before giving up on this target.
    """

    radius: float = 0.025
    r_min: float = 0.20
    r_max: float = 0.60
    table_height: float = 0.0
    start_clearance: float = 0.02
    max_tries: int = 2000

    def __post_init__(self) -> None:
        if not self.radius > 0.0:
            raise ConfigurationError(f"ObstacleRegion.radius must be > 0. Got: {self.radius}")
        if not 0.0 <= self.r_min < self.r_max:
            raise ConfigurationError(
                f"ObstacleRegion needs 0 <= r_min < r_max. Got: r_min={self.r_min}, r_max={self.r_max}"
            )
        if self.max_tries < 1:
            raise ConfigurationError(f"ObstacleRegion.max_tries must be >= 1. Got: {self.max_tries}")

    @staticmethod
    def _toward_base(target: np.ndarray) -> np.ndarray:
        h = np.array([target[0], target[1], 0.0])
        norm = float(np.linalg.norm(h))
        # A target straight above the base has no horizontal direction: any vertical plane will do.
        return h / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])

    def contains(self, center: np.ndarray, target: np.ndarray, tol: float = 1e-9) -> bool:
        """Whether ``center`` [m] lies in the quarter annulus around ``target`` and above the table."""
        c = _validate.vector(center, 3, "center")
        t = _validate.vector(target, 3, "target")
        u = c - t
        r = float(np.linalg.norm(u))
        return (
            self.r_min - tol <= r <= self.r_max + tol
            and float(u @ self._toward_base(t)) <= tol
            and u[2] <= tol
            and c[2] - self.radius >= self.table_height - tol
        )

    def sample_center(self, rng: np.random.Generator, target: np.ndarray) -> np.ndarray:
        """One centre in the quarter annulus around ``target`` [m], before the table and robot checks."""
        h = self._toward_base(target)
        u = _uniform_direction(rng)
        along = float(u @ h)
        if along > 0.0:
            u -= 2.0 * along * h  # mirror onto the half facing the robot
        u[2] = -abs(u[2])  # and onto the lower half; h is horizontal, so the two folds commute
        return target + _annulus_radius(rng, self.r_min, self.r_max) * u


@dataclass(frozen=True, eq=False)
class Scene:
    """A reaching task: a target [m] and the obstacle spheres around it."""

    target: np.ndarray
    obstacles: tuple[Sphere, ...] = field(default_factory=tuple)


class SceneSampler:
    """Draws :class:`Scene` objects: a target in ``workspace`` and ``n_obstacles`` spheres in ``region``.

    Args:
        robot: Used to reject obstacles that touch the robot at ``q_start``; loaded as ``"ur5e"`` if omitted.
        n_obstacles: 0 for the paper's obstacle-free task, 3 for the task with obstacles.
        q_start: The configuration the episode starts from [rad].
    """

    def __init__(
        self,
        robot: RobotModel | None = None,
        n_obstacles: int = 3,
        workspace: Workspace = Workspace(),
        region: ObstacleRegion = ObstacleRegion(),
        q_start: np.ndarray | tuple[float, ...] = START_Q,
    ) -> None:
        if n_obstacles < 0:
            raise ConfigurationError(f"n_obstacles must be >= 0. Got: {n_obstacles}")
        self.robot = robot or RobotModel.from_name("ur5e")
        self.n_obstacles = n_obstacles
        self.workspace = workspace
        self.region = region
        self.q_start = self.robot.check_q(np.asarray(q_start, dtype=float), "q_start").copy()
        # One obstacle against every robot capsule (base and shoulder included), no table, no self pairs.
        self._checker = CollisionModel(
            self.robot, [Sphere(np.zeros(3), region.radius)], table=None, self_collision=False
        )

    def start_clearance(self, center: np.ndarray, q: np.ndarray | None = None) -> float:
        """Surface distance [m] between an obstacle at ``center`` and the robot at ``q`` (default q_start)."""
        self._checker.set_obstacles([Sphere(center, self.region.radius)])
        return self._checker.min_distance(self.q_start if q is None else q)

    def _obstacle(self, rng: np.random.Generator, target: np.ndarray) -> Sphere | None:
        region = self.region
        for _ in range(region.max_tries):
            c = region.sample_center(rng, target)
            if c[2] - region.radius < region.table_height:
                continue
            if self.start_clearance(c) < region.start_clearance:
                continue
            return Sphere(c, region.radius)
        return None

    def sample(self, rng: np.random.Generator, max_targets: int = 100) -> Scene:
        """A scene drawn with ``rng``. A target around which no obstacle fits is replaced by a new one."""
        for _ in range(max_targets):
            target = self.workspace.sample(rng)
            obstacles = []
            for _ in range(self.n_obstacles):
                obs = self._obstacle(rng, target)
                if obs is None:
                    break
                obstacles.append(obs)
            else:
                return Scene(target, tuple(obstacles))
        raise ConfigurationError(
            f"no scene found in {max_targets} targets: the obstacle region {self.region} leaves no room"
        )


def sample_scene(rng: np.random.Generator, robot: RobotModel | None = None, n_obstacles: int = 3) -> Scene:
    """One paper scene drawn with ``rng`` (a convenience around :class:`SceneSampler`)."""
    return SceneSampler(robot, n_obstacles).sample(rng)
