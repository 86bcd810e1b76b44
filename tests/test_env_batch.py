"""The envs' one step (UR5eReachEnv.step_batch; ``step`` is a batch of one): hand-computed values, rows that do
not depend on the other envs of the batch, its input checks, and the vector env's groups that call it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError
from ippo_ctrl.policy.features import assemble, assemble_rows
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.training.envs import UR5eReachEnv, UR5eReachObstacles
from ippo_ctrl.training.envs.group import batch_stepper

N = 5
INFO_TYPES = {"error": float, "is_success": bool, "collision": bool, "min_clearance": float, "shielded": bool}

SETTINGS = {
    "kinematic reach": ({"mode": "kinematic"}, 130),
    "kinematic obstacles": ({"mode": "kinematic", "n_obstacles": 3}, 130),
    "absolute actions": ({"mode": "kinematic", "n_obstacles": 3, "action_mode": "absolute", "episode_steps": 30}, 60),
    "geometry state": (
        {"mode": "kinematic", "n_obstacles": 3, "obstacle_features": "geometry", "episode_steps": 30},
        60,
    ),
    "authors reward, clearance term, no collision end": (
        {
            "mode": "kinematic",
            "n_obstacles": 3,
            "reward": {"d_max": 0.08, "contact_penalty": 1.0, "w_clearance": 0.5},
            "terminate_on_collision": False,
            "success_threshold_m": 0.05,
        },
        130,
    ),
    "clearance term and focus targets without obstacles": (
        {"mode": "kinematic", "reward": {"w_clearance": 1.0}, "focus_targets": 0.5, "episode_steps": 30},
        60,
    ),
    "gradient state": (
        {"mode": "kinematic", "n_obstacles": 3, "obstacle_features": "gradient", "episode_steps": 30},
        60,
    ),
    "pair projection": (
        {"mode": "kinematic", "n_obstacles": 3, "projection_m": 0.03, "projection_penalty": 10.0, "episode_steps": 40},
        60,
    ),
    "clearance layer": (
        {
            "mode": "kinematic",
            "n_obstacles": 3,
            "obstacle_features": "gradient",
            "projection_m": 0.03,
            "projection_penalty": 10.0,
            "projection_rows": "observation",
            "episode_steps": 40,
        },
        60,
    ),
    "physics reach": ({"mode": "physics", "episode_steps": 12}, 25),
    "physics obstacles": ({"mode": "physics", "n_obstacles": 3, "episode_steps": 12}, 25),
}


@pytest.mark.parametrize("name", list(SETTINGS))
def test_a_batchs_rows_are_each_envs_own_step(name: str) -> None:
    """Stepping envs together changes nothing: row i of a batch is what env i gives stepped alone."""
    kwargs, steps = SETTINGS[name]
    batched = [UR5eReachEnv(**kwargs) for _ in range(N)]
    single = [UR5eReachEnv(**kwargs) for _ in range(N)]
    scale = 3.5 if kwargs.get("action_mode") == "absolute" else 1.3  # some actions beyond the bounds
    rng = np.random.default_rng(5)
    for i in range(N):
        a, b = batched[i].reset(seed=i), single[i].reset(seed=i)
        np.testing.assert_array_equal(a[0], b[0])
    seen = {"collision": 0, "ends": 0, "shielded": 0}
    for step in range(steps):
        actions = rng.uniform(-scale, scale, size=(N, 6)).astype(np.float32)
        out = UR5eReachEnv.step_batch(batched, actions)
        assert out.obs.dtype == np.float32 and out.obs.shape == (N, batched[0].observation_space.shape[0])
        for i, env in enumerate(single):
            obs, reward, terminated, truncated, info = env.step(actions[i])
            assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
            assert {key: type(value) for key, value in info.items()} == INFO_TYPES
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
                a, b = batched[i].reset(seed=seed), single[i].reset(seed=seed)
                np.testing.assert_array_equal(a[0], b[0])
                assert a[1] == b[1]
    assert seen["ends"] > 0  # episodes ended (truncation, success or collision) and restarted
    if kwargs.get("n_obstacles") and not kwargs.get("terminate_on_collision", True):
        assert seen["collision"] > 5  # the collision branches ran (the contact penalty)
    if kwargs.get("projection_m"):
        assert seen["shielded"] > 0


def _paper_reward(error: float, d_obs: list[float], w1: float = 1e-3, w2: float = 0.1, d_max: float = 0.05) -> float:
    """The paper's reward, Sec. III-C, in plain Python: -(w1 e^2 + ln(e^2 + 1e-4) + w2 sum_i max(0, 1 - d_i/d_max))."""
    psi = sum(max(0.0, 1.0 - d / d_max) for d in d_obs)
    return -(w1 * error**2 + math.log(error**2 + 1e-4) + w2 * psi)


