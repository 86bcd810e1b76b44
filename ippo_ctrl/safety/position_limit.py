"""Joint position limit, braking-aware, and its jerk-aware lead bound."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.safety.constraint import Constraint, MotionState, box, braking_speed


def position_limit(
    state: MotionState,
    lower: np.ndarray,
    upper: np.ndarray,
    a_max: np.ndarray,
    dt_s: float,
    reaction_s: float,
    margin_rad: float,
) -> Constraint:
    """Each joint can always stop inside ``[lower + m, upper - m]`` [rad] braking at ``a_max`` [rad/s^2].

    With ``D_up = upper - m - q`` and ``D_lo = q - lower - m`` (floored at 0):
    ``x <= min(D_up / dt, v_b(D_up))`` and ``-x <= min(D_lo / dt, v_b(D_lo))``, where ``v_b`` is
    :func:`~ippo_ctrl.safety.constraint.braking_speed` (``v t_r + v^2 / (2 a) <= D``). The first term keeps
    ``q + x dt`` inside the range; the second is the ``qd^2 <= 2 a (q_max - q)`` bound with the reaction time
    ``t_r`` [s] a jerk-limited brake needs.
    """
    return box(*position_bounds(state, lower, upper, a_max, dt_s, reaction_s, margin_rad))


def position_bounds(
    state: MotionState,
    lower: np.ndarray,
    upper: np.ndarray,
    a_max: np.ndarray,
    dt_s: float,
    reaction_s: float,
    margin_rad: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`position_limit` as per-joint bounds ``(lo, hi)`` on ``x`` [rad/s]: what the filter stacks."""
    q = state.q
    room = np.maximum(np.stack([upper - margin_rad - q, q - lower - margin_rad]), 0.0)  # (2, nq): up, down
    speed = np.minimum(room / dt_s, braking_speed(room, a_max, reaction_s))
    return -speed[1], speed[0]


def position_lead_bounds(
    state: MotionState,
    lower: np.ndarray,
    upper: np.ndarray,
    a_max: np.ndarray,
    dt_s: float,
    lead_s: float,
    margin_rad: float,
    lb: np.ndarray,
    ub: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The position limit's jerk-aware twin, per joint bounds ``(lo, hi)`` on ``x`` [rad/s].

    :func:`position_limit` bounds the speed toward a limit by what can still brake in the room left, but the
    one-cycle QP only brakes once that bound binds, and the jerk limit lets the deceleration build up only
    gradually: a joint still accelerating toward its limit when the bound arrives cannot follow it down, and
    the QP has no solution. As the distance rows' lead row does
    (:func:`~ippo_ctrl.safety._pair_rows.damper_rows`), this bound judges the speed ``t_l = lead_s`` ahead at
    today's acceleration against the braking speed at the room left then:
    ``x + t_l (x - qd) / dt <= v_b(D_up - t_l max(qd, 0))`` (mirrored toward the lower limit), which starts
    the braking ``t_l`` early. It is a means to keep the hard bounds feasible, not a limit of its own: where
    the jerk limit cannot meet it, it gives way to the other bounds' intersection ``[lb, ub]`` (the joint
    then brakes as hard as the jerk limit allows, and :func:`position_limit` still holds).
    """
    q, qd = state.q, state.qd
    lead = lead_s / dt_s
    ahead = np.stack(
        [upper - margin_rad - q - lead_s * np.maximum(qd, 0.0), q - lower - margin_rad + lead_s * np.minimum(qd, 0.0)]
    )
    speed = np.minimum(np.maximum(ahead, 0.0) / dt_s, braking_speed(ahead, a_max, lead_s))
    hi = np.maximum((speed[0] + lead * qd) / (1.0 + lead), lb)
    lo = np.minimum(-(speed[1] - lead * qd) / (1.0 + lead), ub)
    return lo, hi
