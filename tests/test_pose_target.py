"""Pose targets (``Controller.set_target(xyz, orientation=..., tolerance_rad=...)``, ``ippo_ctrl/control/task.py``):
the orientation error against textbook rotation formulas, its Jacobian against finite differences, and reaches
of whole poses, with dead bands and a free axis."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from ippo_ctrl.control import Controller, ControllerConfig, RobotState
from ippo_ctrl.control.task import (
    beyond_tolerance,
    make_target,
    orientation_error,
    pose_errors,
    rotation_of,
    task_term,
    task_velocity,
)
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Sphere
from tests.clearance_oracle import ClearanceOracle

CONFIG = ControllerConfig(mode="model")


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula, written out: the rotation by ``angle`` about the unit ``axis``."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * k @ k


def test_an_orientation_is_a_rotation_matrix_or_a_quaternion_in_ros_order() -> None:
    half = 0.4
    quaternion = [0.0, 0.0, np.sin(half), np.cos(half)]  # (x, y, z, w): 0.8 rad about z
    np.testing.assert_allclose(rotation_of(quaternion), _axis_angle(np.array([0.0, 0.0, 1.0]), 0.8), atol=1e-12)
    rot = _axis_angle(np.array([0.6, 0.0, 0.8]), 1.1)
    np.testing.assert_allclose(rotation_of(rot), rot)
    with pytest.raises(InvalidInputError, match="unit length"):
        rotation_of([0.0, 0.0, 0.0, 2.0])
    with pytest.raises(InvalidInputError, match="orthonormal"):
        rotation_of(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(InvalidInputError, match="3x3 rotation matrix or a quaternion"):
        rotation_of([1.0, 2.0, 3.0])
    with pytest.raises(InvalidInputError, match="tolerance_rad"):
        make_target(np.zeros(3), np.zeros(3), rot, -0.1)


def test_the_orientation_error_is_the_rotation_that_takes_the_tool_to_the_target() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.0, 3.0)
        now = pin.Quaternion(*rng.normal(size=4)).normalized().matrix()
        target = now @ _axis_angle(axis, angle)  # turn by angle about axis, in the tool's own axes
        np.testing.assert_allclose(orientation_error(now, target), angle * axis, atol=1e-9)
    # dead bands per axis, and a free axis
    np.testing.assert_allclose(
        beyond_tolerance(np.array([0.3, -0.05, 0.2]), np.array([0.1, 0.1, np.inf])), [0.2, 0.0, 0.0]
    )


@pytest.mark.parametrize("name", ["ur5e_2f140", "panda"])
def test_the_orientation_rows_are_the_tools_angular_jacobian_against_finite_differences(name: str) -> None:
    """Row block 3: ``d/dq_j`` of the tool's orientation in its own axes (``log3(R(q)^T R(q + h e_j)) / h``,
    central differences) equals ``R^T J_w``; and the task's joint velocity shrinks the weighted pose error."""
    robot = RobotModel.from_name(name)
    rng = np.random.default_rng(11)
    h = 1e-6
    length = CONFIG.orientation_length_m
    for _ in range(10):
        q = rng.uniform(robot.limits.lower, robot.limits.upper)
        pose = robot.tcp_pose(q)
        goal = make_target(
            pose[:3, 3] + rng.normal(size=3) * 0.05,
            np.zeros(3),
            pose[:3, :3] @ _axis_angle(np.array([1.0, 0.0, 0.0]), 0.3),
            None,
        )
        task = task_term(robot, q, goal, CONFIG)
        assert task.jacobian.shape == (6, robot.nq)
        rot = robot.tcp_pose(q)[:3, :3]
        fd = np.empty((3, robot.nq))
        for j in range(robot.nq):
            dq = np.zeros(robot.nq)
            dq[j] = h
            fd[:, j] = (
                pin.log3(rot.T @ robot.tcp_pose(q + dq)[:3, :3]) - pin.log3(rot.T @ robot.tcp_pose(q - dq)[:3, :3])
            ) / (2 * h)
        np.testing.assert_allclose(task.jacobian[3:] / length, fd, atol=1e-6)
        x = task_velocity(task, CONFIG.task_damping)
        before = np.hypot(*np.multiply(pose_errors(robot, q, goal), (1.0, length)))
        after = np.hypot(*np.multiply(pose_errors(robot, q + 1e-3 * x, goal), (1.0, length)))
        assert after < before  # the error the task weighs (an angle counts as `length` times it) shrinks


