"""The envs' batched step (UR5eReachEnv.step_batch, used by the vector env's groups): value for value what the
envs' own steps give, in every setting that changes a step; and its parts (reach_rewards, assemble_rows)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError
from ippo_ctrl.policy.features import assemble, assemble_rows
from ippo_ctrl.training.envs import UR5eReachEnv
from ippo_ctrl.training.envs.vector import _batch_stepper
from ippo_ctrl.training.reward import RewardConfig, reach_reward, reach_rewards

N = 5
LOW = np.array([1.57, -0.3, 0.6, -1.57, -1.57, 0.0])  # the wrist 12 mm above the table

SETTINGS = {
    "kinematic reach": ({"mode": "kinematic"}, 130),
    "kinematic obstacles": ({"mode": "kinematic", "n_obstacles": 3}, 130),
    "absolute actions": ({"mode": "kinematic", "n_obstacles": 3, "action_mode": "absolute", "episode_steps": 30}, 60),
    "geometry state": (
        {"mode": "kinematic", "n_obstacles": 3, "obstacle_features": "geometry", "episode_steps": 30},
        60,
    ),
    "authors reward, clearance term, replay, no collision end": (
        {
            "mode": "kinematic",
            "n_obstacles": 3,
            "reward": {"d_max": 0.08, "contact_penalty": 1.0, "w_clearance": 0.5},
            "replay_collisions": 0.5,
            "terminate_on_collision": False,
            "success_threshold_m": 0.05,
        },
        130,
    ),
    "shield and clearance term without obstacles": (
        {"mode": "kinematic", "shield": True, "reward": {"w_clearance": 1.0}, "episode_steps": 30},
        60,
    ),
    "gradient state": (
        {"mode": "kinematic", "n_obstacles": 3, "obstacle_features": "gradient", "episode_steps": 30},
        60,
    ),
    "projection": (
        {"mode": "kinematic", "n_obstacles": 3, "projection_m": 0.03, "projection_penalty": 10.0, "episode_steps": 40},
        60,
    ),
    "physics reach": ({"mode": "physics", "episode_steps": 12}, 25),
    "physics obstacles": ({"mode": "physics", "n_obstacles": 3, "episode_steps": 12}, 25),
}


@pytest.mark.parametrize("name", list(SETTINGS))
def test_step_batch_equals_the_envs_own_steps(name: str) -> None:
    kwargs, steps = SETTINGS[name]
    options = {"q": LOW} if kwargs.get("shield") else None  # near the table: the shield has work
    batched = [UR5eReachEnv(**kwargs) for _ in range(N)]
    single = [UR5eReachEnv(**kwargs) for _ in range(N)]
    scale = 3.5 if kwargs.get("action_mode") == "absolute" else 1.3  # some actions beyond the bounds
    rng = np.random.default_rng(5)
    for i in range(N):
        a, b = batched[i].reset(seed=i, options=options), single[i].reset(seed=i, options=options)
        np.testing.assert_array_equal(a[0], b[0])
    seen = {"collision": 0, "ends": 0, "shielded": 0}
    for step in range(steps):
        actions = rng.uniform(-scale, scale, size=(N, 6)).astype(np.float32)
        out = UR5eReachEnv.step_batch(batched, actions)
        assert out.obs.dtype == np.float32 and out.obs.shape == (N, batched[0].observation_space.shape[0])
        for i, env in enumerate(single):
            obs, reward, terminated, truncated, info = env.step(actions[i])
            np.testing.assert_array_equal(out.obs[i], obs)
            assert out.reward[i] == reward, (step, i)
            assert (out.terminated[i], out.truncated[i]) == (terminated, truncated)
            assert {key: values[i].item() for key, values in out.infos.items()} == info
            np.testing.assert_array_equal(batched[i].q, env.q)
            seen["collision"] += info["collision"]
            seen["shielded"] += info["shielded"]
            if terminated or truncated:
                seen["ends"] += 1
                seed = 100 * step + i
                a, b = batched[i].reset(seed=seed, options=options), single[i].reset(seed=seed, options=options)
                np.testing.assert_array_equal(a[0], b[0])
                assert a[1] == b[1]
            assert len(batched[i]._replay) == len(env._replay)
    assert seen["ends"] > 0  # episodes ended (truncation at 100 steps, success or collision) and restarted
    if kwargs.get("n_obstacles") and not kwargs.get("terminate_on_collision", True):
        assert seen["collision"] > 5  # the collision branches ran (penalty, replay store)
    if kwargs.get("shield") or kwargs.get("projection_m"):
        assert seen["shielded"] > 0


def test_step_batch_checks_its_input() -> None:
    envs = [UR5eReachEnv(mode="kinematic") for _ in range(3)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    with pytest.raises(InvalidInputError, match=r"actions must have shape \(3, 6\)"):
        UR5eReachEnv.step_batch(envs, np.zeros((2, 6)))
    bad = np.zeros((3, 6))
    bad[1, 2] = math.nan
    with pytest.raises(InvalidInputError, match=r"action must be finite \(env 1\)"):
        UR5eReachEnv.step_batch(envs, bad)
    other = UR5eReachEnv(mode="kinematic", episode_steps=50)
    other.reset(seed=0)
    with pytest.raises(ConfigurationError, match="same settings"):
        UR5eReachEnv.step_batch([*envs, other], np.zeros((4, 6)))
    assert UR5eReachEnv(mode="kinematic").config is envs[0].config  # equal settings: one object


def test_the_vector_group_batches_only_behind_pass_through_wrappers() -> None:
    import gymnasium as gym

    plain = [gym.make("ippo_ctrl/UR5eReach-v0", mode="kinematic") for _ in range(2)]
    limited = [gym.make("ippo_ctrl/UR5eReach-v0", mode="kinematic", max_episode_steps=10) for _ in range(2)]
    assert _batch_stepper(plain) is not None
    assert _batch_stepper(limited) is None  # TimeLimit changes a step: stepped one by one
    assert _batch_stepper([gym.make("CartPole-v1")]) is None  # no step_batch


def test_reach_rewards_equal_the_scalar_reward() -> None:
    rng = np.random.default_rng(3)
    n = 400
    error = np.abs(rng.normal(0.0, 0.2, n))
    error[:5] = [0.0, 1e-9, 1e-4, 0.55, 2.0]
    d_obs = rng.uniform(-0.05, 0.2, (n, 3))
    contact = rng.random(n) < 0.3
    clearance = rng.uniform(-0.01, 0.1, n)
    clearance[:3] = math.inf
    for config in (RewardConfig(), RewardConfig.authors(), RewardConfig(w_clearance=0.7, contact_penalty=2.0)):
        batch = reach_rewards(error, d_obs, contact, config, clearance)
        for i in range(n):
            assert batch[i] == reach_reward(error[i], d_obs[i].tolist(), bool(contact[i]), config, clearance[i])
        free = reach_rewards(error, np.empty((n, 0)), contact, config)
        assert all(free[i] == reach_reward(error[i], (), bool(contact[i]), config) for i in range(n))


def test_assemble_rows_equals_assemble() -> None:
    rng = np.random.default_rng(4)
    q, ee, target, d_obs = rng.normal(size=(7, 6)), rng.normal(size=(7, 3)), rng.normal(size=(7, 3)), rng.random((7, 3))
    rows, error = assemble_rows(q, ee, target, d_obs)
    for i in range(7):
        np.testing.assert_array_equal(rows[i], assemble(q[i], ee[i], target[i], d_obs[i]))
        assert error[i] == rows[i][12]
    free, _ = assemble_rows(q, ee, target)
    assert all(np.array_equal(free[i], assemble(q[i], ee[i], target[i])) for i in range(7))


def test_the_vector_env_steps_its_groups_batched_with_the_envs_own_values() -> None:
    import gymnasium as gym

    from ippo_ctrl.training.envs.vector import make_vector_env

    env_id, kwargs = "ippo_ctrl/UR5eReachObstacles-v0", {"mode": "kinematic", "episode_steps": 4}
    venv = make_vector_env(env_id, num_envs=3, num_processes=1, **kwargs)
    singles = [gym.make(env_id, **kwargs) for _ in range(3)]
    try:
        obs, _ = venv.reset(seed=20)
        for i, env in enumerate(singles):
            np.testing.assert_array_equal(obs[i], env.reset(seed=20 + i)[0])
        rng = np.random.default_rng(1)
        for _ in range(10):  # past two episode ends; from the second step on the group steps batched
            actions = rng.uniform(-1, 1, size=(3, 6)).astype(np.float32)
            obs, rewards, terminated, truncated, infos = venv.step(actions)
            for i, env in enumerate(singles):
                o, r, te, tr, info = env.step(actions[i])
                assert (rewards[i], terminated[i], truncated[i]) == (r, te, tr)
                if te or tr:
                    np.testing.assert_array_equal(infos["final_obs"][i], o)
                    assert {k: infos["final_info"][k][i] for k in info} == info
                    o, info = env.reset()
                np.testing.assert_array_equal(obs[i], o)
                assert {k: infos[k][i] for k in info} == info  # the new episode's first info after a reset
        assert callable(venv._local._batch)
    finally:
        venv.close()
