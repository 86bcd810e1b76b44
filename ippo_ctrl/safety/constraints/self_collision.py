"""Self-collision between the wrist/tool capsules and the base, shoulder and upper arm.

For each self-collision pair inside the influence distance (pairs of kind ``"self"``) both witness points
move: ``d' = n^T (J_b - J_a) x`` with ``J_a`` the Jacobian of the wrist-side point and ``J_b`` that of the
other capsule's point: the damper and lead rows of :mod:`~ippo_ctrl.safety.constraints.pairs` with
``g = n^T (J_a - J_b)`` and ``v_b = 0``. The witness points can jump only where the two segments pass
parallel, so each pair keeps one set of rows.
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraints.pairs import add_closing_rate, damper_rows, degenerate_rows, unit_normal

LABEL = "self"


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
    """The rows of the self-collision pairs ``start..stop-1`` into ``G, h`` (the arguments of every pair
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
        add_closing_rate(g, -1.0, n, point_other[i], jac, frame_support[other_frame[i]])
        damper_rows(
            G, h, per * i, g, distance[i], clearance, 0.0, qd, a_max, decel_fraction, reaction_s, damper_time_s,
            lead_s, dt_s,
        )  # fmt: skip
