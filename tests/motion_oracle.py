"""Whether a stream of commands ``(q, qd, qdd)`` is one motion, for tests only: each cycle's position and velocity
follow from the previous cycle's by the velocity and acceleration it reports, and every limit holds.

Two integrations produce what leaves the Controller, and each has its exact relation:

* **The filter's** (``ippo_ctrl.safety._kernels.advance``, whenever the safety filter or the brake changed the
  velocity): the cycle runs at the new velocity ``x``, ``q1 = q0 + x dt``, ``qd1 = x``, ``qdd1 = (x - qd0) / dt``.
  Both relations hold to rounding.
* **Ruckig's** (the smoother's cycle passed on unchanged, and its brake): the state of a jerk-limited
  trajectory ``dt`` later. With the jerk constant over the cycle, ``qd1 = qd0 + (qdd0 + qdd1) dt / 2`` and
  ``q1 = q0 + qd0 dt + qdd0 dt^2 / 2 + (qdd1 - qdd0) dt^2 / 6``. Ruckig may switch the jerk inside a cycle
  (or finish its trajectory there); with ``|jerk| <= J`` the acceleration's slope, and its chord's, lie in
  ``[-J, J]``, so the acceleration leaves its chord by at most ``2 J min(t, dt - t)``: the velocity relation
  holds within ``J dt^2 / 2`` and the position relation within ``J dt^3 / 4`` (2e-4 rad/s and 2e-7 rad for the
  UR5e's 100 rad/s^3 at 2 ms).

A cycle is consistent when it satisfies one of the two. A command that moves the arm three times as far as its
velocity says, or a smoother that jumps to its target, satisfies neither.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ippo_ctrl.robot.model import JointLimits

#: Rounding slack of the exact relations [rad] and [rad/s].
ROUNDING = 1e-12
#: Relative slack of the limit checks (rounding only).
RTOL = 1e-9


class Sample(NamedTuple):
    """One command: joint positions [rad], velocities [rad/s] and accelerations [rad/s^2], each (nq,)."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray


def residuals(prev: Sample, new: Sample, dt: float, jerk: np.ndarray) -> dict[str, tuple[float, float]]:
    """Per integration (``"filter"``, ``"ruckig"``), the largest position [rad] and velocity [rad/s] residual of
    the cycle ``prev -> new`` less its tolerance: both <= 0 means the cycle satisfies that integration."""
    q0, qd0, qdd0 = (np.asarray(v, dtype=float) for v in prev)
    q1, qd1, qdd1 = (np.asarray(v, dtype=float) for v in new)
    j = float(np.max(jerk))
    filter_q = np.abs(q1 - (q0 + qd1 * dt)) - ROUNDING * (1 + np.abs(q0))
    filter_v = np.abs(qd1 - qd0 - qdd1 * dt) - ROUNDING * (1 + np.abs(qd0))
    ruckig_q = np.abs(q1 - (q0 + qd0 * dt + qdd0 * dt**2 / 2 + (qdd1 - qdd0) * dt**2 / 6))
    ruckig_q -= j * dt**3 / 4 + ROUNDING * (1 + np.abs(q0))
    ruckig_v = np.abs(qd1 - qd0 - (qdd0 + qdd1) * dt / 2) - j * dt**2 / 2 - ROUNDING
    return {
        "filter": (float(filter_q.max()), float(filter_v.max())),
        "ruckig": (float(ruckig_q.max()), float(ruckig_v.max())),
    }


def inconsistency(prev: Sample, new: Sample, dt: float, jerk: np.ndarray) -> str:
    """'' when the cycle ``prev -> new`` satisfies one of the two integrations (module docs), else why not."""
    found = residuals(prev, new, dt, jerk)
    if any(max(r) <= 0.0 for r in found.values()):
        return ""
    dq = np.asarray(new.q) - np.asarray(prev.q)
    return (
        f"q, qd, qdd disagree from one cycle to the next: dq = {dq.tolist()}, qd dt = {(new.qd * dt).tolist()}; "
        f"residuals over tolerance (position [rad], velocity [rad/s]): {found}"
    )


def limit_violation(prev: Sample, new: Sample, limits: JointLimits, dt: float) -> str:
    """'' when ``new`` is within every limit and ``prev -> new`` steps no further than the limits allow in one
    cycle (position range; velocity, acceleration and jerk, reported and from the stream's own differences)."""
    q, qd, qdd = new
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))):
        return f"non-finite command: {q}, {qd}, {qdd}"
    checks = {
        "position below the range": np.asarray(q) < limits.lower,
        "position above the range": np.asarray(q) > limits.upper,
        "velocity": np.abs(qd) > limits.velocity * (1 + RTOL),
        "acceleration": np.abs(qdd) > limits.acceleration * (1 + RTOL),
        "jerk": np.abs(np.asarray(qdd) - prev.qdd) > limits.jerk * dt * (1 + RTOL) + ROUNDING,
        "position step over the velocity limit": np.abs(np.asarray(q) - prev.q) > limits.velocity * dt * (1 + RTOL),
        "velocity step over the acceleration limit": np.abs(np.asarray(qd) - prev.qd)
        > limits.acceleration * dt * (1 + RTOL) + ROUNDING,
    }
    for what, broken in checks.items():
        if np.any(broken):
            return f"{what}: joints {np.flatnonzero(broken).tolist()} (q {q}, qd {qd}, qdd {qdd})"
    return ""


def assert_one_motion(samples: Sequence[Sample], limits: JointLimits, dt: float) -> None:
    """Every cycle of ``samples`` within the limits and consistent with the one before (module docs)."""
    for k in range(1, len(samples)):
        prev, new = samples[k - 1], samples[k]
        problem = limit_violation(prev, new, limits, dt) or inconsistency(prev, new, dt, limits.jerk)
        assert not problem, f"cycle {k}: {problem}"
