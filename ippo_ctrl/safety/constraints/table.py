"""Clearance between the robot's capsules and the table half-space.

For each (capsule end, table) pair inside the influence distance (pairs of kind ``"table"``): each capsule
meets the table through the spheres at its two ends (see :class:`~ippo_ctrl.robot.collision.PairInfo`), each
end's distance is smooth, and each has its own rows. The table is the half-space ``{p : n_t^T p <= c}``;
Coal's normal ``n = -n_t`` points from the capsule into it and the table does not move: the damper and lead
rows of :mod:`~ippo_ctrl.safety.constraints.pairs` with ``g = n^T J_p`` (``J_p`` the witness point's
Jacobian) and ``v_b = 0``.
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraints.pairs import add_closing_rate, damper_rows, degenerate_rows, unit_normal

LABEL = "table"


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
    """The rows of the table pairs ``start..stop-1`` into ``G, h`` (the arguments of every pair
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
        damper_rows(
            G, h, per * i, g, distance[i], clearance, 0.0, qd, a_max, decel_fraction, reaction_s, damper_time_s,
            lead_s, dt_s,
        )  # fmt: skip
