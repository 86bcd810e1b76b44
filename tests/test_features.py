"""The observation: layout, values, the 16/19 sizes, and the optional obstacle geometry (37 values)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from ippo_ctrl import Sphere
from ippo_ctrl.exceptions import UnknownNameError
from ippo_ctrl.policy.features import (
    BASE_NAMES,
    ERROR_INDEX,
    OBSERVATION_NAMES,
    Features,
    observation_names,
    observation_size,
)
from ippo_ctrl.robot import CollisionModel, RobotModel
from ippo_ctrl.scene.sampling import START_Q, Scene, SceneSampler
from tests.dh_oracle import dh_frames


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.from_name("ur5e")


def test_sizes_and_names() -> None:
    assert observation_size(0) == 16 and observation_size(3) == 19
    assert len(BASE_NAMES) == 16 and len(OBSERVATION_NAMES) == 19
    assert OBSERVATION_NAMES[ERROR_INDEX] == "error"
    assert OBSERVATION_NAMES[:6] == ("q1", "q2", "q3", "q4", "q5", "q6")
    assert OBSERVATION_NAMES[-3:] == ("d_obs_1", "d_obs_2", "d_obs_3")


def test_obstacle_free_observation_values(robot: RobotModel) -> None:
    features = Features(robot)
    rng = np.random.default_rng(21)
    for _ in range(50):
        q = rng.uniform(-np.pi, np.pi, size=6)
        target = rng.uniform(-0.8, 0.8, size=3)
        obs = features(q, target)
        ee = dh_frames(q)[-1][:3, 3]  # an independent end-effector position
        assert obs.shape == (16,) and features.size == 16 and features.names == BASE_NAMES
        np.testing.assert_allclose(obs[:6], q, atol=0)
        np.testing.assert_allclose(obs[6:9], ee, atol=1e-9)
        np.testing.assert_allclose(obs[9:12], target, atol=0)
        np.testing.assert_allclose(obs[12], np.linalg.norm(target - ee), atol=1e-9)
        np.testing.assert_allclose(obs[13:16], target - ee, atol=1e-9)


def test_obstacle_observation_appends_d_obs(robot: RobotModel) -> None:
    sampler = SceneSampler(robot, n_obstacles=3)
    rng = np.random.default_rng(22)
    for _ in range(20):
        scene = sampler.sample(rng)
        collision = CollisionModel(robot, scene.obstacles)
        features = Features(robot, collision)
        q = np.asarray(START_Q) + rng.uniform(-0.3, 0.3, size=6)
        obs = features(q, scene.target)
        assert obs.shape == (19,) and features.size == 19 and features.names == OBSERVATION_NAMES
        np.testing.assert_allclose(obs[:16], Features(robot)(q, scene.target), atol=0)
        np.testing.assert_allclose(obs[16:], CollisionModel(robot, scene.obstacles).obstacle_distances(q), atol=1e-12)


def test_observation_follows_obstacle_updates(robot: RobotModel) -> None:
    collision = CollisionModel(robot, [Sphere([0.3, -0.3, 0.3])] * 3)
    features = Features(robot, collision)
    q = np.asarray(START_Q)
    before = features(q, [0.5, -0.5, 0.3])
    collision.set_obstacles([Sphere([0.3, -0.3, 0.3]), Sphere([0.6, -0.3, 0.3]), Sphere([0.1, -0.6, 0.5])])
    after = features(q, [0.5, -0.5, 0.3])
    np.testing.assert_array_equal(before[:16], after[:16])
    assert before[17] != after[17] and before[18] != after[18]


def _extended_observations(
    robot: RobotModel, obstacle_features: str, rng: np.random.Generator, count: int = 20
) -> Iterator[tuple[Scene, CollisionModel, np.ndarray, np.ndarray]]:
    """``count`` seeded scenes and configurations near the start with their 37-value observation, each
    checked for its size and names and for starting with the paper's 19 values: (scene, collision, q, obs)."""
    sampler = SceneSampler(robot, n_obstacles=3)
    for _ in range(count):
        scene = sampler.sample(rng)
        collision = CollisionModel(robot, scene.obstacles)
        features = Features(robot, collision, obstacle_features=obstacle_features)
        q = np.asarray(START_Q) + rng.uniform(-0.3, 0.3, size=6)
        obs = features(q, scene.target)
        assert obs.shape == (37,) and features.size == 37
        assert features.names == observation_names(3, obstacle_features)
        np.testing.assert_allclose(obs[:19], Features(robot, collision)(q, scene.target), atol=0)
        yield scene, collision, q, obs


