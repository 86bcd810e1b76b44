"""Clearance between the robot's capsules and obstacle spheres (which may move)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ippo_ctrl.robot.collision import NearSet
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety._pair_rows import DamperParams, damper_rows
from ippo_ctrl.safety.constraint import Constraint
from ippo_ctrl.scene.shapes import Sphere


def obstacle_clearance(
    robot: RobotModel,
    near: NearSet,
    obstacles: Sequence[Sphere],
    qd: np.ndarray,
    clearance_m: float,
    params: DamperParams,
) -> Constraint:
    """One row per (capsule, obstacle) pair inside the influence distance (``near``: pairs of kind ``"obstacle"``).

    With ``d`` the Coal surface distance [m], ``n`` the unit normal from the capsule toward the obstacle,
    ``J_p`` the Jacobian of the capsule's witness point and ``v_o`` the obstacle's velocity [m/s], the distance
    changes at ``d' = n^T (v_o - J_p x)``. Two rows bound the approach speed ``-d'`` (``g = n^T J_p``):

    * ``g x <= v_max(d) + n^T v_o`` with ``v_max(d) = min((d - d_s) / tau, v_b(d - d_s))``
      (:func:`~ippo_ctrl.safety.constraint.approach_bound`): a velocity damper and a braking bound; with
      ``tau >= dt`` the next cycle cannot cross the clearance ``d_s``;
    * ``g x + t_l (g x - g qd) / dt <= v_max(d) + n^T v_o``: the approach's acceleration over the lead time
      ``t_l`` counted in, so that the jerk limit can follow (``params.lead_s``; 0 drops the row).

    An obstacle moving toward the arm (``n^T v_o < 0``) makes the arm give way.
    """
    if near.size == 0:
        return Constraint.empty(robot.nq)
    velocity = np.array([obstacles[k].velocity for k in near.obstacle.tolist()], dtype=float)
    moving = bool(np.any(velocity))
    return damper_rows(robot, near, qd, clearance_m, params, other_velocity=velocity if moving else None)
