"""Self-collision between the wrist/tool capsules and the base, shoulder and upper arm."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.robot.collision import NearSet
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety._pair_rows import DamperParams, damper_rows
from ippo_ctrl.safety.constraint import Constraint


def self_collision(
    robot: RobotModel,
    near: NearSet,
    qd: np.ndarray,
    clearance_m: float,
    params: DamperParams,
) -> Constraint:
    """One row per self-collision pair inside the influence distance (``near``: pairs of kind ``"self"``).

    Both witness points move: ``d' = n^T (J_b - J_a) x`` with ``J_a`` the Jacobian of the wrist-side point and
    ``J_b`` that of the other capsule's point: the rows of
    :func:`~ippo_ctrl.safety.obstacle_clearance.obstacle_clearance` with ``g = n^T (J_a - J_b)`` and no ``v_o``.
    """
    return damper_rows(robot, near, qd, clearance_m, params, relative=True)
