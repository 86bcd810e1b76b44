"""Joint position limit, braking-aware: each joint can always stop inside ``[lower + m, upper - m]`` [rad].

With the rooms ``D_up = upper - m - q`` and ``D_lo = q - lower - m`` [rad] (floored at 0)::

    x <= min(D_up / dt, v_b(D_up)),    -x <= min(D_lo / dt, v_b(D_lo))

where ``v_b`` is :func:`~ippo_ctrl.safety.constraint.braking_speed` at ``a_max`` [rad/s^2] after the reaction
time ``t_r`` [s] (``v t_r + v^2 / (2 a) <= D``). The first term keeps ``q + x dt`` inside the range; the second
is the ``qd^2 <= 2 a (q_max - q)`` bound with the reaction time a jerk-limited brake needs.
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraint import JointLimitParams, MotionState, approach_bound

LABEL = "position"
YIELDS = False


@kernel
def bounds(state: MotionState, p: JointLimitParams, lo: np.ndarray, hi: np.ndarray) -> None:
    """The bounds on the next joint velocity [rad/s] into ``lo``, ``hi`` (nq,)."""
    q = state.q
    for i in range(q.shape[0]):
        hi[i] = approach_bound(p.upper_m[i] - q[i], p.a_max[i], p.reaction_s, p.dt_s)
        lo[i] = -approach_bound(q[i] - p.lower_m[i], p.a_max[i], p.reaction_s, p.dt_s)
