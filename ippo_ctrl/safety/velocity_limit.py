"""Joint velocity limit, aware of the jerk needed to bring the acceleration back to zero."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety.constraint import Constraint, MotionState, box


def velocity_limit(state: MotionState, v_max: np.ndarray, j_max: np.ndarray, dt_s: float) -> Constraint:
    """``|x| <= v_max`` and, accelerating toward the limit, room to ramp the acceleration down at the jerk limit.

    A joint at velocity ``x`` with acceleration ``a' = (x - qd) / dt >= 0`` still gains ``a'^2 / (2 j)`` while
    its acceleration ramps to zero at jerk ``j``, so ``x + a'^2 / (2 j) <= v_max``: with ``u = x - qd``,
    ``u + u^2 / (2 j dt^2) <= v_max - qd``, solved for the largest ``u``; the mirror image for the lower bound.
    This set is invariant under the jerk row: from its edge, ramping the acceleration down by ``j dt`` in the
    next cycle lands ``j dt^2 / 2`` inside it, so the velocity, acceleration and jerk bounds never exclude each
    other. (The linear bound this replaced, ``a'^2 <= a' a_max``, was not invariant: accelerating at more than
    ``a_max / 2`` into the limit it let the velocity and jerk bounds cross, by up to 4e-4 rad/s.)
    Units: [rad/s], [rad/s^2], [rad/s^3], [s].
    """
    return box(*velocity_bounds(state, v_max, j_max, dt_s))


def velocity_bounds(
    state: MotionState, v_max: np.ndarray, j_max: np.ndarray, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`velocity_limit` as per-joint bounds ``(lo, hi)`` on ``x`` [rad/s]: what the filter stacks."""
    w = j_max * dt_s * dt_s
    return state.qd - _ramp_room(v_max + state.qd, w), state.qd + _ramp_room(v_max - state.qd, w)


def _ramp_room(gap: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Largest ``u`` with ``u + u^2 / (2 w) <= gap`` for ``gap > 0`` (``2 gap / (1 + sqrt(1 + 2 gap / w))``),
    else ``gap``."""
    positive = np.maximum(gap, 0.0)
    return np.where(gap > 0.0, 2.0 * positive / (1.0 + np.sqrt(1.0 + 2.0 * positive / w)), gap)
