"""The Controller in closed loop with PyBullet (ippo_ctrl.sim.closed_loop): same scenes as the env, reaches without
contact, tracks the command, survives a moving obstacle, and reports what its trace shows.

The reaches run the five validation scenes of ``tests.hil_helpers.LOOP_SEEDS``; the other checks
training-range scenes. Never the evaluation seeds the benchmark scores.
"""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest

import ippo_ctrl  # noqa: F401  (registers the env ids)
from ippo_ctrl.control import Controller, ControllerConfig
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.motion import ObstacleMotion, approaching_obstacle
from ippo_ctrl.scene.shapes import Sphere
from ippo_ctrl.sim.closed_loop import ClosedLoop, ClosedLoopConfig, first_success, scene_for_seed
from ippo_ctrl.training.rl.evaluate import VALIDATION_SEED_BASE
from tests.hil_helpers import LOOP_SEEDS, clearance_margins

POLICY = "ur5e_reach_obstacles"
#: PyBullet's closest points read up to 1 mm below Coal's exact capsule distances (its collision margin).
SIM_MARGIN_M = 1.0e-3


@pytest.fixture(scope="module")
def hybrid_loop():
    controller = Controller.from_pretrained(POLICY, config=ControllerConfig(mode="hybrid"))
    with ClosedLoop(controller, ClosedLoopConfig(duration_s=4.0)) as loop:
        yield loop


def test_scene_for_seed_is_the_env_scene() -> None:
    robot = RobotModel.from_name("ur5e_2f140")
    env = gym.make("ippo_ctrl/UR5eReachObstacles-v0", robot="ur5e_2f140", mode="kinematic")
    try:
        for seed in (3, 1000, VALIDATION_SEED_BASE + 7):
            env.reset(seed=seed)
            scene = scene_for_seed(seed, robot)
            np.testing.assert_array_equal(scene.target, env.unwrapped.target)
            for mine, theirs in zip(scene.obstacles, env.unwrapped.obstacles, strict=True):
                np.testing.assert_array_equal(mine.center, theirs.center)
                assert mine.radius == theirs.radius
    finally:
        env.close()


@pytest.mark.parametrize("seed", LOOP_SEEDS)
def test_hybrid_reaches_2_mm_without_contact(hybrid_loop: ClosedLoop, seed: int) -> None:
    """The validation scenes (tests/hil_helpers.py): along obstacles and the table at their clearances, and free."""
    scene = scene_for_seed(seed, hybrid_loop.robot)
    result = hybrid_loop.run(scene, seed=seed)
    tolerance = hybrid_loop.controller.config.tracking_tolerance_rad
    assert result.success[2.0] and result.success[50.0]
    assert result.final_error_m < 2e-3
    assert not result.contact and result.contact_cycles == 0
    assert result.tracking_ok and result.max_tracking_gap_rad < tolerance
    assert result.max_tracking_gap_rad < 1e-4  # stiff position control: the joints land on the command
    assert result.stop_reason == "" and set(result.statuses) <= {"ok", "limited"}
    safety = hybrid_loop.controller.config.safety
    margins = clearance_margins(hybrid_loop.robot, result.trace.q_cmd, scene.obstacles, safety)
    assert min(margins.values()) >= -1e-9, margins  # every kind against its own clearance, by the oracle
    assert result.sim_min_obstacle_clearance_m >= safety.obstacle_clearance_m - SIM_MARGIN_M - 1e-6
    if LOOP_SEEDS[seed]:
        assert result.statuses.get("limited", 0) > 100  # the filter did work here
        assert min(margins.values()) < 5e-3  # within 5 mm of a clearance


def test_moving_obstacle_stays_contact_free(hybrid_loop: ClosedLoop) -> None:
    """A sphere comes at the target at 0.3 m/s and stops 7 cm from it, where the tool must be: the arm yields."""
    robot = hybrid_loop.robot
    scene, motion = approaching_obstacle(scene_for_seed(1000, robot), robot, speed_m_s=0.3, stop_distance_m=0.07)
    result = hybrid_loop.run(scene, motion, seed=1000)
    trace = result.trace
    moved = trace.obstacle_centers[-1, motion.index] - scene.obstacles[motion.index].center
    np.testing.assert_allclose(moved, motion.velocity * motion.stop_s, atol=1e-9)
    assert np.linalg.norm(moved) == pytest.approx(0.45 - 0.07)
    np.testing.assert_array_equal(
        trace.obstacle_centers[:, 0], np.repeat([scene.obstacles[0].center], len(trace.t_s), 0)
    )
    assert result.moving and not result.contact
    assert result.sim_min_obstacle_clearance_m >= 0.02 - SIM_MARGIN_M - 1e-6
    assert result.min_clearance_m >= 0.01 - 1e-6
    assert result.statuses.get("limited", 0) > 0
    assert result.success[50.0]  # held off the target by the obstacle, but near it
    assert result.tracking_ok


