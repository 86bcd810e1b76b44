"""The task term of the hybrid and model modes: the TCP velocity toward a target position, or a target pose.

**Position.** ``v = v_t + k (p_t - p_e)`` [m/s], the correction capped at ``task_speed_m_s``, the target's
own velocity ``v_t`` fed forward; its rows are the TCP's linear Jacobian (base-frame axes).

**Orientation** (a target rotation ``R_t``, optional). The error is the rotation vector
``e = log3(R_e^T R_t)`` (Pinocchio's log map) in the tool's own axes: the rotation that takes the tool to the
target. Each tool axis ``i`` may have a tolerance ``tol_i`` [rad]: the part of ``e_i`` within it is not
corrected (a dead band), and an infinite tolerance frees the axis (its row is left out, so the joints may turn
the tool about it as they like: a symmetric tool, a suction cup). The turning rate
``w = k e'`` [rad/s] (``e'`` the error beyond the bands, capped at ``task_turn_speed_rad_s``) is asked of the
tool's angular Jacobian in its own axes, ``R_e^T J_w``. The orientation rows are multiplied by
``orientation_length_m``, so that the objective weighs one radian like that many metres.

The policy leads on position; the task term, where it leads (model mode, or hybrid mode near the target or
after a stall), reaches the whole pose.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ippo_ctrl import _validate
from ippo_ctrl.control.config import ControllerConfig
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety.qp import TaskTerm


class PoseTarget(NamedTuple):
    """What the task term reaches.

    Attributes:
        position: Target TCP position [m], (3,), base frame.
        velocity: Its velocity [m/s], (3,), fed forward.
        rotation: Target TCP orientation (3, 3) in the base frame, or ``None`` for a free orientation.
        tolerance_rad: Per tool axis (x, y, z), the orientation error left uncorrected [rad], (3,); ``inf``
            frees the axis.
    """

    position: np.ndarray
    velocity: np.ndarray
    rotation: np.ndarray | None
    tolerance_rad: np.ndarray


def rotation_of(orientation: object) -> np.ndarray:
    """A target orientation as a rotation matrix: a 3x3 rotation matrix, or a unit quaternion ``(x, y, z, w)``
    (ROS's order), normalised; raises :class:`InvalidInputError` for anything else."""
    try:
        value = np.asarray(orientation, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"orientation must be a 3x3 rotation matrix or a quaternion (x, y, z, w). Got: {orientation!r}"
        ) from exc
    if value.shape == (4,) and np.all(np.isfinite(value)):
        norm = float(np.linalg.norm(value))
        if abs(norm - 1.0) > 1e-3:
            raise InvalidInputError(f"orientation quaternion (x, y, z, w) must have unit length. Got norm {norm:.6g}")
        return pin.Quaternion(value / norm).matrix()  # Pinocchio's coefficient order is (x, y, z, w)
    if value.shape == (3, 3) and np.all(np.isfinite(value)):
        if not np.allclose(value.T @ value, np.eye(3), atol=1e-6) or np.linalg.det(value) < 0:
            raise InvalidInputError(f"orientation must be orthonormal with determinant +1. Got: {value.tolist()}")
        return value.copy()
    raise InvalidInputError(
        f"orientation must be a 3x3 rotation matrix or a quaternion (x, y, z, w). Got shape {value.shape}"
    )


def tolerances(tolerance_rad: object) -> np.ndarray:
    """Per tool axis tolerances [rad], (3,): a number for all three or three numbers, each >= 0 (``inf``
    frees the axis)."""
    if tolerance_rad is None:
        return np.zeros(3)
    value = np.broadcast_to(np.asarray(tolerance_rad, dtype=float), (3,)).copy()
    if np.any(np.isnan(value)) or np.any(value < 0):
        raise InvalidInputError(f"tolerance_rad must be >= 0 (inf frees an axis). Got: {value.tolist()}")
    return value


def orientation_error(rotation_now: np.ndarray, rotation_target: np.ndarray) -> np.ndarray:
    """The rotation vector [rad], (3,), in the tool's axes, that turns ``rotation_now`` into ``rotation_target``:
    ``log3(R_now^T R_target)``; its norm is the angle between them."""
    return pin.log3(rotation_now.T @ rotation_target)


def beyond_tolerance(error: np.ndarray, tolerance_rad: np.ndarray) -> np.ndarray:
    """``error`` [rad] less each axis's dead band: ``sign(e) max(|e| - tol, 0)`` (0 on a free axis)."""
    finite = np.where(np.isfinite(tolerance_rad), tolerance_rad, 0.0)
    out = np.sign(error) * np.maximum(np.abs(error) - finite, 0.0)
    return np.where(np.isfinite(tolerance_rad), out, 0.0)


def task_term(robot: RobotModel, q: np.ndarray, target: PoseTarget, config: ControllerConfig) -> TaskTerm:
    """The task at joint positions ``q`` [rad] (module docstring): its rows, desired velocity and weight."""
    jac = robot.frame_jacobian(q, robot.tcp_frame)  # also places the TCP frame at q
    tcp = robot.data.oMf[robot.frame_id(robot.tcp_frame)]
    v = config.task_gain_per_s * (target.position - tcp.translation)
    speed = float(np.linalg.norm(v))
    if speed > config.task_speed_m_s:
        v *= config.task_speed_m_s / speed
    v += target.velocity
    if target.rotation is None:
        return TaskTerm(jac[:3], v, config.task_weight)
    rotation = tcp.rotation
    error = beyond_tolerance(orientation_error(rotation, target.rotation), target.tolerance_rad)
    w = config.task_gain_per_s * error
    turn = float(np.linalg.norm(w))
    if turn > config.task_turn_speed_rad_s:
        w *= config.task_turn_speed_rad_s / turn
    keep = np.isfinite(target.tolerance_rad)
    length = config.orientation_length_m
    rows = np.vstack([jac[:3], length * (rotation.T @ jac[3:])[keep]])
    return TaskTerm(rows, np.concatenate([v, length * w[keep]]), config.task_weight)


def task_velocity(task: TaskTerm, damping: float) -> np.ndarray:
    """The task's joint velocity [rad/s] by damped least squares:
    ``x = argmin |J x - v|^2 + lambda^2 |x|^2 = J^T (J J^T + lambda^2 I)^-1 v``."""
    jac = task.jacobian
    return jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(jac.shape[0]), task.velocity)


