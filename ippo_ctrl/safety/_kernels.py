"""Compiled helpers of the controller's cycle: its final guard (:func:`within_limits`)
and the command of one cycle (:func:`advance`).

On this machine a numpy call on a 6-vector costs about a microsecond whatever it computes; these loops cost a
fraction of that. Compiled once and cached on disk (:func:`~ippo_ctrl.safety._jit.kernel`). The safety
constraints' kernels live in their own modules (:mod:`ippo_ctrl.safety.constraints`), the QP's in
:mod:`ippo_ctrl.safety.qp`.
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety._jit import kernel


@kernel
def within_limits(
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    prev_qdd: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    v_max: np.ndarray,
    a_max: np.ndarray,
    dqdd_max: np.ndarray,
) -> bool:
    """Whether a command is inside every joint limit: ``lower <= q <= upper``, ``|qd| <= v_max``,
    ``|qdd| <= a_max``, ``|qdd - prev_qdd| <= dqdd_max``. NaN fails every comparison, so it is outside."""
    for i in range(q.shape[0]):
        ok = lower[i] <= q[i] <= upper[i] and abs(qd[i]) <= v_max[i] and abs(qdd[i]) <= a_max[i]
        if not (ok and abs(qdd[i] - prev_qdd[i]) <= dqdd_max[i]):
            return False
    return True


@kernel
def advance(q: np.ndarray, qd: np.ndarray, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The command of one cycle at the velocity ``x``: ``q + x dt`` and the acceleration ``(x - qd) / dt``."""
    return q + x * dt, (x - qd) / dt


@kernel
def advance_jerk(
    q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, x: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """The command of one cycle of constant jerk from ``(q, qd, qdd)`` to the velocity ``x`` (Ruckig's own kind
    of cycle): the position ``q + qd dt + qdd dt^2 / 2 + (qdd1 - qdd) dt^2 / 6`` and the end acceleration
    ``qdd1 = 2 (x - qd) / dt - qdd``."""
    qdd1 = 2.0 * (x - qd) / dt - qdd
    return q + qd * dt + qdd * (dt * dt / 2.0) + (qdd1 - qdd) * (dt * dt / 6.0), qdd1
