"""Joint acceleration limit: ``|x - qd| <= a_max dt``, the next cycle's acceleration ``(x - qd) / dt`` stays within
``a_max`` [rad/s^2]."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraint import JointLimitParams, MotionState

LABEL = "acceleration"
YIELDS = False


@kernel
def bounds(state: MotionState, p: JointLimitParams, lo: np.ndarray, hi: np.ndarray) -> None:
    """``qd - a_max dt <= x <= qd + a_max dt`` [rad/s] into ``lo``, ``hi`` (nq,)."""
    qd = state.qd
    for i in range(qd.shape[0]):
        step = p.a_max[i] * p.dt_s
        hi[i] = qd[i] + step
        lo[i] = qd[i] - step
