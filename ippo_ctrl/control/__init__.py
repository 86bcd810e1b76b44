"""The control cycle: :class:`Controller` (policy, smoothing, hybrid task term, safety filter, final guard), its
:class:`ControllerConfig`, what goes in and out of a cycle (:class:`RobotState`, :class:`JointCommand`,
:class:`Diagnostics`), the Ruckig :class:`~ippo_ctrl.control.smoothing.Smoother`, and :class:`Shield`, the same
safety layer around a caller's own joint commands."""

from ippo_ctrl.control.config import ControllerConfig
from ippo_ctrl.control.controller import Controller
from ippo_ctrl.control.shield import Shield, ShieldResult
from ippo_ctrl.control.types import Diagnostics, JointCommand, RobotState

__all__ = ["Controller", "ControllerConfig", "Diagnostics", "JointCommand", "RobotState", "Shield", "ShieldResult"]
