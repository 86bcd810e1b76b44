"""The continuity guard: the last check between the controller and the robot.

:class:`Controller.step <ippo_ctrl.control.controller.Controller.step>` already guarantees its own commands; this
guard checks what actually leaves the loop, against the last command sent (a controller reset or swapped
between cycles, a bug in code between the controller and the backend). With the limits ``v`` [rad/s], ``a``
[rad/s^2], ``j`` [rad/s^3], the joint range ``[lower, upper]`` [rad] and the period ``dt`` [s], a command
``(q, qd, qdd)`` following the sent ``(q', qd', qdd')`` passes when it is finite and, per joint,

* ``lower <= q <= upper``, ``|qd| <= v``, ``|qdd| <= a``;
* ``|q - q'| <= v dt``, ``|qd - qd'| <= a dt``, ``|qdd - qdd'| <= j dt`` (no jump beyond what the limits
  allow in one cycle);

the first command of a run instead lies within ``start_tolerance_rad`` of the measured positions (libfranka's
"start pose too far" check). Each bound is widened by the relative slack ``rtol`` (rounding only) plus 1e-12.
"""

from __future__ import annotations

import math

import numpy as np

from ippo_ctrl.control import JointCommand, RobotState
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot.model import JointLimits

#: Absolute slack of every bound (floating-point rounding of values near 0).
GUARD_ATOL = 1e-12


class CommandGuard:
    """Checks each outgoing command against the limits and the last one sent; see the module docs.

    Args:
        limits: The limits to hold (the controller's ``limits``).
        dt_s: The control period [s].
        start_tolerance_rad: Largest gap [rad] between the first command and the measured positions.
        rtol: Relative slack of every bound.
    """

    def __init__(self, limits: JointLimits, dt_s: float, start_tolerance_rad: float, rtol: float = 1e-6) -> None:
        for name, value in (("dt_s", dt_s), ("start_tolerance_rad", start_tolerance_rad), ("rtol", rtol)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigurationError(f"CommandGuard {name} must be a finite number >= 0. Got: {value!r}")
        self.limits = limits
        self.dt_s = float(dt_s)
        self.start_tolerance_rad = float(start_tolerance_rad)
        tol = 1.0 + rtol
        self._v, self._a = limits.velocity * tol, limits.acceleration * tol
        self._dq = limits.velocity * dt_s * tol + GUARD_ATOL
        self._dqd = limits.acceleration * dt_s * tol + GUARD_ATOL
        self._dqdd = limits.jerk * dt_s * tol + GUARD_ATOL
        self.nq = int(limits.velocity.shape[0])
        # The hot path's bounds on |(q - mid, qd, qdd, q - q', qd - qd', qdd - qdd')|; the range a little inside.
        self._mid = 0.5 * (limits.lower + limits.upper)
        half = 0.5 * (limits.upper - limits.lower) - GUARD_ATOL
        self._bounds = np.concatenate((half, self._v, self._a, self._dq, self._dqd, self._dqdd))
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def last(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The last accepted command ``(q, qd, qdd)``, or ``None`` at the start of a run."""
        return self._prev

    def reset(self) -> None:
        """Start a run: the next command is checked against the measured state."""
        self._prev = None

    def check(self, command: JointCommand, state: RobotState) -> str:
        """What is wrong with ``command`` ('' if nothing); ``state`` is this cycle's measured state."""
        prev = self._prev
        if prev is not None:
            # The hot path, every bound in one comparison (NaN fails it); the slow path below finds the cause.
            try:
                q, qd, qdd = command.q, command.qd, command.qdd
                x = np.concatenate((q - self._mid, qd, qdd, q - prev[0], qd - prev[1], qdd - prev[2]))
                if x.shape == self._bounds.shape and float(np.max(np.abs(x) - self._bounds)) <= 0.0:
                    return ""
            except (AttributeError, TypeError, ValueError):
                pass
        return self._diagnose(command, state)

    def _diagnose(self, command: JointCommand, state: RobotState) -> str:
        """:meth:`check`, one bound at a time, with the message."""
        try:
            q = np.asarray(command.q, dtype=float)
            qd = np.asarray(command.qd, dtype=float)
            qdd = np.asarray(command.qdd, dtype=float)
        except (AttributeError, TypeError, ValueError) as exc:
            return f"malformed command: {exc}"
        n = self.nq
        if q.shape != (n,) or qd.shape != (n,) or qdd.shape != (n,):
            return f"command must have shape ({n},). Got: {q.shape}, {qd.shape}, {qdd.shape}"
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))):
            return f"non-finite command: q = {q.tolist()}, qd = {qd.tolist()}"
        lim = self.limits
        problem = (
            _first(q < lim.lower, q, "position below the joint range", lim.lower, "rad")
            or _first(q > lim.upper, q, "position above the joint range", lim.upper, "rad")
            or _first(np.abs(qd) > self._v, qd, "velocity over the limit", lim.velocity, "rad/s")
            or _first(np.abs(qdd) > self._a, qdd, "acceleration over the limit", lim.acceleration, "rad/s^2")
        )
        if problem:
            return problem
        prev = self._prev
        if prev is None:
            measured = np.asarray(state.q, dtype=float)
            if measured.shape == (n,) and np.all(np.isfinite(measured)):
                gap = float(np.max(np.abs(q - measured)))
                if gap > self.start_tolerance_rad:
                    return (
                        f"the first command is {gap:.4g} rad from the measured state "
                        f"(expected <= {self.start_tolerance_rad} rad)"
                    )
            return ""
        pq, pqd, pqdd = prev
        return (
            _first(np.abs(q - pq) > self._dq, q - pq, "position jumps", self._dq, "rad in one cycle")
            or _first(np.abs(qd - pqd) > self._dqd, qd - pqd, "velocity jumps", self._dqd, "rad/s in one cycle")
            or _first(
                np.abs(qdd - pqdd) > self._dqdd, qdd - pqdd, "acceleration jumps", self._dqdd, "rad/s^2 in one cycle"
            )
        )

    def accept(self, command: JointCommand) -> None:
        """Remember ``command`` as the last one sent."""
        self._prev = (
            np.array(command.q, dtype=float),
            np.array(command.qd, dtype=float),
            np.array(command.qdd, dtype=float),
        )


def _first(bad: np.ndarray, values: np.ndarray, what: str, bound: np.ndarray, unit: str) -> str:
    """'' when no joint is ``bad``, else a message naming the first one, its value and its bound."""
    if not bad.any():
        return ""
    j = int(np.flatnonzero(bad)[0])
    return f"{what}: joint {j} at {values[j]:.6g} (bound {bound[j]:.6g} {unit})"
