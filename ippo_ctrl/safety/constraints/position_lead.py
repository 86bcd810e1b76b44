"""The position limit's jerk-aware lead bound: braking toward a position limit starts ``t_l`` early.

:mod:`~ippo_ctrl.safety.constraints.position` bounds the speed toward a limit by what can still brake in the
room left, but the one-cycle QP only brakes once that bound binds, and the jerk limit lets the deceleration
build up only gradually: a joint still accelerating toward its limit when the bound arrives cannot follow it
down, and the QP has no solution. As the distance rows' lead row does
(:mod:`~ippo_ctrl.safety.constraints.pairs`), this bound judges the speed ``t_l`` ahead at today's
acceleration against the braking speed at the room left then::

    x + t_l (x - qd) / dt <= min(A_up / dt, v_b(A_up)),    A_up = D_up - t_l max(qd, 0)

(mirrored toward the lower limit, ``A_lo = D_lo + t_l min(qd, 0)``), i.e. ``x <= (v_max(A_up) + L qd) /
(1 + L)`` with ``L = t_l / dt``; ``D_up``, ``D_lo`` and ``v_b`` as in the position limit, with the reaction
time ``t_l`` (``JointLimitParams.reaction_s``). It yields (``YIELDS``): it is a means to keep the other limits
feasible, not a limit of its own, so where the jerk limit cannot meet it the filter clamps it into the other
limits' intersection (the joint then brakes as hard as the jerk limit allows, and the position limit still
holds).
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraint import JointLimitParams, MotionState, approach_bound

LABEL = "position lead"
YIELDS = True


@kernel
def bounds(state: MotionState, p: JointLimitParams, lo: np.ndarray, hi: np.ndarray) -> None:
    """The bounds on the next joint velocity [rad/s] into ``lo``, ``hi`` (nq,), before the filter clamps them."""
    q, qd, lead_s = state.q, state.qd, p.reaction_s
    lead = lead_s / p.dt_s
    for i in range(q.shape[0]):
        ahead_up = max(p.upper_m[i] - q[i], 0.0) - lead_s * max(qd[i], 0.0)
        ahead_lo = max(q[i] - p.lower_m[i], 0.0) - lead_s * max(-qd[i], 0.0)
        hi[i] = (approach_bound(ahead_up, p.a_max[i], lead_s, p.dt_s) + lead * qd[i]) / (1.0 + lead)
        lo[i] = -(approach_bound(ahead_lo, p.a_max[i], lead_s, p.dt_s) - lead * qd[i]) / (1.0 + lead)
