"""What the safety filter's fallbacks check beyond the stack, when no velocity keeps every row
(:meth:`~ippo_ctrl.safety.filter.SafetyFilter.filter`): each pair's approach and its distance a cycle ahead
(a softened row may be missed only while every pair stays outside its clearance), and whether the arm could
still come to rest before an approaching obstacle reaches the clearance (an evasion that misses an obstacle's
protective separation may go on only while it could); and the room a steered brake keeps for a cycle of
constant jerk."""

from __future__ import annotations

import numpy as np

from ippo_ctrl.robot.collision import NearSet
from ippo_ctrl.robot.model import JointLimits
from ippo_ctrl.safety.constraint import MotionState
from ippo_ctrl.safety.constraints.pairs import unit_normal


def approach_shift(near: NearSet, velocities: np.ndarray) -> np.ndarray:
    """Per pair of ``near``, ``n^T v_b`` [m/s]: the other shape's own velocity along the unit normal from the arm
    (negative: it comes on; ``velocities`` (n_obstacles, 3) [m/s]), the normal as the distance rows take it
    (:func:`~ippo_ctrl.safety.constraints.pairs.unit_normal`); 0 for the table and self pairs, and for a pair
    without a usable normal (its rows are infeasible on purpose)."""
    shift = np.zeros(near.size)
    start, stop = near.bounds.get("obstacle", (0, 0))
    n = np.empty(3)
    for i in range(start, stop):
        if unit_normal(near.normal[i], near.point_robot[i], near.point_other[i], float(near.distance[i]), n):
            shift[i] = float(n @ velocities[near.obstacle[i]])
    return shift


def next_distances(near: NearSet, g: np.ndarray, shift: np.ndarray, x: np.ndarray, dt_s: float) -> np.ndarray:
    """Each pair's distance [m] one cycle of ``x`` [rad/s] ahead, to first order: ``d - dt (g x - shift)``, with
    ``g`` (k, nq) the pairs' closing rates and ``shift`` from :func:`approach_shift`."""
    return near.distance - dt_s * (g @ x - shift)


def stopping_time_s(qd: np.ndarray, qdd: np.ndarray, a_max: np.ndarray, j_max: np.ndarray) -> float:
    """An upper bound [s] on the time a jerk-limited brake takes from velocity ``qd`` [rad/s] and acceleration
    ``qdd`` [rad/s^2] to rest, the slowest joint: first the acceleration ramps to zero (``|a| / j``, the speed
    growing by ``a^2 / (2 j)`` where it pushes the motion on), then full deceleration builds up (``a_max / j``)
    and takes the speed to zero (``v / a_max``)."""
    pushes = qd * qdd > 0
    speed = np.abs(qd) + np.where(pushes, qdd**2 / (2 * j_max), 0.0)
    return float(np.max(np.abs(qdd) / j_max + a_max / j_max + speed / a_max))


def _stop_way(speed: np.ndarray, a_max: np.ndarray, j_max: np.ndarray) -> np.ndarray:
    """The way [rad] a jerk-limited brake from ``speed`` [rad/s] (>= 0) at zero acceleration covers: the
    deceleration ramps up to ``a_max`` (or as far as the speed needs), holds and ramps back down."""
    full = speed >= a_max**2 / j_max
    return np.where(full, speed * (speed / a_max + a_max / j_max) / 2, speed * np.sqrt(speed / j_max))


def brake_travel(
    qd: np.ndarray, qdd: np.ndarray, a_max: np.ndarray, j_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per joint, the way [rad] of a jerk-limited brake from velocity ``qd`` [rad/s] and acceleration ``qdd``
    [rad/s^2], signed as the motion: ``(farthest, rest)``, the way to the point farthest along the motion and
    the way to where the joint comes to rest. First the acceleration ramps to zero at ``j_max``: one that
    pushes the motion on adds ``a^2 / (2 j)`` to the speed; one that brakes takes ``a^2 / (2 j)`` from it, and
    where that is more than the speed the joint turns back (a jerk-limited brake that comes in too hard
    overshoots rest). Then the brake of :func:`_stop_way` from the speed left. Where the acceleration brakes
    but the joint does not turn back, the way is overestimated (the deceleration is let go before it is
    built up again)."""
    sign = np.where(qd != 0.0, np.sign(qd), np.sign(qdd))
    speed, a = np.abs(qd), sign * qdd  # a > 0 pushes on
    ramp_s = np.abs(a) / j_max
    first = speed * ramp_s + a * ramp_s**2 / 2 - np.sign(a) * j_max * ramp_s**3 / 6
    left = speed + np.sign(a) * a**2 / (2 * j_max)  # negative: the joint turns back
    back = left < 0.0
    # Turning back: the farthest point is where the speed crosses zero during the ramp (t = the root of
    # speed + a t + j t^2 / 2 = 0 with a < 0, the earlier one).
    t0 = np.where(back, (-a - np.sqrt(np.maximum(a**2 - 2 * j_max * speed, 0.0))) / j_max, 0.0)
    crossing = speed * t0 + a * t0**2 / 2 + j_max * t0**3 / 6
    rest = first + np.where(back, -1.0, 1.0) * _stop_way(np.abs(left), a_max, j_max)
    farthest = np.where(back, crossing, rest)
    return sign * farthest, sign * rest


def stops_in_time(
    near: NearSet,
    shift: np.ndarray,
    g: np.ndarray,
    x: np.ndarray,
    stop_s: float,
    clearance_m: float,
    approach_floor_m_s: float,
) -> bool:
    """Whether an arm that commands ``x`` [rad/s] and then brakes to rest in ``stop_s`` [s] stays outside
    ``clearance_m`` [m] of every obstacle pair of ``near``: each obstacle covers ``v stop_s`` toward the arm
    (``v = max(-shift, approach_floor_m_s)``, its approach now, ``shift`` from :func:`approach_shift`; the
    direction between the two turns as both move, so this is no bound on the approach during the stop, and
    ``SafetyConfig.approach_speed_m_s`` is the floor for a cell that needs one), and the arm's point closes
    at ``g x`` (``g`` the pairs' closing rates), slowing linearly to rest, so it covers ``g x stop_s / 2`` (away
    from the obstacle where negative)."""
    start, stop = near.bounds.get("obstacle", (0, 0))
    if stop == start:
        return True
    covered = np.maximum(-shift[start:stop], approach_floor_m_s) * stop_s + (g[start:stop] @ x) * stop_s / 2
    return bool(np.all(near.distance[start:stop] - covered >= clearance_m))


def constant_jerk_velocities(state: MotionState, limits: JointLimits, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per joint, the range [rad/s] of next velocities a cycle of constant jerk reaches from ``state`` within the
    jerk limit and with an end acceleration within the acceleration limit: the mean acceleration within half a
    cycle's jerk of ``state.qdd``, the end acceleration ``2 (x - qd) / dt - qdd`` within ``+-a_max``."""
    half = limits.jerk * dt_s / 2
    low = np.maximum(state.qdd - half, (state.qdd - limits.acceleration) / 2)
    high = np.minimum(state.qdd + half, (state.qdd + limits.acceleration) / 2)
    return state.qd + low * dt_s, state.qd + high * dt_s
