"""ippo-ctrl: safe learned reaching for robot arms.

A learned policy proposes joint targets; a model-based safety layer makes every command safe and smooth; a
hardware layer sends it to the robot. This root imports the deployable core only (no torch, no simulator,
no Gymnasium)::

    from ippo_ctrl import Controller, RobotState, Sphere

    controller = Controller.from_pretrained("ur5e_reach_obstacles")
    controller.set_target([0.5, 0.2, 0.3])            # [m], base frame
    controller.set_obstacles([Sphere([0.4, 0.1, 0.3], 0.05)])
    command = controller.step(RobotState(q, qd, t))   # q, qd: shape (nq,); command.q, .qd, .qdd: (nq,)
"""

from ippo_ctrl import _gymnasium
from ippo_ctrl.control import Controller, ControllerConfig, Diagnostics, JointCommand, RobotState, Shield
from ippo_ctrl.exceptions import (
    ConfigurationError,
    DataFileError,
    InvalidInputError,
    IppoCtrlError,
    UnknownNameError,
)
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety.filter import SafetyConfig
from ippo_ctrl.scene.shapes import Box, Capsule, ConvexMesh, Cylinder, HalfSpace, PointCloud, Sphere

__version__ = "0.2.0"

__all__ = [
    "Box",
    "Capsule",
    "ConfigurationError",
    "Controller",
    "ControllerConfig",
    "ConvexMesh",
    "Cylinder",
    "DataFileError",
    "Diagnostics",
    "HalfSpace",
    "InvalidInputError",
    "IppoCtrlError",
    "JointCommand",
    "PointCloud",
    "Policy",
    "RobotModel",
    "RobotState",
    "SafetyConfig",
    "Shield",
    "Sphere",
    "UnknownNameError",
    "__version__",
]

_gymnasium.install()
