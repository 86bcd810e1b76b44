"""Joint jerk limit relative to the current command acceleration."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety.constraint import Constraint, MotionState, box


def jerk_limit(state: MotionState, j_max: np.ndarray, dt_s: float) -> Constraint:
    """``|(x - qd) / dt - qdd| <= j_max dt``: the acceleration changes by at most ``j_max dt`` [rad/s^2] a cycle.

    Rows: ``x <= qd + qdd dt + j_max dt^2`` and ``-x <= -(qd + qdd dt) + j_max dt^2`` [rad/s]. The smoother
    produces jerk-limited motion; this keeps a command that the filter changed jerk-limited too.
    """
    return box(*jerk_bounds(state, j_max, dt_s))


def jerk_bounds(state: MotionState, j_max: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`jerk_limit` as per-joint bounds ``(lo, hi)`` on ``x`` [rad/s]: what the filter stacks."""
    centre = state.qd + state.qdd * dt_s
    step = j_max * dt_s * dt_s
    return centre - step, centre + step
