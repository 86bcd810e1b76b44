"""The safety filter's hot path, compiled with numba: the same arithmetic as the numpy modules, in loops.

Every 2 ms the filter computes about 40 joint bounds and a few dozen distance rows over 6 joints. In numpy
each of those small array operations costs about a microsecond here, whatever its size, and they add up to
more than the whole cycle's budget. These kernels do the same arithmetic as the readable numpy modules
(:mod:`~ippo_ctrl.safety.position_limit`, :mod:`~ippo_ctrl.safety.velocity_limit`,
:mod:`~ippo_ctrl.safety.acceleration_limit`, :mod:`~ippo_ctrl.safety.jerk_limit` and
:func:`~ippo_ctrl.safety._pair_rows.damper_rows`), which stay the specification:
``tests/test_safety_constraints.py`` checks that both give the same rows. Compiled once and cached on disk
(``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _ramp_room(gap: float, w: float) -> float:
    """The largest velocity step ``u`` [rad/s] toward a limit ``gap`` away that leaves room to ramp the
    acceleration ``u / dt`` down at the jerk limit ``j``: ``u + u^2 / (2 w) <= gap`` with ``w = j dt^2``, i.e.
    ``u = 2 gap / (1 + sqrt(1 + 2 gap / w))``; past the limit (``gap < 0``) ``u = gap``, back toward it. See
    :func:`ippo_ctrl.safety.velocity_limit.velocity_bounds`."""
    if gap <= 0.0:
        return gap
    return 2.0 * gap / (1.0 + math.sqrt(1.0 + 2.0 * gap / w))


@njit(cache=True)
def _room_speed(room: float, a: float, at: float, dt: float) -> float:
    """The largest speed toward a limit ``room >= 0`` away [rad/s]: inside it after one cycle, and able to stop
    in it braking at ``a`` after the reaction ``at / a`` (:func:`~ippo_ctrl.safety.constraint.braking_speed`)."""
    return min(room / dt, math.sqrt(at * at + 2.0 * a * room) - at)


@njit(cache=True)
def joint_bounds(
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    upper_m: np.ndarray,
    lower_m: np.ndarray,
    v_max: np.ndarray,
    a_max: np.ndarray,
    j_max: np.ndarray,
    dt: float,
    reaction_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows 0-4 of ``lo, hi`` (5, nq): position, velocity, acceleration, jerk and position-lead bounds on ``x``
    [rad/s]; and their intersection ``lb, ub`` (nq,). ``upper_m``/``lower_m`` are the position limits less the
    margin; ``reaction_s`` is also the position lead's time (see
    :func:`~ippo_ctrl.safety.position_limit.position_lead_bounds`)."""
    n = q.shape[0]
    lo = np.empty((5, n))
    hi = np.empty((5, n))
    lead = reaction_s / dt
    lb = np.empty(n)
    ub = np.empty(n)
    for i in range(n):
        a = a_max[i]
        at = a * reaction_s
        room_up = max(upper_m[i] - q[i], 0.0)
        room_lo = max(q[i] - lower_m[i], 0.0)
        hi[0, i] = _room_speed(room_up, a, at, dt)
        lo[0, i] = -_room_speed(room_lo, a, at, dt)
        v = v_max[i]
        hi[1, i] = qd[i] + _ramp_room(v - qd[i], j_max[i] * dt * dt)
        lo[1, i] = qd[i] - _ramp_room(v + qd[i], j_max[i] * dt * dt)
        step = a * dt
        hi[2, i] = qd[i] + step
        lo[2, i] = qd[i] - step
        centre = qd[i] + qdd[i] * dt
        jstep = j_max[i] * dt * dt
        hi[3, i] = centre + jstep
        lo[3, i] = centre - jstep
        low = max(max(lo[0, i], lo[1, i]), max(lo[2, i], lo[3, i]))
        high = min(min(hi[0, i], hi[1, i]), min(hi[2, i], hi[3, i]))
        # the position lead: today's speed t_l ahead against the braking speed at the room left then
        ahead_up = max(room_up - reaction_s * max(qd[i], 0.0), 0.0)
        ahead_lo = max(room_lo - reaction_s * max(-qd[i], 0.0), 0.0)
        hi[4, i] = max((_room_speed(ahead_up, a, at, dt) + lead * qd[i]) / (1.0 + lead), low)
        lo[4, i] = min(-(_room_speed(ahead_lo, a, at, dt) - lead * qd[i]) / (1.0 + lead), high)
        lb[i] = max(low, lo[4, i])
        ub[i] = min(high, hi[4, i])
    return lo, hi, lb, ub


