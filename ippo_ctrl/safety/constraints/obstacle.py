"""Clearance between the robot's capsules and obstacle spheres (which may move).

For each (capsule, obstacle) pair inside the influence distance (pairs of kind ``"obstacle"``), with ``d`` the
Coal surface distance [m], ``n`` the unit normal from the capsule toward the obstacle, ``J_p`` the Jacobian of
the capsule's witness point and ``v_o`` the obstacle's velocity [m/s], the distance changes at
``d' = n^T (v_o - J_p x)``: the damper and lead rows of :mod:`~ippo_ctrl.safety.constraints.pairs` with
``g = n^T J_p`` and ``v_b = v_o``. An obstacle moving toward the arm (``n^T v_o < 0``) makes the arm give way.
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraints.pairs import add_closing_rate, damper_rows, degenerate_rows, unit_normal

LABEL = "obstacle"


@kernel
def rows(
    start: int,
    stop: int,
    distance: np.ndarray,
    normal: np.ndarray,
    point_robot: np.ndarray,
    point_other: np.ndarray,
    frame: np.ndarray,
    other_frame: np.ndarray,
    obstacle: np.ndarray,
    obstacle_velocity: np.ndarray,
    clearance: float,
    jac: np.ndarray,
    frame_support: np.ndarray,
    qd: np.ndarray,
    a_max: np.ndarray,
    decel_fraction: float,
    reaction_s: float,
    damper_time_s: float,
    lead_s: float,
    dt_s: float,
    G: np.ndarray,
    h: np.ndarray,
) -> None:
    """The rows of the obstacle pairs ``start..stop-1`` into ``G, h`` (the arguments of every pair
    constraint, see :mod:`~ippo_ctrl.safety.constraints.pairs`)."""
    per = 2 if lead_s > 0 else 1
    n = np.empty(3)
    g = np.empty(jac.shape[1])
    for i in range(start, stop):
        if not unit_normal(normal[i], point_robot[i], point_other[i], distance[i], n):
            degenerate_rows(G, h, per * i, per)
            continue
        g[:] = 0.0
        add_closing_rate(g, 1.0, n, point_robot[i], jac, frame_support[frame[i]])
        v = obstacle_velocity[obstacle[i]]
        shift = n[0] * v[0] + n[1] * v[1] + n[2] * v[2]
        damper_rows(
            G, h, per * i, g, distance[i], clearance, shift, qd, a_max, decel_fraction, reaction_s, damper_time_s,
            lead_s, dt_s,
        )  # fmt: skip
