"""The distance-damper row shared by the obstacle, table and self-collision constraints."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ippo_ctrl.robot.collision import NearSet
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety.constraint import Constraint


class DamperParams(NamedTuple):
    """Shape of the distance rows.

    Attributes:
        dt_s: Control cycle [s].
        joint_accel: Joint acceleration limits [rad/s^2], shape (nq,).
        decel_fraction: Share of the pair's largest braking deceleration ``sum_i |g_i| a_i`` [m/s^2] (all
            joints braking along ``g`` at their limit) that the braking bound assumes.
        reaction_s: Reaction time of the braking bound [s].
        damper_time_s: Time constant of the velocity damper [s].
        lead_s: Lead time of the jerk-aware term [s] (0: first-order damper).
    """

    dt_s: float
    joint_accel: np.ndarray
    decel_fraction: float
    reaction_s: float
    damper_time_s: float
    lead_s: float


#: The row a degenerate pair (non-finite or zero normal) gets: ``0 x <= -1``, infeasible on purpose, so the
#: filter reports it and the controller stops instead of guessing a direction.
DEGENERATE_ROW = (0.0, -1.0)


def unit_normals(near: NearSet) -> tuple[np.ndarray, np.ndarray]:
    """Each pair's unit normal (k, 3), or the witness-point direction where Coal's is degenerate; and a mask of
    the pairs for which both are degenerate (their normal is left at 0)."""
    normal = near.normal
    norm = np.sqrt(np.einsum("ij,ij->i", normal, normal))
    good = np.isfinite(norm) & (norm > 0.5)
    if good.all():
        return normal / norm[:, None], ~good
    normal = np.where(good[:, None], normal, 0.0) / np.where(good, norm, 1.0)[:, None]
    bad = ~good
    diff = near.point_other[bad] - near.point_robot[bad]
    length = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    distance = near.distance[bad]
    usable = np.isfinite(length) & (length > 1e-9) & np.isfinite(distance)
    sign = np.where(distance >= 0, 1.0, -1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        fallback = diff * (sign / length)[:, None]
    normal[bad] = np.where(usable[:, None], fallback, 0.0)
    bad[bad] = ~usable
    return normal, bad


def approach_bounds(
    distance: np.ndarray, clearance_m: float | np.ndarray, decel: np.ndarray, reaction_s: float, damper_time_s: float
) -> np.ndarray:
    """:func:`~ippo_ctrl.safety.constraint.approach_bound` for arrays of distances [m] and decelerations."""
    gap = np.maximum(distance - clearance_m, 0.0)
    at = decel * reaction_s
    return np.minimum(gap / damper_time_s, np.sqrt(at * at + 2.0 * decel * gap) - at)


def closing_rates(robot: RobotModel, frames: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``n^T J_p`` (k, nq) for each witness point ``p`` fixed to its frame.

    Pinocchio's world-frame joint Jacobian ``data.J`` (6, nv) gives column ``i`` as the spatial velocity
    ``(v_i, w_i)`` at the world origin, so the point moves at ``v_i + w_i x p`` and
    ``n^T J_p[:, i] = n^T v_i + (p x n)^T w_i`` for the joints that move the frame (``robot.frame_support``),
    0 for the others: one (k, 6) x (6, nv) product for all pairs. Reads the Jacobians of the last
    ``computeJointJacobians`` at the command.
    """
    w = np.empty((frames.shape[0], 6))
    w[:, :3] = normals
    p0, p1, p2 = points[:, 0], points[:, 1], points[:, 2]
    n0, n1, n2 = normals[:, 0], normals[:, 1], normals[:, 2]
    w[:, 3] = p1 * n2 - p2 * n1
    w[:, 4] = p2 * n0 - p0 * n2
    w[:, 5] = p0 * n1 - p1 * n0
    return (w @ robot.data.J) * robot.frame_support[frames]


def damper_rows(
    robot: RobotModel,
    near: NearSet,
    qd: np.ndarray,
    clearance_m: float,
    params: DamperParams,
    other_velocity: np.ndarray | None = None,
    relative: bool = False,
) -> Constraint:
    """One or two rows per pair: the damper row and, with a lead time, its jerk-aware twin.

    With ``g = n^T (J_a - J_b)`` (1, nq), the approach speed of the next cycle is ``s = g x - n^T v_b`` and
    its rate of change ``(g x - g qd) / dt``. Rows, with ``v_max(d)`` from :func:`approach_bound` at the
    deceleration ``decel_fraction * sum_i |g_i| a_i`` the joints can give this pair:

    * damper: ``g x <= v_max(d) + n^T v_b``;
    * lead (``t_l > 0``): ``g x + t_l (g x - g qd) / dt <= v_max(d - t_l s_0) + n^T v_b`` with
      ``s_0 = g qd - n^T v_b`` today's approach speed: the approach speed ``t_l`` ahead, judged against the
      bound at the distance it will have then. The one-cycle QP cannot plan, and the jerk limit lets the
      approach's deceleration build up only gradually; this row starts the braking ``t_l`` early, so the
      damper row never has to change the speed faster than the jerk limit allows.

    ``clearance_m`` [m] is the pairs' clearance; ``other_velocity`` (k, 3) [m/s] is the velocity ``v_b`` of
    each pair's other shape (moving obstacles); ``relative`` subtracts the other capsule's Jacobian (self
    pairs). The frame Jacobians are those of the last
    ``computeJointJacobians`` at the command (``CollisionModel.near_set(..., jacobians=True)``).

    Since ``v_max(d) <= (d - d_s) / tau`` and ``tau >= dt``, the next cycle never crosses the clearance
    (to first order in ``dt``).
    """
    nq = robot.nq
    k = near.size
    if k == 0:
        return Constraint.empty(nq)
    # Every row at once: Python touches the pairs only through the arrays of the NearSet.
    normals, unusable = unit_normals(near)
    g = closing_rates(robot, near.frame, near.point_robot, normals)
    if relative:
        g -= closing_rates(robot, near.other_frame, near.point_other, normals)
    distance = near.distance
    shift = np.einsum("ij,ij->i", normals, other_velocity) if other_velocity is not None else 0.0
    decel = params.decel_fraction * (np.abs(g) @ params.joint_accel)
    bound = approach_bounds(distance, clearance_m, decel, params.reaction_s, params.damper_time_s)
    lead = params.lead_s / params.dt_s
    if lead > 0:
        g_qd = g @ qd
        ahead = distance - params.lead_s * np.maximum(g_qd - shift, 0.0)  # distance after t_l at today's speed
        bound_ahead = approach_bounds(ahead, clearance_m, decel, params.reaction_s, params.damper_time_s)
        G = np.empty((2 * k, nq))
        G[0::2] = g
        G[1::2] = (1.0 + lead) * g
        h = np.empty(2 * k)
        h[0::2] = bound + shift
        h[1::2] = bound_ahead + shift + lead * g_qd
        bad = np.repeat(unusable, 2)
    else:
        G, h, bad = g, bound + shift, unusable
    if np.any(bad):
        G[bad] = DEGENERATE_ROW[0]
        h[bad] = DEGENERATE_ROW[1]
    return Constraint(G, h)
