"""Obstacles that move through a scene: :class:`ObstacleMotion` (one obstacle on a straight line, then at rest) and
:func:`approaching_obstacle` (a sphere that comes at the arm's goal from the side, as the demo's moving scenes)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import Scene, SceneSampler
from ippo_ctrl.scene.shapes import Obstacle, Sphere


@dataclass(frozen=True, eq=False)
class ObstacleMotion:
    """A scene obstacle that moves: ``c(t) = c0 + velocity min(t, stop_s)``, at rest after ``stop_s``.

    Attributes:
        index: Which of the scene's obstacles moves.
        velocity: Its velocity [m/s], shape (3,), until ``stop_s``; the controller is told it.
        stop_s: When it stops [s]; ``inf`` for never.
    """

    index: int
    velocity: np.ndarray
    stop_s: float = math.inf

    def __post_init__(self) -> None:
        object.__setattr__(self, "velocity", _validate.vector(self.velocity, 3, "ObstacleMotion.velocity").copy())
        if not (isinstance(self.index, int) and self.index >= 0):
            raise ConfigurationError(f"ObstacleMotion.index must be an int >= 0. Got: {self.index!r}")
        if not self.stop_s > 0:
            raise ConfigurationError(f"ObstacleMotion.stop_s must be > 0. Got: {self.stop_s!r}")

    def obstacles_at(self, obstacles: Sequence[Obstacle], t_s: float) -> tuple[Obstacle, ...]:
        """The obstacles at time ``t_s`` [s]: the moving one displaced and carrying its velocity (0 at rest)."""
        out = list(obstacles)
        moving = out[self.index]
        moving_now = t_s < self.stop_s
        center = moving.center + self.velocity * min(t_s, self.stop_s)
        out[self.index] = moving.moved_to(center).with_velocity(self.velocity if moving_now else np.zeros(3))
        return tuple(out)


def approaching_obstacle(
    scene: Scene,
    robot: RobotModel,
    speed_m_s: float = 0.3,
    start_distance_m: float = 0.45,
    stop_distance_m: float = 0.12,
    radius_m: float = 0.03,
) -> tuple[Scene, ObstacleMotion]:
    """``scene`` plus one more sphere that comes at the arm's goal: it starts ``start_distance_m`` [m] from the
    target, level with it and beside it (horizontal, at right angles to the base-target direction, on the side
    farther from the arm's start pose), moves straight toward the target at ``speed_m_s`` [m/s] and stops
    ``stop_distance_m`` [m] (centre to target) short of it, next to where the tool will be."""
    if not 0 < stop_distance_m < start_distance_m:
        raise ConfigurationError(
            f"need 0 < stop_distance_m < start_distance_m. Got: {stop_distance_m}, {start_distance_m}"
        )
    _validate.positive(speed_m_s, "speed_m_s")
    target = scene.target
    radial = np.array([target[0], target[1], 0.0])
    radial /= max(float(np.linalg.norm(radial)), 1e-9)
    side = np.cross(np.array([0.0, 0.0, 1.0]), radial)
    sampler = SceneSampler(robot, n_obstacles=0)
    starts = [target + sign * start_distance_m * side for sign in (1.0, -1.0)]
    start = max(starts, key=lambda c: sampler.start_clearance(c))
    direction = (target - start) / start_distance_m
    travel_s = (start_distance_m - stop_distance_m) / speed_m_s
    sphere = Sphere(start, radius_m)
    motion = ObstacleMotion(len(scene.obstacles), speed_m_s * direction, travel_s)
    return Scene(target.copy(), (*scene.obstacles, sphere)), motion
