"""Joint velocity limit, aware of the jerk needed to bring the acceleration back to zero."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety.constraint import Constraint, MotionState, box


def velocity_limit(
    state: MotionState, v_max: np.ndarray, a_max: np.ndarray, j_max: np.ndarray, dt_s: float
) -> Constraint:
    """``|x| <= v_max`` and, accelerating toward the limit, room to ramp the acceleration down at the jerk limit.

    A joint at velocity ``x`` with acceleration ``a' = (x - qd) / dt >= 0`` still gains ``a'^2 / (2 j)`` while
    its acceleration ramps to zero; with ``a' <= a_max`` that is at most ``a' a_max / (2 j)``, so
    ``x + (x - qd) c <= v_max`` with ``c = a_max / (2 j dt)``, i.e. ``(1 + c) x <= v_max + c qd``, and the
    mirror image for the lower bound. Units: [rad/s], [rad/s^2], [rad/s^3], [s].
    """
    return box(*velocity_bounds(state, v_max, a_max, j_max, dt_s))


def velocity_bounds(
    state: MotionState, v_max: np.ndarray, a_max: np.ndarray, j_max: np.ndarray, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`velocity_limit` as per-joint bounds ``(lo, hi)`` on ``x`` [rad/s]: what the filter stacks."""
    c = a_max / (2.0 * j_max * dt_s)
    # (1 + c) x <= v_max + c qd, divided by (1 + c) > 0; with |x| <= v_max.
    hi = np.minimum(v_max, (v_max + c * state.qd) / (1.0 + c))
    lo = np.maximum(-v_max, -(v_max - c * state.qd) / (1.0 + c))
    return lo, hi
