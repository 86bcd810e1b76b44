"""Closing rates of collision pairs in batch numpy, for the policy side (observation features and the
clearance layer).

The safety filter's distance rows compute the same quantities pair by pair in their compiled kernels
(:func:`~ippo_ctrl.safety.constraints.pairs.unit_normal`,
:func:`~ippo_ctrl.safety.constraints.pairs.add_closing_rate`).
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.robot.collision import NearSet
from ippo_ctrl.robot.model import RobotModel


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


def closing_rates(robot: RobotModel, frames: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``n^T J_p`` (k, nq) for each witness point ``p`` [m] fixed to its frame.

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
