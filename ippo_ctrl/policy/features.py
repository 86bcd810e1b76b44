"""The paper's observation vector (Sec. III-A), in one place for the training envs and the Controller.

Order of the values (``OBSERVATION_NAMES`` spells it out):

====== ======================= ==============================================================
index  name                    meaning
====== ======================= ==============================================================
0-5    q1 ... q6               joint positions [rad], shoulder pan to wrist 3
6-8    ee_x, ee_y, ee_z        TCP position p_e in the base frame [m]
9-11   target_x ... target_z   target position p_t in the base frame [m]
12     error                   e = |p_t - p_e| [m]
13-15  error_x ... error_z     p_t - p_e per axis [m] (signed: the direction to go)
16-18  d_obs_1 ... d_obs_3     per obstacle, the shortest surface distance to the five moving links [m]
====== ======================= ==============================================================

The first 16 values are the obstacle-free task's state; the task with obstacles appends ``d_obs``
(19 values). The paper's distance runs from the obstacle centre to a link's centre line; ours is between
surfaces (see :mod:`ippo_ctrl.robot.collision`), so a value <= 0 means contact.

**Obstacle geometry (beyond the paper).** ``obstacle_features="geometry"`` appends, after ``d_obs``, six
values per obstacle: the vector from the nearest point of the five links to the obstacle's centre
(``obs_k_wx .. obs_k_wz``; its length is ``d_obs_k`` plus the radius) and the obstacle's centre relative to
the TCP (``obs_k_cx .. obs_k_cz``), both in the base frame [m]: 16 + 7 n values (37 with three obstacles).
A distance alone says how near an obstacle is, not on which side: a policy that sees only ``d_obs`` cannot
tell which way is clear of an obstacle beside the upper arm. The default ``"distance"`` is the paper's state.
No shipped policy uses the geometry state: trained like the others, it scored within seed noise of the
paper's state (the obstacle policy's model card has the figures).

**Distance gradients (beyond the paper).** ``obstacle_features="gradient"`` appends, after ``d_obs``, six
values per obstacle: ``d d_obs_k / d q``, how fast each joint closes (negative) or opens the gap to obstacle
``k`` [m/rad], from the witness point on the nearest link and its Jacobian (``d_obs_k_dq1 .. d_obs_k_dq6``;
16 + 7 n values). It says in joint space, where the policy acts, which way is clear, and it gives the
first-order clearance rows of the policy's clearance layer (:mod:`ippo_ctrl.policy.clearance`): the shipped
``ur5e_reach_obstacles`` reads it.

**Obstacles that are not spheres.** Every policy was trained among spheres; any shape of
:mod:`ippo_ctrl.scene.shapes` enters the same slots. ``d_obs_k`` is the shortest surface distance from the
five moving links to shape ``k`` (Coal's, the same query as for a sphere), and the gradient is taken at that
pair's witness point along its normal, so both mean for a box or a capsule what they mean for a sphere: how
far the nearest surface is, and which joints close it. The geometry state's vectors use the shape's
``center`` (a half-space's: its boundary's point nearest the base) where a sphere's centre stood. The slots go
to the nearest obstacles first; a scene with more obstacles than slots leaves the farther ones to the safety
filter, which sees them all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety.constraints.pairs import closing_rates

BASE_NAMES = (
    *(f"q{i}" for i in range(1, 7)),
    "ee_x",
    "ee_y",
    "ee_z",
    "target_x",
    "target_y",
    "target_z",
    "error",
    "error_x",
    "error_y",
    "error_z",
)
#: Names of the 19 values of the task with three obstacles; the first 16 are the obstacle-free state.
OBSERVATION_NAMES = (*BASE_NAMES, "d_obs_1", "d_obs_2", "d_obs_3")
#: Index of the error norm ``e`` in the observation.
ERROR_INDEX = BASE_NAMES.index("error")
#: What the observation says about each obstacle: the paper's distance, the distance and its geometry, or the
#: distance and its gradient with respect to the joints.
OBSTACLE_FEATURES = ("distance", "geometry", "gradient")
#: Values per obstacle after ``d_obs`` with ``obstacle_features="geometry"``.
GEOMETRY_VALUES = 6
_GEOMETRY_SUFFIXES = ("wx", "wy", "wz", "cx", "cy", "cz")


def values_per_obstacle(obstacle_features: str = "distance") -> int:
    """Observation values each obstacle adds: 1 (``"distance"``) or 7 (``"geometry"``, ``"gradient"``)."""
    return 1 + (0 if obstacle_features == "distance" else GEOMETRY_VALUES)


def observation_size(n_obstacles: int, obstacle_features: str = "distance") -> int:
    """16 + one value per obstacle (``"distance"``), or 16 + 7 per obstacle (``"geometry"``, ``"gradient"``)."""
    return len(BASE_NAMES) + n_obstacles * values_per_obstacle(obstacle_features)


def observation_names(n_obstacles: int, obstacle_features: str = "distance") -> tuple[str, ...]:
    """Name of every observation value, in order."""
    names = [*BASE_NAMES, *(f"d_obs_{i}" for i in range(1, n_obstacles + 1))]
    if obstacle_features == "geometry":
        names += [f"obs_{i}_{s}" for i in range(1, n_obstacles + 1) for s in _GEOMETRY_SUFFIXES]
    elif obstacle_features == "gradient":
        names += [f"d_obs_{i}_dq{j}" for i in range(1, n_obstacles + 1) for j in range(1, 7)]
    return tuple(names)


def assemble(
    q: np.ndarray, ee: np.ndarray, target: np.ndarray, d_obs: Sequence[float] | np.ndarray | None = None
) -> np.ndarray:
    """Lay out the observation from its parts (shapes (6,), (3,), (3,) and (n_obstacles,)), float64."""
    dx, dy, dz = (target - ee).tolist()
    values = [*q.tolist(), *ee.tolist(), *target.tolist(), math.sqrt(dx * dx + dy * dy + dz * dz), dx, dy, dz]
    if d_obs is not None:
        values.extend(d_obs.tolist() if isinstance(d_obs, np.ndarray) else d_obs)
    return np.array(values)


def assemble_rows(
    q: np.ndarray, ee: np.ndarray, target: np.ndarray, *extra: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`assemble` of many configurations at once: row ``i`` of the result equals ``assemble(q[i], ee[i],
    target[i], d_obs[i])`` exactly (the same operations in the same order).

    Args:
        q, ee, target: Shapes (n, 6), (n, 3), (n, 3).
        extra: What follows the base values, in order: ``d_obs`` (n, n_obstacles), then, for the geometry
            state, the six values per obstacle (n, 6 n_obstacles).

    Returns:
        The observations (n, size), float64, and the errors ``|target - ee|`` (n,) [m].
    """
    delta = target - ee
    dx, dy, dz = delta.T
    error = np.sqrt(dx * dx + dy * dy + dz * dz)
    return np.concatenate([q, ee, target, error[:, None], delta, *extra], axis=1), error


