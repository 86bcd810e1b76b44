"""Joint acceleration limit relative to the current command velocity."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety.constraint import Constraint, MotionState, box


def acceleration_limit(state: MotionState, a_max: np.ndarray, dt_s: float) -> Constraint:
    """``|x - qd| <= a_max dt``: the next cycle's acceleration ``(x - qd) / dt`` stays within ``a_max`` [rad/s^2].

    Rows: ``x <= qd + a_max dt`` and ``-x <= -qd + a_max dt`` [rad/s].
    """
    return box(*acceleration_bounds(state, a_max, dt_s))


def acceleration_bounds(state: MotionState, a_max: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`acceleration_limit` as per-joint bounds ``(lo, hi)`` on ``x`` [rad/s]: what the filter stacks."""
    step = a_max * dt_s
    return state.qd - step, state.qd + step
