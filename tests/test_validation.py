"""Bad input raises IppoCtrlError saying what was expected and what came."""

from __future__ import annotations

import re

import numpy as np
import pytest

from ippo_ctrl import HalfSpace, InvalidInputError, IppoCtrlError, Sphere, UnknownNameError
from ippo_ctrl.policy.features import Features
from ippo_ctrl.robot import CollisionModel, RobotModel
from ippo_ctrl.scene.sampling import START_Q


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.from_name("ur5e")


def test_errors_share_one_root() -> None:
    for cls in (InvalidInputError, UnknownNameError):
        assert issubclass(cls, IppoCtrlError)
    assert issubclass(InvalidInputError, ValueError)  # code that catches ValueError keeps working


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_q_is_refused(robot: RobotModel, bad: float) -> None:
    q = np.array(START_Q, dtype=float)
    q[2] = bad
    for call in (robot.tcp_position, robot.forward, lambda x: robot.frame_jacobian(x, "tool0")):
        with pytest.raises(InvalidInputError, match=r"q must be finite\. Got: \[1\.57, -1\.57, (nan|inf|-inf)"):
            call(q)
    with pytest.raises(InvalidInputError, match="q must be finite"):
        CollisionModel(robot).all_distances(q)
    with pytest.raises(InvalidInputError, match="q must be finite"):
        CollisionModel(robot).obstacle_distances(list(q))  # the slow path (a list) checks it too


@pytest.mark.parametrize("q", [np.zeros(5), np.zeros(7), np.zeros((2, 6)), [0.0] * 5])
def test_wrong_length_q_is_refused(robot: RobotModel, q: object) -> None:
    shape = np.asarray(q).shape
    with pytest.raises(InvalidInputError, match=re.escape(f"q must have shape (6,). Got: {shape}")):
        robot.tcp_position(q)


def test_non_numeric_q_is_refused(robot: RobotModel) -> None:
    with pytest.raises(InvalidInputError, match=re.escape("q must be a sequence of 6 numbers. Got: 'home'")):
        robot.tcp_position("home")


def test_unknown_names_are_refused(robot: RobotModel) -> None:
    with pytest.raises(
        UnknownNameError, match=re.escape("unknown frame 'wrist_4_link'. Expected one of: universe, base_link")
    ):
        robot.frame_pose(np.zeros(6), "wrist_4_link")
    with pytest.raises(UnknownNameError, match=re.escape("unknown robot 'ur7e'. Expected one of: ur10e, ur10e_2f140,")):
        RobotModel.from_name("ur7e")
    with pytest.raises(UnknownNameError, match="unknown frame 'flange'"):
        robot.point_jacobian(np.zeros(6), "flange", np.zeros(3))


def test_features_check_target_and_q(robot: RobotModel) -> None:
    features = Features(robot, CollisionModel(robot, [Sphere([0.3, -0.3, 0.3])]))
    with pytest.raises(InvalidInputError, match=r"target must have shape \(3,\)\. Got: \(2,\)"):
        features(np.asarray(START_Q), [0.5, 0.5])
    with pytest.raises(InvalidInputError, match="target must be finite"):
        features(np.asarray(START_Q), [0.5, np.nan, 0.5])
    with pytest.raises(InvalidInputError, match="q must be finite"):
        features([np.nan] * 6, [0.5, -0.5, 0.5])
    other = RobotModel.from_name("ur5e")
    with pytest.raises(InvalidInputError, match="same RobotModel instance"):
        Features(other, CollisionModel(robot))


def test_shapes_validate(robot: RobotModel) -> None:
    with pytest.raises(InvalidInputError, match=r"Sphere.center must have shape \(3,\)\. Got: \(2,\)"):
        Sphere([0.0, 0.0])
    with pytest.raises(InvalidInputError, match=re.escape("Sphere.radius must be a positive finite number. Got: -0.1")):
        Sphere([0.0, 0.0, 0.0], -0.1)
    with pytest.raises(InvalidInputError, match=re.escape("Sphere.center must be finite")):
        Sphere([0.0, np.nan, 0.0])
    with pytest.raises(InvalidInputError, match=re.escape("HalfSpace.normal must be non-zero")):
        HalfSpace([0.0, 0.0, 0.0])
    sphere = Sphere([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="read-only"):
        sphere.center[0] = 1.0
    with pytest.raises(InvalidInputError, match=re.escape("obstacles[0] must be an obstacle shape (Sphere, Box")):
        CollisionModel(robot, [(0.1, 0.2, 0.3)])  # type: ignore[list-item]


def test_valid_input_is_not_copied_needlessly(robot: RobotModel) -> None:
    q = np.asarray(START_Q, dtype=float)
    assert robot.check_q(q) is q  # the 500 Hz path does not copy a ready float64 array
    assert robot.check_q(list(START_Q)).dtype == np.float64
