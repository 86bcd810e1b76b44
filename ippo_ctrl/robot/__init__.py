"""The robot: Pinocchio kinematics (:class:`RobotModel`) and Coal distances (:class:`CollisionModel`)."""

from ippo_ctrl.robot.collision import CollisionModel, Distances, PairInfo
from ippo_ctrl.robot.geometry import CapsuleGeometry, CollisionLayout
from ippo_ctrl.robot.model import JOINT_NAMES, ROBOTS, URDF_ROBOTS, JointLimits, RobotModel, ShippedRobot

__all__ = [
    "JOINT_NAMES",
    "ROBOTS",
    "URDF_ROBOTS",
    "CapsuleGeometry",
    "CollisionLayout",
    "CollisionModel",
    "Distances",
    "JointLimits",
    "PairInfo",
    "RobotModel",
    "ShippedRobot",
]