def test_a_kinematic_delta_step_hand_computed() -> None:
    """Joint target q + 0.1 clip(a, -1, 1) (within the limits), the observation at it, the paper's reward."""
    envs = [UR5eReachObstacles(mode="kinematic") for _ in range(3)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    q = np.array([env.q for env in envs])
    actions = np.array([[0.5, -0.5, 0.25, 0.0, 1.0, -1.0], [2.0, -3.0, 0.0, 0.0, 0.0, 0.0], np.zeros(6)])
    out = UR5eReachEnv.step_batch(envs, actions)
    expected_q = q + 0.1 * np.clip(actions, -1.0, 1.0)
    for i, env in enumerate(envs):
        np.testing.assert_allclose(env.q, expected_q[i], rtol=0, atol=1e-15)
        obs = env.features(expected_q[i], env.target)
        np.testing.assert_allclose(out.obs[i], obs.astype(np.float32), rtol=0, atol=0)
        error = float(np.linalg.norm(env.target - env.robot.tcp_position(expected_q[i])))
        assert out.infos["error"][i] == pytest.approx(error, abs=1e-12)
        assert out.reward[i] == pytest.approx(_paper_reward(error, obs[16:19].tolist()), rel=1e-12, abs=1e-12)
        clearance = env._collision.min_distance(expected_q[i])
        assert out.infos["min_clearance"][i] == clearance
        assert out.infos["collision"][i] == (clearance <= 0.0)
        assert out.terminated[i] == (error < 1e-3 or clearance <= 0.0) and not out.truncated[i]
        assert not out.infos["shielded"][i]


def test_an_absolute_step_moves_at_the_speed_limit_toward_the_target() -> None:
    """Absolute actions: each joint moves min(|a - q|, v_max dt) toward a (a clipped to +-3.14)."""
    env = UR5eReachEnv(mode="kinematic", action_mode="absolute")
    q0 = np.array(START_Q)
    env.reset(seed=0, options={"q": q0})
    goal = q0 + np.array([0.01, -1.0, 0.3, -0.02, 5.0, 0.0])
    env.step(goal)
    step = env.robot.limits.velocity * env.config.dt_s
    expected = q0 + np.clip(np.clip(goal, -3.14, 3.14) - q0, -step, step)
    np.testing.assert_allclose(env.q, expected, rtol=0, atol=1e-15)


def test_the_step_is_the_action_specs_mapping() -> None:
    """The env's joint targets are ActionSpec.joint_target's, the Controller's mapping, bit for bit."""
    for action_mode, scale in (("delta", 1.5), ("absolute", 4.0)):
        env = UR5eReachEnv(mode="kinematic", action_mode=action_mode, terminate_on_collision=False)
        env.reset(seed=3)
        rng = np.random.default_rng(3)
        limits = env.robot.limits
        for _ in range(40):
            q, action = env.q, rng.uniform(-scale, scale, 6)
            env.step(action)
            target = env.action_spec.joint_target(q, action, limits.lower, limits.upper, limits.velocity)
            np.testing.assert_array_equal(env.q, target)


def test_the_step_ends_episodes_at_the_step_limit() -> None:
    envs = [UR5eReachEnv(mode="kinematic", episode_steps=3) for _ in range(2)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    flags = [UR5eReachEnv.step_batch(envs, np.zeros((2, 6))).truncated.tolist() for _ in range(3)]
    assert flags == [[False, False], [False, False], [True, True]]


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
    assert batch_stepper(plain) is not None
    assert batch_stepper(limited) is None  # TimeLimit changes a step: stepped one by one
    assert batch_stepper([gym.make("CartPole-v1")]) is None  # no step_batch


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
