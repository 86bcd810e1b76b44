"""Joint position limit, braking-aware."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety.constraint import Constraint, MotionState, box, braking_speed


def position_limit(
    state: MotionState,
    lower: np.ndarray,
    upper: np.ndarray,
    a_max: np.ndarray,
    dt_s: float,
    reaction_s: float,
    margin_rad: float,
) -> Constraint:
    """Each joint can always stop inside ``[lower + m, upper - m]`` [rad] braking at ``a_max`` [rad/s^2].

    With ``D_up = upper - m - q`` and ``D_lo = q - lower - m`` (floored at 0):
    ``x <= min(D_up / dt, v_b(D_up))`` and ``-x <= min(D_lo / dt, v_b(D_lo))``, where ``v_b`` is
    :func:`~ippo_ctrl.safety.constraint.braking_speed` (``v t_r + v^2 / (2 a) <= D``). The first term keeps
    ``q + x dt`` inside the range; the second is the ``qd^2 <= 2 a (q_max - q)`` bound with the reaction time
    ``t_r`` [s] a jerk-limited brake needs.
    """
    return box(*position_bounds(state, lower, upper, a_max, dt_s, reaction_s, margin_rad))


def position_bounds(
    state: MotionState,
    lower: np.ndarray,
    upper: np.ndarray,
    a_max: np.ndarray,
    dt_s: float,
    reaction_s: float,
    margin_rad: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`position_limit` as per-joint bounds ``(lo, hi)`` on ``x`` [rad/s]: what the filter stacks."""
    q = state.q
    room = np.maximum(np.stack([upper - margin_rad - q, q - lower - margin_rad]), 0.0)  # (2, nq): up, down
    speed = np.minimum(room / dt_s, braking_speed(room, a_max, reaction_s))
    return -speed[1], speed[0]
