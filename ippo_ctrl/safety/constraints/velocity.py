"""Joint velocity limit, aware of the jerk needed to bring the acceleration back to zero.

``|x| <= v_max`` and, accelerating toward the limit, room to ramp the acceleration down at the jerk limit: a
joint at velocity ``x`` with acceleration ``a' = (x - qd) / dt >= 0`` still gains ``a'^2 / (2 j)`` [rad/s]
while its acceleration ramps to zero at jerk ``j`` [rad/s^3], so ``x + a'^2 / (2 j) <= v_max``. With
``u = x - qd``::

    u + u^2 / (2 j dt^2) <= v_max - qd

solved for the largest ``u`` (:func:`ramp_room`); the mirror image for the lower bound. This set is invariant
under the jerk limit: from its edge, ramping the acceleration down by ``j dt`` in the next cycle lands
``j dt^2 / 2`` inside it, so the velocity, acceleration and jerk bounds never exclude each other.

The acceleration a command ends its cycle with is ``(x - qd) / dt`` where the filter sets it, but the
smoother's (Ruckig's) own command, which passes unchanged when it is safe, ends at up to ``(x - qd) / dt +
j dt / 2``: within the cycle its jerk ``J`` gives ``x = qd + a dt + J dt^2 / 2`` and ends at ``a + J dt``. The
bound takes that end acceleration, ``(u + w / 2)^2 / (2 w) + u <= v_max - qd`` with ``w = j dt^2``, so that a
brake begun on the next cycle, which must first ramp that acceleration to zero, stays within ``v_max``.
"""

from __future__ import annotations

import math

import numpy as np

from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraint import JointLimitParams, MotionState

LABEL = "velocity"
YIELDS = False


@kernel
def ramp_room(gap: float, w: float) -> float:
    """The largest velocity step ``u`` [rad/s] toward a limit ``gap`` [rad/s] away with ``u + u^2 / (2 w) <= gap``
    (``w = j dt^2`` [rad/s]): ``u = 2 gap / (1 + sqrt(1 + 2 gap / w))``; past the limit (``gap <= 0``)
    ``u = gap``, back toward it."""
    if gap <= 0.0:
        return gap
    return 2.0 * gap / (1.0 + math.sqrt(1.0 + 2.0 * gap / w))


@kernel
def bounds(state: MotionState, p: JointLimitParams, lo: np.ndarray, hi: np.ndarray) -> None:
    """The bounds on the next joint velocity [rad/s] into ``lo``, ``hi`` (nq,)."""
    qd = state.qd
    for i in range(qd.shape[0]):
        w = p.j_max[i] * p.dt_s * p.dt_s
        hi[i] = qd[i] + end_room(p.v_max[i] - qd[i], w)
        lo[i] = qd[i] - end_room(p.v_max[i] + qd[i], w)


@kernel
def end_room(gap: float, w: float) -> float:
    """The largest velocity step ``u`` [rad/s] toward a limit ``gap`` [rad/s] away whose end-of-cycle
    acceleration, up to ``(u + w / 2) / dt``, can still ramp to zero inside the limit: with ``s = u + w / 2``,
    ``s + s^2 / (2 w) <= gap + w / 2`` (:func:`ramp_room`); at ``w / 2`` or more past the limit ``u = gap``,
    back toward it. Next to the limit the step is slightly negative: the velocity must fall by up to ``0.09 w``
    so that the smoother's jerk within the cycle cannot carry it over."""
    return ramp_room(gap + 0.5 * w, w) - 0.5 * w