class Features:
    """Computes the observation at a joint configuration for a target (and the collision model's obstacles).

    Args:
        robot: Kinematics (its TCP frame is the paper's end-effector).
        collision: The obstacles' distance model; ``None`` for the obstacle-free 16-value state.
        obstacle_features: ``"distance"`` (the paper's ``d_obs``), ``"geometry"`` or ``"gradient"`` (``d_obs``
            plus six values per obstacle; see the module docstring).

    ``features(q, target)`` returns ``observation_size(n_obstacles, obstacle_features)`` float64 values in
    the order of :attr:`names`. Obstacles are whatever ``collision`` holds at call time (``set_obstacles``).
    """

    def __init__(
        self, robot: RobotModel, collision: CollisionModel | None = None, obstacle_features: str = "distance"
    ) -> None:
        if collision is not None and collision.robot is not robot:
            raise InvalidInputError("Features: collision must be built on the same RobotModel instance")
        _validate.known_name(obstacle_features, OBSTACLE_FEATURES, "obstacle_features")
        self.robot = robot
        self.collision = collision
        self.obstacle_features = obstacle_features

    @property
    def _n_obstacles(self) -> int:
        return 0 if self.collision is None else len(self.collision.obstacles)

    @property
    def size(self) -> int:
        """Number of values in the observation."""
        return observation_size(self._n_obstacles, self.obstacle_features)

    @property
    def names(self) -> tuple[str, ...]:
        """Name of every value, in order."""
        return observation_names(self._n_obstacles, self.obstacle_features)

    def __call__(self, q: object, target: object) -> np.ndarray:
        q_arr = self.robot.check_q(q)
        t_arr = _validate.vector(target, 3, "target")
        ee, d_obs, geometry = self.parts(q_arr)
        base = assemble(q_arr, ee, t_arr, d_obs)
        return base if geometry is None else np.concatenate([base, geometry])

    def parts(self, q: np.ndarray) -> tuple[np.ndarray, list[float] | None, np.ndarray | None]:
        """What the observation at ``q`` [rad] (a checked float64 array, shape (6,)) holds besides ``q`` and
        the target: the TCP position [m], ``d_obs`` (None without a collision model) and the geometry values
        (None unless ``obstacle_features="geometry"`` with obstacles). Runs forward kinematics at ``q``.
        :func:`assemble` (or :func:`assemble_rows` for many) lays them out."""
        collision = self.collision
        if collision is None:
            self.robot.forward(q)
            return self.robot.tcp_position_now(), None, None
        if self.obstacle_features == "distance":
            d_obs = collision._obstacle_distances(q)  # runs FK at q
            return self.robot.tcp_position_now(), d_obs, None
        if self.obstacle_features == "gradient":
            return self._gradient_parts(q)
        d_obs, points = collision._obstacle_witnesses(q)  # runs FK at q
        ee = self.robot.tcp_position_now()
        if not points:
            return ee, d_obs, None
        centers = np.array([o.center for o in collision.obstacles])
        return ee, d_obs, np.hstack([centers - np.array(points), centers - ee]).ravel()

    def _gradient_parts(self, q: np.ndarray) -> tuple[np.ndarray, list[float], np.ndarray | None]:
        """``parts`` of the ``"gradient"`` state: per obstacle, ``d d_obs / d q`` = ``-n^T J_p`` at the witness
        point ``p`` of its nearest link (``n`` the unit normal toward the obstacle), (n_obstacles * 6,)."""
        assert self.collision is not None
        d_obs, points, normals, frames = self.collision._obstacle_witness_pairs(q)  # runs FK at q
        ee = self.robot.tcp_position_now()
        if not d_obs:
            return ee, d_obs, None
        robot = self.robot
        pin.computeJointJacobians(robot.model, robot.data, q)
        p, f = np.array(points), np.array(frames)
        g = np.empty((f.shape[0], robot.nq))
        closing_rates(np.array(d_obs), np.array(normals), p, p, f, f, 0, 0, robot.data.J, robot.frame_support, g)
        return ee, d_obs, -g.ravel()
