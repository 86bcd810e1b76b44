"""The safety layer as a shield between any command stream and the robot: :class:`Shield`.

A caller with its own source of joint commands (a policy of its own, a teleoperation device, a planner, a
script) streams one command per cycle, joint positions or joint velocities, and gets back the command that is
safe to send: the same pipeline as :class:`~ippo_ctrl.control.Controller` after its policy, for any robot
(:class:`~ippo_ctrl.robot.RobotModel`, a UR or any arm from its URDF):

1. the command made valid: a malformed or non-finite one asks for rest (the arm brakes smoothly, and the next
   valid command carries on), positions clipped to the joint range less ``position_margin_rad``, speeds to
   the velocity limits;
2. Ruckig, one cycle toward it within the velocity, acceleration and jerk limits;
3. the safety filter (joint limits, clearance to obstacles, table and the arm itself, moving obstacles
   included), then the final guard; a state that is not plausible, or a world with no safe motion, stops the
   arm as the Controller does (``"paused"`` until the world is clear again, or ``"stopping"``/``"stopped"``
   for a fault, until :meth:`Shield.resume`).

Example, a teleoperation stream at 500 Hz::

    shield = Shield(RobotModel.from_name("ur5e"))
    shield.set_obstacles([Sphere([0.4, 0.2, 0.3], 0.05)])
    while True:
        state = robot.read()                               # RobotState(q, qd, t)
        out = shield.step(state, velocity=device.joint_velocity())
        robot.send(out.command.q, out.command.qd)          # e.g. servoJ
        if out.limited:
            print("limited by", out.limited)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ippo_ctrl import _validate
from ippo_ctrl.control.config import ControllerConfig
from ippo_ctrl.control.controller import Controller
from ippo_ctrl.control.types import JointCommand, RobotState
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import MotionState
from ippo_ctrl.scene.shapes import Obstacle

#: The smoother "limited" a position command that it left more than this far off in a cycle [rad], or a
#: velocity command more than this much off [rad/s] (a smooth stream's own lag stays below both).
SMOOTHING_TOL_RAD = 1e-4
SMOOTHING_TOL_RAD_S = 1e-3


class ShieldResult(NamedTuple):
    """What :meth:`Shield.step` sends and why.

    Attributes:
        command: The safe command (positions, velocities, accelerations, status, diagnostics).
        limited: What changed the caller's command, in order: ``"command: ..."`` (it was malformed or not
            finite: rest was asked for instead), ``"position"`` or ``"velocity"`` (clipped to the joint range
            or the speed limits), ``"smoothing"`` (Ruckig left it more than :data:`SMOOTHING_TOL_RAD` or
            :data:`SMOOTHING_TOL_RAD_S` off in this cycle), the safety
            filter's binding constraints (``"obstacle"``, ``"table"``, ``"self"``, ``"position"``, ...), and
            ``"stop: <reason>"`` while the arm is braking or held for a stop. Empty: sent as asked.
    """

    command: JointCommand
    limited: tuple[str, ...]


class Shield:
    """Filter a caller's joint commands, one per cycle, through Ruckig, the safety filter and the final guard.

    Args:
        robot: The arm (any :class:`~ippo_ctrl.robot.RobotModel`).
        config: The Controller's configuration (rates, limits scales, clearances, pause and resume); its
            ``mode`` is set to ``"shield"``. For a 1 kHz arm such as the Panda, ``ControllerConfig(
            control_rate_hz=1000.0, safety=SafetyConfig(dt_s=0.001))``.
    """

    def __init__(self, robot: RobotModel, config: ControllerConfig | None = None) -> None:
        config = ControllerConfig() if config is None else config
        self.controller = Controller(None, robot, dataclasses.replace(config, mode="shield"))

    @property
    def robot(self) -> RobotModel:
        return self.controller.robot

    def set_obstacles(self, obstacles: Sequence[Obstacle], t: float | None = None) -> None:
        """The obstacles (see :meth:`Controller.set_obstacles`, velocities estimated with ``t``)."""
        self.controller.set_obstacles(obstacles, t)

    def step(self, state: RobotState, position: object = None, velocity: object = None) -> ShieldResult:
        """One cycle: the safe command for the caller's joint ``position`` [rad] or ``velocity`` [rad/s]
        command (exactly one of them, shape (nq,)). A malformed or non-finite command is not an error: the arm
        brakes toward rest, reported in ``limited``."""
        if (position is None) == (velocity is None):
            raise InvalidInputError("Shield.step takes exactly one of position= or velocity=")
        controller, limited = self.controller, []
        kind, value = ("position", position) if position is not None else ("velocity", velocity)
        command = controller.step(state, reference=lambda cmd: self._follow(cmd, kind, value, limited))
        limited += [label for label in command.diagnostics.active if label not in limited]
        if command.status in ("stopping", "stopped", "paused", "fault"):
            limited.append(f"stop: {command.diagnostics.reason}")
        return ShieldResult(command, tuple(limited))

    def _follow(self, cmd: MotionState, kind: str, value: object, limited: list[str]) -> MotionState:
        """One smoother cycle from the last command ``cmd`` toward the caller's command, made valid first (a
        malformed or non-finite one asks for rest; positions kept in the joint range less
        ``position_margin_rad``, speeds within the velocity limits); what had to change goes to ``limited``."""
        c = self.controller
        nq = c.robot.nq
        try:
            ref = _validate.vector(value, nq, f"{kind} command")
        except InvalidInputError as exc:
            limited.append(f"command: {exc}")
            return c.smoother.track(cmd, np.zeros(nq))
        if kind == "position":
            clipped = np.clip(ref, c.q_low, c.q_high)
            out = c.smoother.step(cmd, clipped)
            off = np.any(np.abs(out.q - clipped) > SMOOTHING_TOL_RAD)
        else:
            clipped = np.clip(ref, -c.limits.velocity, c.limits.velocity)
            out = c.smoother.track(cmd, clipped)
            off = np.any(np.abs(out.qd - clipped) > SMOOTHING_TOL_RAD_S)
        if np.any(clipped != ref):
            limited.append(kind)
        if off:
            limited.append("smoothing")
        return out

    def request_stop(self, reason: str) -> None:
        """Brake to rest from the next cycle (see :meth:`Controller.request_stop`)."""
        self.controller.request_stop(reason)

    def resume(self) -> None:
        """Leave a completed stop (see :meth:`Controller.resume`)."""
        self.controller.resume()

    def reset(self) -> None:
        """Forget the last command: the next :meth:`step` starts from the state it is given."""
        self.controller.reset()
