"""The building blocks every safety constraint shares.

**Decision variable.** Every constraint is a linear inequality ``G x <= h`` over ``x = qd_next`` [rad/s], the
joint velocity commanded for the next control cycle of ``dt`` [s] (2 ms at 500 Hz). The command that follows
from it is ``q_next = q + x dt`` [rad] and ``qdd_next = (x - qd) / dt`` [rad/s^2], with ``(q, qd, qdd)`` the
last command (:class:`MotionState`).

**Braking awareness.** A bound on a speed toward a limit at distance ``D`` is never larger than
:func:`braking_speed`, the largest speed from which the motion can still stop within ``D`` when braking at
``a`` starts only after a reaction time ``t_r`` (the time a jerk-limited profile needs to build up the
deceleration, ``t_r = a / j``): ``v t_r + v^2 / (2 a) <= D``.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np


class Constraint(NamedTuple):
    """Linear inequalities ``G x <= h`` over the next joint velocity ``x`` [rad/s].

    Attributes:
        G: Shape (k, nq).
        h: Shape (k,); same units as ``G x``.
    """

    G: np.ndarray
    h: np.ndarray

    @property
    def inactive(self) -> bool:
        """Whether the constraint has no rows."""
        return self.G.shape[0] == 0

    @classmethod
    def empty(cls, nq: int) -> Constraint:
        """A constraint with no rows over ``nq`` joints."""
        return cls(np.empty((0, nq)), np.empty(0))

    def violation(self, x: np.ndarray) -> float:
        """Largest ``(G x - h)_i`` (<= 0 when ``x`` satisfies every row); ``-inf`` without rows."""
        if self.inactive:
            return -math.inf
        return float(np.max(self.G @ x - self.h))


class MotionState(NamedTuple):
    """The last command the constraints start from.

    Attributes:
        q: Joint positions [rad], shape (nq,).
        qd: Joint velocities [rad/s], shape (nq,).
        qdd: Joint accelerations [rad/s^2], shape (nq,).
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray


def braking_speed(distance: float | np.ndarray, decel: float | np.ndarray, reaction_s: float) -> np.ndarray:
    """Largest speed ``v >= 0`` [unit/s] that can stop within ``distance`` [unit] (0 when ``distance <= 0``).

    Solves ``v t_r + v^2 / (2 a) = D``: ``v = -a t_r + sqrt((a t_r)^2 + 2 a D)`` with ``D = max(distance, 0)``.
    """
    d = np.maximum(np.asarray(distance, dtype=float), 0.0)
    a = np.asarray(decel, dtype=float)
    at = a * reaction_s
    return -at + np.sqrt(at * at + 2.0 * a * d)


def approach_bound(
    distance_m: float, clearance_m: float, decel: float, reaction_s: float, damper_time_s: float
) -> float:
    """Approach speed [m/s] the damper allows at a surface distance ``d`` [m] to keep ``d >= d_s`` [m].

    ``v_max(d) = min((d - d_s) / tau, v_b(d - d_s))`` with ``d - d_s`` floored at 0: the velocity damper
    (Kanehiro et al. 2008) with time constant ``tau`` [s] and the braking bound :func:`braking_speed` at
    ``decel`` [m/s^2] after ``reaction_s`` [s]. At or inside the clearance only moving apart is allowed.
    """
    gap = max(distance_m - clearance_m, 0.0)
    at = decel * reaction_s
    return min(gap / damper_time_s, -at + math.sqrt(at * at + 2.0 * decel * gap))


#: The signs of every array :func:`unit_rows` handed out, by ``id`` (the arrays are cached, so ids stay valid).
_UNIT_SIGNS: dict[int, tuple[float, ...]] = {}


@lru_cache(maxsize=32)
def unit_rows(n: int, signs: tuple[float, ...]) -> np.ndarray:
    """``[s_0 I; s_1 I; ...]`` of shape (len(signs) n, n), read-only and cached (the box constraints' ``G``).

    :func:`~ippo_ctrl.safety.filter.build_qp` recognises these arrays and turns their rows into bounds
    without inspecting them (:func:`box_signs`).
    """
    out = np.vstack([s * np.eye(n) for s in signs])
    out.setflags(write=False)
    _UNIT_SIGNS[id(out)] = signs
    return out


def box(lo: np.ndarray, hi: np.ndarray) -> Constraint:
    """The per-joint bounds ``lo <= x <= hi`` as rows: ``[I; -I] x <= [hi; -lo]`` (``G`` from :func:`unit_rows`)."""
    return Constraint(unit_rows(lo.shape[0], (1.0, -1.0)), np.concatenate([hi, -lo]))


def box_signs(G: np.ndarray) -> tuple[float, ...] | None:
    """The block signs if ``G`` is an array from :func:`unit_rows`, else ``None``."""
    return _UNIT_SIGNS.get(id(G))
