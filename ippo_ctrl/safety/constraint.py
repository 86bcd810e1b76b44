"""What a safety constraint is, and the building blocks every constraint shares.

**Decision variable.** Every constraint is a linear inequality ``G x <= h`` over ``x = qd_next`` [rad/s], the
joint velocity commanded for the next control cycle of ``dt`` [s] (2 ms at 500 Hz). The command that follows
from it is ``q_next = q + x dt`` [rad] and ``qdd_next = (x - qd) / dt`` [rad/s^2], with ``(q, qd, qdd)`` the
last command (:class:`MotionState`).

**Two kinds.** Each constraint is one module of :mod:`ippo_ctrl.safety.constraints` with a ``LABEL`` and a
numba-compiled kernel, the code the filter runs. A joint limit's ``bounds(state, params, lo, hi)`` bounds each
joint on its own, ``lo <= x <= hi`` (the rows ``[I; -I] x <= [hi; -lo]``, :func:`box`), from the
:class:`MotionState` and the :class:`JointLimitParams`; the filter intersects the limits into the QP's bounds.
A pair constraint's ``rows(...)`` writes one damper row and its lead row per collision pair of its kind
(:mod:`ippo_ctrl.safety.constraints.pairs`).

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

from ippo_ctrl.safety._jit import kernel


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


class JointLimitParams(NamedTuple):
    """The joint limits as every joint-limit kernel reads them.

    Attributes:
        lower_m: Lower position limits plus the margin kept from them [rad], shape (nq,).
        upper_m: Upper position limits less the margin [rad], shape (nq,).
        v_max: Velocity limits [rad/s], shape (nq,).
        a_max: Acceleration limits [rad/s^2], shape (nq,).
        j_max: Jerk limits [rad/s^3], shape (nq,).
        dt_s: Control cycle [s].
        reaction_s: Reaction time of the braking bounds [s] (``max a / j``), also the position lead's lead time.
    """

    lower_m: np.ndarray
    upper_m: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray
    dt_s: float
    reaction_s: float


@kernel
def braking_speed(distance: float, decel: float, reaction_s: float) -> float:
    """Largest speed ``v >= 0`` [unit/s] that can stop within ``distance`` [unit] (0 when ``distance <= 0``).

    Solves ``v t_r + v^2 / (2 a) = D`` for ``a = decel`` [unit/s^2], ``t_r = reaction_s`` [s] and
    ``D = max(distance, 0)``: ``v = sqrt((a t_r)^2 + 2 a D) - a t_r``.
    """
    d = max(distance, 0.0)
    at = decel * reaction_s
    return math.sqrt(at * at + 2.0 * decel * d) - at


@kernel
def approach_bound(gap: float, decel: float, reaction_s: float, time_s: float) -> float:
    """Largest speed [unit/s] toward a boundary ``gap`` [unit] away (0 when ``gap <= 0``).

    ``v_max = min(D / T, v_b(D))`` with ``D = max(gap, 0)``: within one step of ``T = time_s`` [s] the motion
    stays short of the boundary (the velocity damper of Kanehiro et al. 2008 with ``T = tau``, or one control
    cycle ``T = dt``), and it can still stop before it braking at ``decel`` [unit/s^2] after ``reaction_s``
    [s] (:func:`braking_speed`).
    """
    d = max(gap, 0.0)
    return min(d / time_s, braking_speed(d, decel, reaction_s))


#: The signs of every array :func:`unit_rows` handed out, by ``id`` (the arrays are cached, so ids stay valid).
_UNIT_SIGNS: dict[int, tuple[float, ...]] = {}


@lru_cache(maxsize=32)
def unit_rows(n: int, signs: tuple[float, ...]) -> np.ndarray:
    """``[s_0 I; s_1 I; ...]`` of shape (len(signs) n, n), read-only and cached (the box constraints' ``G``).

    :func:`~ippo_ctrl.safety.qp.build_qp` recognises these arrays and turns their rows into bounds without
    inspecting them (:func:`box_signs`).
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
