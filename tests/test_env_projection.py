"""The envs' step projection (a training device): the nearest joint increment that keeps the robot clear."""

from __future__ import annotations

import numpy as np
import pytest

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.policy.clearance import StepProjection
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Sphere
from ippo_ctrl.training.envs import UR5eReachObstacles

CLEARANCE = 0.03
STEP = 0.1


def _middle_of_the_forearm(env: UR5eReachObstacles, q: np.ndarray) -> np.ndarray:
    return 0.5 * (env.robot.frame_pose(q, "forearm_link")[:3, 3] + env.robot.frame_pose(q, "wrist_1_link")[:3, 3])


def _scene_with_an_obstacle_in_the_way(env: UR5eReachObstacles) -> tuple[np.ndarray, np.ndarray]:
    """An obstacle 4 cm from the forearm, where turning the shoulder pan by +0.1 rad sweeps it: (q, dq)."""
    q = np.array(START_Q)
    dq = np.array([STEP, 0.0, 0.0, 0.0, 0.0, 0.0])
    middle = _middle_of_the_forearm(env, q)
    motion = _middle_of_the_forearm(env, q + dq) - middle
    direction = motion / np.linalg.norm(motion)
    far = [Sphere(np.array([5.0, 5.0 + i, 5.0]), 0.025) for i in range(2)]
    target = [0.5, -0.5, 0.4]
    for s in np.arange(0.02, 0.4, 0.002):  # the first centre along the motion that leaves a 4 cm gap
        obstacles = [Sphere(middle + s * direction, 0.025), *far]
        env.reset(seed=0, options={"q": q, "target": target, "obstacles": obstacles})
        if env._collision.obstacle_distances(q)[0] >= 0.04:
            return q, dq
    raise AssertionError("no placement found")


def test_a_step_that_keeps_clear_is_unchanged() -> None:
    env = UR5eReachObstacles(mode="kinematic", projection_m=CLEARANCE)
    env.reset(seed=0, options={"obstacles": [Sphere(np.array([3.0, 3.0 + i, 3.0]), 0.025) for i in range(3)]})
    assert env._projection is not None and env.clearance_layer is None
    pairs = env._projection.pairs
    assert isinstance(pairs, StepProjection)
    dq = np.array([0.05, -0.02, 0.03, 0.0, 0.01, -0.04])
    q = env.q
    assert pairs(q, dq, -STEP * np.ones(6), STEP * np.ones(6)) is dq
    q_target = q + dq  # the env's whole projection leaves the step alone too, and charges nothing
    assert env._projection(q, q_target, env._obs64) == (q_target, False, 0.0)


def test_the_projection_is_the_nearest_increment_that_keeps_the_clearance() -> None:
    env = UR5eReachObstacles(mode="kinematic", projection_m=CLEARANCE)
    q, dq = _scene_with_an_obstacle_in_the_way(env)
    assert env._projection is not None
    projection = env._projection.pairs
    assert isinstance(projection, StepProjection)
    lb, ub = -STEP * np.ones(6), STEP * np.ones(6)
    assert env._collision.min_distance(q + dq) < CLEARANCE  # the request comes too close
    x = projection(q, dq, lb, ub)
    assert not np.allclose(x, dq)
    assert np.all(x >= lb - 1e-9) and np.all(x <= ub + 1e-9)
    # First order, every pair keeps the clearance; the true distance after the step is close to it.
    _, near = env._collision.near_set(q, projection.influence_m, jacobians=True)
    assert env._collision.min_distance(q + x) > CLEARANCE - 5e-3
    # Nearest: no increment of many random ones that keeps the clearance (checked exactly) is closer to dq.
    rng = np.random.default_rng(0)
    best = np.linalg.norm(x - dq)
    for _ in range(300):
        y = np.clip(dq + rng.normal(0.0, 0.05, 6), lb, ub)
        if np.linalg.norm(y - dq) < best - 1e-3:
            assert env._collision.min_distance(q + y) < CLEARANCE + 1e-3
    assert near.size > 0


def test_the_rows_are_the_first_order_distances() -> None:
    """``rows(q)``: one row per pair in reach, ``h`` its distance less the clearance, ``g`` its closing rate."""
    env = UR5eReachObstacles(mode="kinematic", projection_m=CLEARANCE)
    q, dq = _scene_with_an_obstacle_in_the_way(env)
    assert env._projection is not None
    projection = env._projection.pairs
    assert isinstance(projection, StepProjection)
    g, h = projection.rows(q)
    _, near = env._collision.near_set(q, projection.influence_m, jacobians=True)
    assert g.shape == (near.size, 6) and np.allclose(h, near.distance - CLEARANCE)
    tightest = int(np.argmin(h))
    assert h[tightest] == pytest.approx(env._collision.min_distance(q) - CLEARANCE)
    for scale in (1e-3, 1e-2):  # the nearest pair's distance after a small step, to first order
        dx = scale * dq / STEP
        predicted = h[tightest] + CLEARANCE - g[tightest] @ dx
        assert env._collision.obstacle_distances(q + dx)[0] == pytest.approx(predicted, abs=0.02 * scale)
    assert projection.project(dq, g, h, -STEP * np.ones(6), STEP * np.ones(6)) == pytest.approx(
        projection(q, dq, -STEP * np.ones(6), STEP * np.ones(6))
    )


def test_the_env_slides_along_the_obstacle_and_pays_for_the_change() -> None:
    kwargs = {"mode": "kinematic", "projection_m": CLEARANCE, "projection_penalty": 10.0}
    env = UR5eReachObstacles(**kwargs)
    plain = UR5eReachObstacles(mode="kinematic")
    q, dq = _scene_with_an_obstacle_in_the_way(env)
    _scene_with_an_obstacle_in_the_way(plain)
    action = dq / STEP
    _, reward, _, _, info = env.step(action)
    assert info["shielded"] and not info["collision"]
    change = np.linalg.norm(env.q - (q + dq))
    assert change > 1e-3
    # The same step taken without the projection from where the projection went: the reward differs by the penalty.
    plain.reset(options={"q": q, "target": env.target, "obstacles": env.obstacles})
    _, plain_reward, _, _, _ = plain.step((env.q - q) / STEP)
    assert reward == pytest.approx(plain_reward - 10.0 * change / STEP, rel=1e-9, abs=1e-9)


def test_random_actions_never_collide_with_the_projection() -> None:
    env = UR5eReachObstacles(mode="kinematic", projection_m=CLEARANCE)
    plain = UR5eReachObstacles(mode="kinematic")
    collisions = {"projected": 0, "plain": 0}
    smallest = np.inf
    for episode in range(12):
        for name, e in (("projected", env), ("plain", plain)):
            e.reset(seed=episode)
            actions = np.random.default_rng(episode).uniform(-1.0, 1.0, (100, 6))
            for a in actions:
                _, _, terminated, truncated, info = e.step(a)
                collisions[name] += info["collision"]
                if name == "projected":
                    smallest = min(smallest, info["min_clearance"])
                if terminated or truncated:
                    break
    assert collisions["plain"] > 0  # the scenes do hold collisions for random motion
    assert collisions["projected"] == 0
    assert smallest > 0.0


def test_projection_settings_are_checked() -> None:
    with pytest.raises(ConfigurationError, match="projection_m"):
        UR5eReachObstacles(mode="kinematic", projection_m=-0.01)
    with pytest.raises(ConfigurationError, match="projection_penalty"):
        UR5eReachObstacles(mode="kinematic", projection_penalty=float("nan"))
