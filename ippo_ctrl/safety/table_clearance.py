"""Clearance between the robot's capsules and the table half-space."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.robot.collision import NearSet
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety._pair_rows import DamperParams, damper_rows
from ippo_ctrl.safety.constraint import Constraint


def table_clearance(
    robot: RobotModel,
    near: NearSet,
    qd: np.ndarray,
    clearance_m: float,
    params: DamperParams,
) -> Constraint:
    """One row per (capsule end, table) pair inside the influence distance (``near``: pairs of kind
    ``"table"``; each capsule meets the table through the spheres at its two ends, see
    :class:`~ippo_ctrl.robot.collision.PairInfo`).

    The table is the half-space ``{p : n_t^T p <= c}``; Coal's normal ``n = -n_t`` points from the capsule
    into it and the table does not move, so with ``J_p`` the witness point's Jacobian:
    the rows of :func:`~ippo_ctrl.safety.obstacle_clearance.obstacle_clearance` with ``v_o = 0``.
    """
    return damper_rows(robot, near, qd, clearance_m, params)
