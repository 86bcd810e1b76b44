"""Projection of one env step onto the steps that keep the robot clear: a training device.

:class:`StepProjection` replaces a step's joint increment ``dq`` [rad] by the nearest increment (least
squares in joint space) whose first-order distances keep every pair of the env's
:class:`~ippo_ctrl.robot.collision.CollisionModel` (robot-obstacle, robot-table, self) at least
``clearance_m`` apart::

    minimise    1/2 |x - dq|^2
    subject to  g_i x <= d_i - clearance_m     for every pair i closer than clearance_m + reach_m
                lb <= x <= ub                  (the step bound and the joint limits)

with ``d_i`` the pair's signed distance at the step's start and ``g_i = n_i^T J_i`` the rate at which the
joints close it (the safety filter's distance rows, :mod:`ippo_ctrl.safety._pair_rows`, without their
dynamics). A step that already keeps the rows is returned unchanged.

During training it lets the policy find out, step by step and by how much, which of its requests would run
into something: the env subtracts a penalty proportional to the change (``ReachConfig.projection_penalty``),
and the episode goes on along the obstacle instead of ending at the first contact. Evaluation turns it off
(:data:`ippo_ctrl.envs.reach.TRAINING_ONLY`): the policy must then keep clear on its own.
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety._pair_rows import closing_rates, unit_normals
from ippo_ctrl.safety.filter import QP, solve_qp


class StepProjection:
    """Nearest safe joint increment (see the module docstring).

    Args:
        robot: The robot model (its ``data`` is overwritten by every call).
        collision: The pairs to keep apart.
        clearance_m: Smallest distance the rows keep [m], > 0.
        reach_m: Pairs farther than ``clearance_m + reach_m`` [m] get no row: a step cannot close that gap
            (at 0.1 rad per joint the TCP moves at most about 0.15 m).
    """

    def __init__(self, robot: RobotModel, collision: CollisionModel, clearance_m: float, reach_m: float = 0.2) -> None:
        self.robot = robot
        self.collision = collision
        self.clearance_m = float(clearance_m)
        self.influence_m = float(clearance_m + reach_m)

    def __call__(self, q: np.ndarray, dq: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        """The projected increment [rad] for joint positions ``q``, requested increment ``dq`` and bounds
        ``lb <= x <= ub`` (which ``dq`` keeps). ``dq`` itself when it keeps every row; zero (stay put, which
        never closes a gap in a still scene) when no increment keeps them all."""
        g, h = self.rows(q)
        return self.project(dq, g, h, lb, ub)

    def rows(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rows ``g x <= h`` at joint positions ``q``: shapes (m, nq) and (m,), one per pair in reach."""
        _, near = self.collision.near_set(q, self.influence_m, jacobians=True)
        if near.size == 0:
            return np.zeros((0, self.robot.nq)), np.zeros(0)
        normals, _ = unit_normals(near)
        g = closing_rates(self.robot, near.frame, near.point_robot, normals)
        start, stop = near.bounds.get("self", (0, 0))
        if stop > start:  # both capsules move: the rate is the difference of their witness points' rates
            cut = slice(start, stop)
            g[cut] -= closing_rates(self.robot, near.other_frame[cut], near.point_other[cut], normals[cut])
        return g, near.distance - self.clearance_m

    @staticmethod
    def project(dq: np.ndarray, g: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        """The nearest increment to ``dq`` within ``lb <= x <= ub`` that keeps the rows ``g x <= h`` of
        :meth:`rows`: ``dq`` itself when it keeps them, zero when no increment does."""
        if h.size == 0 or float(np.max(g @ dq - h)) <= 0.0:
            return dq
        qp = QP(np.eye(dq.shape[0]), -dq, g, h, lb, ub, ())
        solution = solve_qp(qp)
        return solution.x if solution.x is not None else np.zeros_like(dq)
