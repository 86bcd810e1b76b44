"""Joint jerk limit: ``|(x - qd) / dt - qdd| <= j_max dt``, the acceleration changes by at most ``j_max dt``
[rad/s^2] a cycle.

The smoother produces jerk-limited motion; this keeps a command that the filter changed jerk-limited too.
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraint import JointLimitParams, MotionState

LABEL = "jerk"
YIELDS = False


@kernel
def bounds(state: MotionState, p: JointLimitParams, lo: np.ndarray, hi: np.ndarray) -> None:
    """``c - j_max dt^2 <= x <= c + j_max dt^2`` with ``c = qd + qdd dt`` [rad/s] into ``lo``, ``hi`` (nq,)."""
    qd, qdd = state.qd, state.qdd
    for i in range(qd.shape[0]):
        centre = qd[i] + qdd[i] * p.dt_s
        step = p.j_max[i] * p.dt_s * p.dt_s
        hi[i] = centre + step
        lo[i] = centre - step
