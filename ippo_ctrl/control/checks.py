"""The Controller's checks on what it is given: a measured state that cannot be right, timestamps that run
backwards or jump, and a target the arm cannot or must not reach.

Each returns ``""`` when all is well, else the reason in words (what came, what was expected). A bad state
is a sensor or link fault: the controller stops and latches (:meth:`~ippo_ctrl.control.Controller.resume`
ends it). A target problem belongs to the world the arm works in: the controller pauses and carries on by
itself once the target is valid again.
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel


def speed_problem(qd: np.ndarray, velocity_limit: np.ndarray, factor: float) -> str:
    """Whether the measured joint speeds ``qd`` [rad/s] exceed ``factor`` times the joints' limits: no arm moves
    that fast (a sensor, unit or wiring fault)."""
    over = np.abs(qd) > factor * velocity_limit
    if not np.any(over):
        return ""
    j = int(np.argmax(over))
    return (
        f"implausible state: joint {j + 1} moves at {float(qd[j]):.4g} rad/s, over {factor:g} x its limit of "
        f"{float(velocity_limit[j]):.4g} rad/s (a sensor fault)"
    )


def time_problem(t: float, previous: float | None, max_gap_s: float) -> str:
    """Whether the state's timestamp ``t`` [s] runs backwards from ``previous`` or jumps by more than
    ``max_gap_s`` [s]. An unchanged timestamp is allowed (a stale state, or a caller without timestamps)."""
    if previous is None or t == previous:
        return ""
    if t < previous:
        return f"state timestamp went backwards: {t:.6g} s after {previous:.6g} s"
    if t - previous > max_gap_s:
        return f"state timestamp jumped by {t - previous:.4g} s (expected <= {max_gap_s:g} s between states)"
    return ""


def target_problem(
    robot: RobotModel, collision: CollisionModel, target: np.ndarray, clearances: dict[str, float]
) -> str:
    """Why the TCP cannot or must not go to ``target`` [m]: beyond the arm's reach (:meth:`RobotModel.reach_gap`),
    under the table top (less than the table clearance above it), or within an obstacle's clearance
    (``clearances`` per pair kind [m]); ``""`` when none applies."""
    gap = robot.reach_gap(target)
    if gap > 0:
        return f"target {np.round(target, 4).tolist()} is out of reach ({gap:.3g} m beyond every TCP position)"
    height = collision.table.signed_distance(target) if collision.table is not None else np.inf
    if height < clearances["table"]:
        return (
            f"target {np.round(target, 4).tolist()} is under the table: {height:.4g} m above its top "
            f"(expected >= {clearances['table']} m)"
        )
    need = clearances["obstacle"]
    for k, surface in enumerate(collision.surface_distances(target).tolist()):
        if surface < need:
            return f"target is {surface:.4g} m from obstacle {k}'s surface (expected >= {need} m)"
    return ""