def test_policy_mode_reports_what_its_trace_shows() -> None:
    controller = Controller.from_pretrained(POLICY, config=ControllerConfig(mode="policy"))
    thresholds = (2.0, 10.0, 50.0)
    with ClosedLoop(controller, ClosedLoopConfig(duration_s=2.5, thresholds_mm=thresholds)) as loop:
        scene = scene_for_seed(1011, loop.robot)
        result = loop.run(scene, seed=1011)
    trace = result.trace
    n = loop.cycles
    assert n == 1250 and trace.t_s.shape == (n,) and trace.q.shape == (n, 6)
    np.testing.assert_allclose(trace.t_s[[0, -1]], [0.002, 2.5])
    for k in (0, n // 2, n - 1):
        tcp = controller.robot.tcp_position(trace.q[k])
        np.testing.assert_allclose(trace.tcp_m[k], tcp, atol=1e-12)
        assert trace.error_m[k] == pytest.approx(float(np.linalg.norm(tcp - scene.target)))
    for tau in thresholds:
        below = np.flatnonzero(trace.error_m < tau / 1000)
        assert result.success[tau] == (below.size > 0 and not trace.contact[: below[0] + 1].any())
        if result.success[tau]:
            assert result.reach_time_s[tau] == pytest.approx(trace.t_s[below[0]])
        else:
            assert result.reach_time_s[tau] is None
    assert result.success[50.0] and not result.success[2.0]  # this scene ends a few mm off (an obstacle)
    assert result.final_error_m == trace.error_m[-1] and result.min_error_m == trace.error_m.min()
    assert sum(result.statuses.values()) == n
    assert result.latency_us["median"] == pytest.approx(float(np.median(trace.latency_s)) * 1e6)
    assert result.latency_us["p99"] <= result.latency_us["max"] == pytest.approx(trace.latency_s.max() * 1e6)
    assert result.max_tracking_gap_rad == trace.tracking_gap_rad.max()
    np.testing.assert_allclose(trace.tracking_gap_rad, np.abs(trace.q - trace.q_cmd).max(axis=1))
    assert result.max_joint_speed_rad_s == np.abs(trace.qd).max() > 0.1
    assert result.contact == bool(trace.contact.any())
    row = json.loads(json.dumps(result.to_dict()))
    assert row["seed"] == 1011 and row["success"] == {"2mm": False, "10mm": result.success[10.0], "50mm": True}
    assert row["final_error_mm"] == pytest.approx(1e3 * result.final_error_m)


def test_first_success_needs_no_contact_before() -> None:
    error = np.array([0.5, 0.1, 0.04, 0.001, 0.03])
    clear = np.zeros(5, dtype=bool)
    assert first_success(error, clear, 0.05) == 2
    assert first_success(error, clear, 0.002) == 3
    assert first_success(error, clear, 1e-4) is None
    touched = clear.copy()
    touched[1] = True
    assert first_success(error, touched, 0.05) is None  # the evaluation rule: a contact before ends it
    late = clear.copy()
    late[4] = True
    assert first_success(error, late, 0.05) == 2


def test_obstacle_motion_moves_then_rests() -> None:
    spheres = (Sphere([0.0, -0.5, 0.3], 0.03), Sphere([0.2, -0.4, 0.2], 0.025))
    motion = ObstacleMotion(1, [0.0, 0.3, 0.0], stop_s=1.0)
    moving = motion.obstacles_at(spheres, 0.5)
    assert moving[0] is spheres[0]
    np.testing.assert_allclose(moving[1].center, [0.2, -0.25, 0.2])
    np.testing.assert_allclose(moving[1].velocity, [0.0, 0.3, 0.0])
    resting = motion.obstacles_at(spheres, 3.0)
    np.testing.assert_allclose(resting[1].center, [0.2, -0.1, 0.2])
    np.testing.assert_array_equal(resting[1].velocity, np.zeros(3))
    assert resting[1].radius == 0.025


def test_configuration_errors() -> None:
    with pytest.raises(ConfigurationError, match=r"ClosedLoopConfig.duration_s must be a finite number > 0. Got: 0"):
        ClosedLoopConfig(duration_s=0)
    with pytest.raises(ConfigurationError, match=r"thresholds_mm must be positive numbers. Got: \(\)"):
        ClosedLoopConfig(thresholds_mm=())
    with pytest.raises(ConfigurationError, match=r"ObstacleMotion.stop_s must be > 0. Got: 0.0"):
        ObstacleMotion(0, [0.1, 0.0, 0.0], stop_s=0.0)
    with pytest.raises(ConfigurationError, match=r"need 0 < stop_distance_m < start_distance_m. Got: 0.5, 0.45"):
        robot = RobotModel.from_name("ur5e_2f140")
        approaching_obstacle(scene_for_seed(0, robot), robot, stop_distance_m=0.5)


def test_motion_must_name_a_scene_obstacle(hybrid_loop: ClosedLoop) -> None:
    scene = scene_for_seed(1002, hybrid_loop.robot)
    with pytest.raises(ConfigurationError, match=r"motion.index must name one of the scene's 3 obstacles. Got: 3"):
        hybrid_loop.run(scene, ObstacleMotion(3, [0.1, 0.0, 0.0]))


def test_episodes_are_deterministic_after_the_warm_up(hybrid_loop: ClosedLoop) -> None:
    """The warm-up and earlier episodes leave nothing behind: the same scene gives the same trace."""
    scene = scene_for_seed(1009, hybrid_loop.robot)
    first = hybrid_loop.run(scene, seed=1009)
    again = hybrid_loop.run(scene, seed=1009)
    assert math.isfinite(hybrid_loop.first_step_s) and hybrid_loop.first_step_s > 0
    np.testing.assert_array_equal(first.trace.q, again.trace.q)
    np.testing.assert_array_equal(first.trace.error_m, again.trace.error_m)
    assert first.statuses == again.statuses and first.success == again.success