def pose_errors(robot: RobotModel, q: np.ndarray, target: PoseTarget) -> tuple[float, float]:
    """The TCP's position error [m] and orientation error [rad] (beyond the tolerances; 0 without a target
    orientation) at ``q``."""
    pose = robot.tcp_pose(q)
    position = float(np.linalg.norm(target.position - pose[:3, 3]))
    if target.rotation is None:
        return position, 0.0
    error = beyond_tolerance(orientation_error(pose[:3, :3], target.rotation), target.tolerance_rad)
    return position, float(np.linalg.norm(error))


def make_target(position: np.ndarray, velocity: np.ndarray, orientation: object, tolerance_rad: object) -> PoseTarget:
    """A :class:`PoseTarget` from :meth:`~ippo_ctrl.control.Controller.set_target`'s arguments."""
    rotation = None if orientation is None else rotation_of(orientation)
    tol = tolerances(tolerance_rad)
    if rotation is not None and not np.any(np.isfinite(tol)):
        rotation = None  # every axis free: a position target
    return PoseTarget(_validate.vector(position, 3, "target"), velocity, rotation, tol)


__all__ = [
    "PoseTarget",
    "beyond_tolerance",
    "make_target",
    "orientation_error",
    "pose_errors",
    "rotation_of",
    "task_term",
    "task_velocity",
]
