"""The control cycle: :class:`Controller` (policy, smoothing, hybrid task term, safety filter, final guard)
and the Ruckig :class:`~ippo_ctrl.control.smoothing.Smoother`."""

from ippo_ctrl.control.controller import Controller, ControllerConfig, Diagnostics, JointCommand, RobotState

__all__ = ["Controller", "ControllerConfig", "Diagnostics", "JointCommand", "RobotState"]