def test_a_free_axis_leaves_its_row_out_and_a_dead_band_asks_nothing() -> None:
    robot = RobotModel.from_name("ur5e_2f140")
    q = np.array(START_Q)
    pose = robot.tcp_pose(q)
    free = make_target(
        pose[:3, 3], np.zeros(3), pose[:3, :3] @ _axis_angle(np.array([0.0, 0.0, 1.0]), 1.0), [0, 0, np.inf]
    )
    task = task_term(robot, q, free, CONFIG)
    assert task.jacobian.shape == (5, robot.nq)
    np.testing.assert_allclose(task.velocity, 0.0, atol=1e-12)  # the only error is about the free axis
    band = make_target(pose[:3, 3], np.zeros(3), pose[:3, :3] @ _axis_angle(np.array([1.0, 0.0, 0.0]), 0.05), 0.1)
    np.testing.assert_allclose(task_term(robot, q, band, CONFIG).velocity, 0.0, atol=1e-12)
    assert pose_errors(robot, q, band)[1] == 0.0


def _reach(controller: Controller, q: np.ndarray, cycles: int, oracle: ClearanceOracle, spheres: list) -> np.ndarray:
    qd = np.zeros(controller.robot.nq)
    for k in range(cycles):
        cmd = controller.step(RobotState(q, qd, k * 0.002))
        q, qd = cmd.q, cmd.qd
        assert cmd.status in ("ok", "limited"), cmd.diagnostics.reason
        if spheres and k % 10 == 0:
            assert oracle.clearances(q, spheres).obstacle >= controller.config.safety.obstacle_clearance_m - 1e-6
    return q


def test_the_model_mode_reaches_whole_poses_beside_an_obstacle() -> None:
    """Seeded poses of the arm itself (so each is reachable), from the start pose, with a sphere beside the
    straight path: within 1 mm and 1 degree in 10 s, the clearance kept (checked by the oracle)."""
    robot = RobotModel.from_name("ur5e_2f140")
    oracle = ClearanceOracle("ur5e_2f140")
    rng = np.random.default_rng(23)
    q0 = np.array(START_Q)
    reached = beside = 0
    for _ in range(6):
        for _draw in range(1000):
            goal_q = q0 + rng.uniform(-0.8, 0.8, robot.nq)
            c = oracle.clearances(goal_q)
            if c.table > 0.05 and c.self > 0.03:
                break
        else:
            raise AssertionError("no goal configuration clear of the table and the arm in 1000 draws")
        pose = robot.tcp_pose(goal_q)
        start = robot.tcp_position(q0)
        mid, path = (start + pose[:3, 3]) / 2, pose[:3, 3] - start
        side = np.cross(path, [0.0, 0.0, 1.0])
        side /= max(float(np.linalg.norm(side)), 1e-9)
        spheres = []
        for offset in (0.1, -0.1, 0.15, -0.15, 0.2, -0.2):  # beside the straight path, clear of both ends
            sphere = Sphere(mid + offset * side, 0.04)
            if min(oracle.clearances(q, [sphere]).obstacle for q in (q0, goal_q)) > 0.05 and sphere.center[2] > 0.1:
                spheres = [sphere]
                break
        controller = Controller(None, robot, CONFIG)
        controller.set_obstacles(spheres)
        controller.set_target(pose[:3, 3], orientation=pose[:3, :3])
        q = _reach(controller, q0.copy(), 5000, oracle, spheres)
        position, angle = pose_errors(robot, q, controller.target_pose)
        reached += position < 1e-3 and np.degrees(angle) < 1.0
        beside += bool(spheres)
    assert reached >= 5, f"only {reached} of 6 poses reached within 1 mm and 1 degree"
    assert beside >= 3, f"only {beside} of 6 reaches had the sphere beside them"


def test_a_free_tool_axis_is_reached_up_to_its_turn() -> None:
    robot = RobotModel.from_name("ur5e_2f140")
    oracle = ClearanceOracle("ur5e_2f140")
    q0 = np.array(START_Q)
    goal_q = q0 + np.array([0.3, -0.2, 0.3, 0.4, -0.3, 0.0])
    pose = robot.tcp_pose(goal_q)
    turned = pose[:3, :3] @ _axis_angle(np.array([0.0, 0.0, 1.0]), 2.0)  # the same tool axis, turned about it
    controller = Controller(None, robot, CONFIG)
    controller.set_target(pose[:3, 3], orientation=turned, tolerance_rad=[0.0, 0.0, np.inf])
    q = _reach(controller, q0.copy(), 4000, oracle, [])
    final = robot.tcp_pose(q)
    assert np.linalg.norm(final[:3, 3] - pose[:3, 3]) < 1e-3
    assert np.degrees(np.arccos(np.clip(final[:3, 2] @ pose[:3, 2], -1, 1))) < 1.0  # the tool points the same way