@njit(cache=True)
def _add_gradient(
    g: np.ndarray, sign: float, n: np.ndarray, p: np.ndarray, jac: np.ndarray, support: np.ndarray
) -> None:
    """``g += sign * n^T J_p`` with ``n^T J_p[:, j] = (n^T v_j + (p x n)^T w_j) support[j]``."""
    c0 = p[1] * n[2] - p[2] * n[1]
    c1 = p[2] * n[0] - p[0] * n[2]
    c2 = p[0] * n[1] - p[1] * n[0]
    for j in range(g.shape[0]):
        if support[j] != 0.0:
            value = n[0] * jac[0, j] + n[1] * jac[1, j] + n[2] * jac[2, j]
            value += c0 * jac[3, j] + c1 * jac[4, j] + c2 * jac[5, j]
            g[j] += sign * value * support[j]


@njit(cache=True)
def distance_rows(
    distance: np.ndarray,
    normal: np.ndarray,
    point_robot: np.ndarray,
    point_other: np.ndarray,
    frame: np.ndarray,
    other_frame: np.ndarray,
    relative: np.ndarray,
    clearance: np.ndarray,
    other_velocity: np.ndarray,
    jac: np.ndarray,
    frame_support: np.ndarray,
    qd: np.ndarray,
    a_max: np.ndarray,
    decel_fraction: float,
    reaction_s: float,
    damper_time_s: float,
    lead_s: float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~ippo_ctrl.safety._pair_rows.damper_rows` for every pair at once (see there for the rows).

    Per pair ``i``: ``relative[i]`` subtracts the other capsule's gradient (self pairs), ``clearance[i]`` [m]
    and ``other_velocity[i]`` [m/s] as given. ``jac`` is Pinocchio's world-frame joint Jacobian ``data.J``.
    Returns ``G`` (k or 2k, nv) and ``h``; a pair without a usable normal gets ``0 x <= -1``.
    """
    k = distance.shape[0]
    nv = jac.shape[1]
    per = 2 if lead_s > 0 else 1
    lead = lead_s / dt
    G = np.zeros((per * k, nv))
    h = np.empty(per * k)
    n = np.empty(3)
    g = np.empty(nv)
    for i in range(k):
        d = distance[i]
        norm = math.sqrt(normal[i, 0] ** 2 + normal[i, 1] ** 2 + normal[i, 2] ** 2)
        usable = math.isfinite(norm) and norm > 0.5
        if usable:
            for r in range(3):
                n[r] = normal[i, r] / norm
        else:  # Coal's normal is degenerate: the witness-point direction, if that is usable
            length = 0.0
            for r in range(3):
                n[r] = point_other[i, r] - point_robot[i, r]
                length += n[r] * n[r]
            length = math.sqrt(length)
            usable = math.isfinite(length) and length > 1e-9 and math.isfinite(d)
            if usable:
                scale = (1.0 if d >= 0 else -1.0) / length
                for r in range(3):
                    n[r] *= scale
        if not usable:
            for r in range(per):
                h[per * i + r] = -1.0  # G row stays 0: infeasible on purpose
            continue
        g[:] = 0.0
        _add_gradient(g, 1.0, n, point_robot[i], jac, frame_support[frame[i]])
        if relative[i]:
            _add_gradient(g, -1.0, n, point_other[i], jac, frame_support[other_frame[i]])
        shift = n[0] * other_velocity[i, 0] + n[1] * other_velocity[i, 1] + n[2] * other_velocity[i, 2]
        decel = 0.0
        g_qd = 0.0
        for j in range(nv):
            decel += abs(g[j]) * a_max[j]
            g_qd += g[j] * qd[j]
        decel *= decel_fraction
        at = decel * reaction_s
        gap = max(d - clearance[i], 0.0)
        bound = min(gap / damper_time_s, math.sqrt(at * at + 2.0 * decel * gap) - at)
        if per == 1:
            G[i, :] = g
            h[i] = bound + shift
        else:
            ahead = d - lead_s * max(g_qd - shift, 0.0)
            gap_ahead = max(ahead - clearance[i], 0.0)
            bound_ahead = min(gap_ahead / damper_time_s, math.sqrt(at * at + 2.0 * decel * gap_ahead) - at)
            G[2 * i, :] = g
            for j in range(nv):
                G[2 * i + 1, j] = (1.0 + lead) * g[j]
            h[2 * i] = bound + shift
            h[2 * i + 1] = bound_ahead + shift + lead * g_qd
    return G, h


@njit(cache=True)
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


@njit(cache=True)
def binding(
    x: np.ndarray, lo: np.ndarray, hi: np.ndarray, G: np.ndarray, h: np.ndarray, row_group: np.ndarray, tol: float
) -> tuple[float, np.ndarray]:
    """How ``x`` meets a stack: the largest violation over bounds and rows (<= 0: feasible; ``inf`` when
    anything is NaN), and per group whether it binds (violation > ``-tol``). Groups ``0..b-1`` are the bound
    rows ``lo``/``hi`` (b, nq); group ``b + row_group[r]`` holds row ``r`` of ``G x <= h``."""
    nb, n = lo.shape
    groups = nb + (row_group.max() + 1 if row_group.shape[0] else 0)
    flags = np.zeros(groups, dtype=np.bool_)
    worst = -np.inf
    for b in range(nb):
        for i in range(n):
            v = max(x[i] - hi[b, i], lo[b, i] - x[i])
            if v != v:  # NaN
                worst = np.inf
                flags[b] = True
            else:
                worst = max(worst, v)
                if v > -tol:
                    flags[b] = True
    for r in range(G.shape[0]):
        v = -h[r]
        for i in range(n):
            v += G[r, i] * x[i]
        if v != v:
            worst = np.inf
            flags[nb + row_group[r]] = True
        else:
            worst = max(worst, v)
            if v > -tol:
                flags[nb + row_group[r]] = True
    return worst, flags


@njit(cache=True)
def qp_defect(P: np.ndarray, c: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> int:
    """0 for a well-formed QP; 1 when the cost or a row is not finite or a bound is NaN; 2 + j when joint ``j``
    has ``lb > ub`` (infeasible)."""
    for a in (P.ravel(), c, G.ravel(), h):
        for v in a:
            if not math.isfinite(v):
                return 1
    for j in range(lb.shape[0]):
        if lb[j] != lb[j] or ub[j] != ub[j]:
            return 1
    for j in range(lb.shape[0]):
        if lb[j] > ub[j]:
            return 2 + j
    return 0


@njit(cache=True)
def daqp_limits(lb: np.ndarray, ub: np.ndarray, h: np.ndarray, inf: float) -> tuple[np.ndarray, np.ndarray]:
    """daqp's ``bupper, blower``: the bounds (``+-inf`` as ``+-inf``) as its first ``n`` simple constraints,
    then the rows of ``G x <= h`` (no lower side)."""
    n, m = lb.shape[0], h.shape[0]
    upper = np.empty(n + m)
    lower = np.empty(n + m)
    for j in range(n):
        upper[j] = min(ub[j], inf)
        lower[j] = max(lb[j], -inf)
    for r in range(m):
        upper[n + r] = h[r]
        lower[n + r] = -inf
    return upper, lower


@njit(cache=True)
def clamp_and_excess(
    x: np.ndarray, lb: np.ndarray, ub: np.ndarray, G: np.ndarray, h: np.ndarray
) -> tuple[np.ndarray, float, bool]:
    """``x`` clamped into ``[lb, ub]``, the largest ``(G x - h)_r`` there (``-inf`` without rows), and whether
    every entry of ``x`` was finite (when not, the other two mean nothing)."""
    for v in x:
        if not math.isfinite(v):
            return x, np.inf, False
    out = np.minimum(np.maximum(x, lb), ub)
    excess = -np.inf
    for r in range(G.shape[0]):
        v = -h[r]
        for i in range(out.shape[0]):
            v += G[r, i] * out[i]
        excess = max(excess, v)
    return out, excess, True


@njit(cache=True)
def max_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    """``max |a - b|`` (NaN when any entry is NaN)."""
    worst = 0.0
    for i in range(a.shape[0]):
        d = abs(a[i] - b[i])
        if d != d:
            return np.nan
        worst = max(worst, d)
    return worst


@njit(cache=True)
def advance(q: np.ndarray, qd: np.ndarray, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The command of one cycle at the velocity ``x``: ``q + x dt`` and the acceleration ``(x - qd) / dt``."""
    return q + x * dt, (x - qd) / dt
