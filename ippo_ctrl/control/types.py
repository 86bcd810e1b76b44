"""What goes into and comes out of one control cycle: :class:`RobotState`, :class:`JointCommand` and its
:class:`Diagnostics`."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

#: The statuses a :class:`JointCommand` can carry.
STATUSES = ("ok", "limited", "stopping", "stopped", "paused", "fault")


class RobotState(NamedTuple):
    """The measured robot state.

    Attributes:
        q: Joint positions [rad], shape (nq,).
        qd: Joint velocities [rad/s], shape (nq,).
        t: Time stamp [s].
    """

    q: Any
    qd: Any
    t: float = 0.0


class Diagnostics(NamedTuple):
    """What happened in one cycle.

    Attributes:
        min_clearance_m: Smallest signed distance over all pairs at the outgoing command [m] (``inf`` unknown).
        active: Labels of the binding constraints (``"position"``, ``"obstacle"``, ``"table"``, ...).
        solve_time_s: QP solve time [s] (0 when none was needed).
        reason: Why the controller is stopping or stopped ('' when running).
        policy_queried: Whether a new policy action took effect in this cycle (its query may have run over the
            cycles before: see :class:`~ippo_ctrl.control.Controller`).
        clearance_pair: The pair ``min_clearance_m`` belongs to, ``"<capsule>-<other>"`` (for example
            ``"forearm_tube-obstacle_1"``, ``"wrist_3-table"``); '' when unknown.
    """

    min_clearance_m: float
    active: tuple[str, ...]
    solve_time_s: float
    reason: str
    policy_queried: bool
    clearance_pair: str = ""


class JointCommand(NamedTuple):
    """The command for one cycle.

    Attributes:
        q: Joint positions [rad], shape (nq,).
        qd: Joint velocities [rad/s], shape (nq,).
        qdd: Joint accelerations [rad/s^2], shape (nq,).
        status: ``"ok"`` (the smoothed policy command, unchanged), ``"limited"`` (changed by the filter),
            ``"stopping"`` (controlled stop under way), ``"stopped"`` (at rest, until ``resume()``),
            ``"paused"`` (a stop the world caused, braking or at rest, that ends by itself: an obstacle too
            close, no safe motion, a target out of reach) or ``"fault"`` (the stop itself failed the final
            guard).
        diagnostics: See :class:`Diagnostics`.
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    status: str
    diagnostics: Diagnostics