def test_geometry_features_place_each_obstacle(robot: RobotModel) -> None:
    rng = np.random.default_rng(23)
    assert observation_size(3, "geometry") == 37 and len(observation_names(3, "geometry")) == 37
    assert observation_names(3, "geometry")[19:25] == tuple(f"obs_1_{s}" for s in ("wx", "wy", "wz", "cx", "cy", "cz"))
    for scene, _, q, obs in _extended_observations(robot, "geometry", rng):
        ee = dh_frames(q)[-1][:3, 3]
        for k, sphere in enumerate(scene.obstacles):
            witness, offset = obs[19 + 6 * k : 22 + 6 * k], obs[22 + 6 * k : 25 + 6 * k]
            # The witness vector runs from a point of the links to the centre, one radius beyond the surface.
            assert np.linalg.norm(witness) == pytest.approx(obs[16 + k] + sphere.radius, abs=1e-9)
            np.testing.assert_allclose(offset, sphere.center - ee, atol=1e-9)
        # The witness vector starts on the surface of the capsule nearest to the obstacle, computed here from
        # the capsules' segments (Pinocchio frames, no Coal).
        for k, sphere in enumerate(scene.obstacles):
            start = sphere.center - obs[19 + 6 * k : 22 + 6 * k]
            gaps = [
                (_segment_distance(sphere.center, a, b) - rad, a, b, rad) for a, b, rad in _feature_capsules(robot, q)
            ]
            gap, a, b, rad = min(gaps, key=lambda g: g[0])
            assert gap - sphere.radius == pytest.approx(obs[16 + k], abs=1e-7)
            assert _segment_distance(start, a, b) == pytest.approx(rad, abs=1e-6)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    t = float(np.clip((p - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-18), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * (b - a))))


def _feature_capsules(robot: RobotModel, q: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The five moving links' capsules in the base frame: (end a, end b, radius)."""
    links = {link for group in robot.collision_layout.feature_links.values() for link in group}
    out = []
    for cap in robot.capsules:
        if cap.link in links:
            pose = robot.frame_pose(q, cap.link)
            out.append(
                (pose[:3, :3] @ np.array(cap.a) + pose[:3, 3], pose[:3, :3] @ np.array(cap.b) + pose[:3, 3], cap.radius)
            )
    return out


def test_geometry_features_without_obstacles_and_unknown_names(robot: RobotModel) -> None:
    features = Features(robot, CollisionModel(robot), obstacle_features="geometry")
    q = np.asarray(START_Q)
    np.testing.assert_array_equal(features(q, [0.5, -0.5, 0.3]), Features(robot)(q, [0.5, -0.5, 0.3]))
    with pytest.raises(UnknownNameError, match="obstacle_features"):
        Features(robot, obstacle_features="directions")


def test_gradient_features_are_the_distances_derivatives(robot: RobotModel) -> None:
    names = observation_names(3, "gradient")
    assert observation_size(3, "gradient") == 37 and len(names) == 37
    assert names[19:25] == tuple(f"d_obs_1_dq{j}" for j in range(1, 7))
    h = 1e-6
    for _, collision, q, obs in _extended_observations(robot, "gradient", np.random.default_rng(29)):
        gradient = obs[19:].reshape(3, 6)
        for j in range(6):  # central differences of d_obs (smooth away from a change of nearest link)
            step = np.zeros(6)
            step[j] = h
            fd = (collision.obstacle_distances(q + step) - collision.obstacle_distances(q - step)) / (2 * h)
            np.testing.assert_allclose(gradient[:, j], fd, atol=1e-6)
    empty = Features(robot, CollisionModel(robot), obstacle_features="gradient")
    np.testing.assert_array_equal(empty(START_Q, [0.5, -0.5, 0.3]), Features(robot)(START_Q, [0.5, -0.5, 0.3]))
