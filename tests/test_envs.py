"""The Gymnasium reaching envs: API checks, seeding, observation = features, reward, collisions, modes, SB3."""

from __future__ import annotations

import dataclasses
import json
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

import ippo_ctrl  # noqa: F401  (registers the ids)
from ippo_ctrl import Sphere
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError, UnknownNameError
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.training.envs import ReachConfig, UR5eReachEnv, UR5eReachObstacles
from ippo_ctrl.training.reward import RewardConfig, reach_reward

IDS = ("ippo_ctrl/UR5eReach-v0", "ippo_ctrl/UR5eReachObstacles-v0")
MODES = ("physics", "kinematic")
FAR = (Sphere(np.array([2.0, 2.0, 2.0])), Sphere(np.array([2.0, -2.0, 2.0])))  # out of the arm's reach


def _rollout(env: gym.Env, seed: int, steps: int, action_seed: int = 0) -> tuple[list, list]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    observations, rewards = [obs], []
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, size=6).astype(np.float32))
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return observations, rewards


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("env_id", IDS)
def test_check_env(env_id: str, mode: str) -> None:
    env = gym.make(env_id, mode=mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # "human" would open a GUI; rgb_array rendering is checked in test_render_rgb_array.
        check_env(env.unwrapped, skip_render_check=True)
    assert not [str(w.message) for w in caught]
    assert env.observation_space.shape == ((19,) if "Obstacles" in env_id else (16,))
    assert env.action_space.shape == (6,)
    env.close()


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("env_id", IDS)
def test_seed_determinism(env_id: str, mode: str) -> None:
    env = gym.make(env_id, mode=mode, focus_targets=0.5)
    obs_a, rew_a = _rollout(env, seed=7, steps=30)
    _rollout(env, seed=3, steps=15, action_seed=5)  # a different history in between
    obs_b, rew_b = _rollout(env, seed=7, steps=30)
    fresh = gym.make(env_id, mode=mode, focus_targets=0.5)
    obs_c, rew_c = _rollout(fresh, seed=7, steps=30)
    for other_obs, other_rew in ((obs_b, rew_b), (obs_c, rew_c)):
        assert len(other_obs) == len(obs_a)
        for x, y in zip(obs_a, other_obs, strict=True):
            np.testing.assert_array_equal(x, y)
        assert rew_a == other_rew
    # A different seed draws a different start, target and obstacles.
    other, _ = env.reset(seed=8)
    assert not np.array_equal(other, obs_a[0])
    env.close()
    fresh.close()


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("cls", [UR5eReachEnv, UR5eReachObstacles])
def test_observation_is_features_at_the_joint_positions(cls: type, mode: str) -> None:
    env = cls(mode=mode)
    rng = np.random.default_rng(2)
    obs, info = env.reset(seed=11)
    for _ in range(25):
        expected = env.features(env.q, env.target)
        np.testing.assert_allclose(obs, expected, rtol=0, atol=1e-6)
        assert info["error"] == pytest.approx(float(np.linalg.norm(env.target - env.robot.tcp_position(env.q))))
        obs, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, size=6))
        if terminated or truncated:
            obs, info = env.reset()
    env.close()


@pytest.mark.parametrize("mode", MODES)
def test_reward_is_the_papers_equation(mode: str) -> None:
    for reward in ("paper", "authors"):
        env = UR5eReachObstacles(mode=mode, reward=reward)
        cfg = RewardConfig.paper() if reward == "paper" else RewardConfig.authors()
        env.reset(seed=4)
        rng = np.random.default_rng(4)
        for _ in range(10):
            _, r, terminated, truncated, info = env.step(rng.uniform(-1, 1, size=6))
            d_obs = env.features(env.q, env.target)[16:]
            assert r == pytest.approx(reach_reward(info["error"], d_obs.tolist(), info["collision"], cfg), abs=1e-9)
            if terminated or truncated:
                break
        env.close()


def test_geometry_observation_option() -> None:
    """``obstacle_features="geometry"``: 37 values, the first 19 and the rewards those of the paper's state."""
    geometry = gym.make("ippo_ctrl/UR5eReachObstacles-v0", mode="kinematic", obstacle_features="geometry")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(geometry.unwrapped, skip_render_check=True)
    assert not [str(w.message) for w in caught]
    assert geometry.observation_space.shape == (37,)
    paper = gym.make("ippo_ctrl/UR5eReachObstacles-v0", mode="kinematic")
    obs_g, rew_g = _rollout(geometry, seed=5, steps=40)
    obs_p, rew_p = _rollout(paper, seed=5, steps=40)
    assert rew_g == rew_p and len(obs_g) == len(obs_p)
    for (
        g,
        p,
    ) in zip(obs_g, obs_p, strict=True):
        np.testing.assert_array_equal(g[:19], p)
    env = geometry.unwrapped
    np.testing.assert_allclose(obs_g[-1], env.features(env.q, env.target), rtol=0, atol=1e-6)
    geometry.close()
    paper.close()


def test_reward_hand_computed_in_the_env() -> None:
    """Obstacle-free, target 0.1 m straight above the TCP at the start pose: R = -(1e-5 + ln(0.0101))."""
    env = UR5eReachEnv(mode="kinematic")
    q0 = np.array(START_Q)
    target = env.robot.tcp_position(q0) + np.array([0.0, 0.0, 0.1])
    env.reset(seed=0, options={"q": q0, "target": target})
    _, r, _, _, info = env.step(np.zeros(6))
    assert info["error"] == pytest.approx(0.1, abs=1e-12)
    assert r == pytest.approx(-(1e-5 + np.log(0.0101)), abs=1e-9)


def _obstacle_on(env: UR5eReachObstacles, link: str, q: np.ndarray) -> tuple[Sphere, ...]:
    center = env.robot.frame_pose(q, link)[:3, 3]
    return (Sphere(center, 0.025), *FAR)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("link", ["upper_arm_link", "forearm_link", "wrist_2_link", "wrist_3_link"])
def test_collision_with_an_obstacle_on_a_link(mode: str, link: str) -> None:
    env = UR5eReachObstacles(mode=mode)
    q0 = np.array(START_Q)
    obstacles = _obstacle_on(env, link, q0)
    obs, info = env.reset(seed=0, options={"q": q0, "target": [0.4, -0.4, 0.3], "obstacles": obstacles})
    assert info["collision"] and info["min_clearance"] < 0 and obs[16] < 0
    _, _, terminated, truncated, info = env.step(np.zeros(6))
    assert info["collision"] and terminated and not truncated
    env.close()


def test_focus_targets_draws_that_share_of_the_targets_from_the_far_low_shell() -> None:
    from ippo_ctrl.training.envs.devices import FOCUS_WORKSPACE

    def targets(**kwargs: object) -> np.ndarray:
        env = UR5eReachEnv(mode="kinematic", **kwargs)  # type: ignore[arg-type]
        drawn = []
        for seed in range(200):
            env.reset(seed=seed)
            drawn.append(env.target)
        env.close()
        return np.array(drawn)

    every = targets(focus_targets=1.0)
    assert all(FOCUS_WORKSPACE.contains(t) for t in every)
    uniform = targets()
    share = np.mean([FOCUS_WORKSPACE.contains(t) for t in uniform])
    assert share < 0.1  # the uniform draw rarely gives them (about 5 % of its targets)
    half = targets(focus_targets=0.5)
    assert 0.4 < np.mean([FOCUS_WORKSPACE.contains(t) for t in half]) < 0.65
    with pytest.raises(ConfigurationError, match=r"focus_targets must be in \[0, 1\]"):
        UR5eReachEnv(mode="kinematic", focus_targets=1.5)


def test_evaluation_turns_training_only_settings_off() -> None:
    from ippo_ctrl.training.rl.evaluate import EvalConfig, eval_env_kwargs

    class _Trained:
        env_id = "ippo_ctrl/UR5eReachObstacles-v0"

        def __init__(self) -> None:
            self.env_kwargs = {
                "mode": "kinematic",
                "projection_m": 0.03,
                "projection_penalty": 10.0,
                "focus_targets": 0.5,
            }

    assert eval_env_kwargs(_Trained(), EvalConfig()) == {  # type: ignore[arg-type]
        "mode": "kinematic",
        "projection_m": 0.0,
        "projection_penalty": 10.0,
        "focus_targets": 0.0,
    }
    asked = EvalConfig(env_kwargs={"focus_targets": 0.1})
    assert eval_env_kwargs(_Trained(), asked)["focus_targets"] == 0.1  # type: ignore[arg-type]


@pytest.mark.parametrize("mode", MODES)
def test_no_collision_with_obstacles_away(mode: str) -> None:
    env = UR5eReachObstacles(mode=mode)
    q0 = np.array(START_Q)
    obstacles = (Sphere(np.array([0.5, -0.5, 0.1])), *FAR)
    _, info = env.reset(seed=0, options={"q": q0, "target": [0.4, -0.4, 0.3], "obstacles": obstacles})
    assert not info["collision"] and info["min_clearance"] > 0
    _, _, terminated, _, info = env.step(np.zeros(6))
    assert not info["collision"] and not terminated
    env.close()


@pytest.mark.parametrize("mode", MODES)
def test_table_collision_and_the_option_to_go_on(mode: str) -> None:
    env = UR5eReachEnv(mode=mode, terminate_on_collision=False)
    q = np.array(START_Q)
    q[1] = 0.3  # shoulder lift down: the forearm is in the table
    _, info = env.reset(seed=0, options={"q": q})
    assert info["collision"]
    _, _, terminated, _, info = env.step(np.zeros(6))
    assert info["collision"] and not terminated
    env.close()


def test_physics_and_kinematic_give_the_same_observation() -> None:
    physics, kinematic = UR5eReachObstacles(mode="physics"), UR5eReachObstacles(mode="kinematic")
    rng = np.random.default_rng(5)
    obs_p, _ = physics.reset(seed=21)
    scene = {"target": physics.target, "obstacles": physics.obstacles}
    for _ in range(10):
        obs_k, _ = kinematic.reset(seed=0, options={"q": physics.q, **scene})
        np.testing.assert_array_equal(obs_k, obs_p)
        obs_p, _, terminated, truncated, _ = physics.step(rng.uniform(-0.5, 0.5, size=6))
        if terminated or truncated:
            break
    physics.close()
    kinematic.close()


@pytest.mark.parametrize("mode", MODES)
def test_delta_actions_move_the_joints(mode: str) -> None:
    env = UR5eReachEnv(mode=mode)
    env.reset(seed=0)
    q0 = env.q
    action = np.array([0.5, -0.5, 0.5, 0.5, -0.5, 0.5])
    env.step(action)
    # Kinematic: exactly q + max_delta * a; physics: within the motors' tracking error.
    np.testing.assert_allclose(env.q, q0 + 0.1 * action, atol=0 if mode == "kinematic" else 1e-3)
    q1 = env.q
    env.step(2.0 * action)  # out of the action space: clipped to +-1
    if mode == "kinematic":
        np.testing.assert_allclose(env.q - q1, 0.1 * np.sign(action), atol=1e-12)
    else:  # the shoulder cannot double its speed in one step with 150 N m: it lags, but never overshoots
        moved = (env.q - q1) * np.sign(action)
        assert np.all(moved > 0.03) and np.all(moved <= 0.1 + 1e-3)
    env.close()


@pytest.mark.parametrize("mode", MODES)
def test_absolute_actions_reach_the_target_at_the_speed_limit(mode: str) -> None:
    env = UR5eReachEnv(mode=mode, action_mode="absolute", terminate_on_collision=False)
    assert env.action_space.high.tolist() == pytest.approx([3.14] * 6)
    env.reset(seed=0)
    goal = np.array(START_Q) + np.array([0.4, 0.0, -0.3, 0.2, 0.0, 0.5])
    q_prev = env.q
    step_limit = env.robot.limits.velocity * env.config.dt_s
    for _ in range(8):
        env.step(goal)
        assert np.all(np.abs(env.q - q_prev) <= step_limit + 2e-3)
        q_prev = env.q
    np.testing.assert_allclose(env.q, goal, atol=1e-12 if mode == "kinematic" else 2e-3)
    env.close()


def test_success_terminates() -> None:
    env = UR5eReachEnv(mode="kinematic")
    q0 = np.array(START_Q)
    target = env.robot.tcp_position(q0) + np.array([0.0, 0.0005, 0.0])
    _, info = env.reset(seed=0, options={"q": q0, "target": target})
    assert info["is_success"]
    _, _, terminated, truncated, info = env.step(np.zeros(6))
    assert terminated and not truncated and info["is_success"] and info["error"] < 1e-3
    loose = UR5eReachEnv(mode="kinematic", success_threshold_m=1e-4)
    loose.reset(seed=0, options={"q": q0, "target": target})
    _, _, terminated, _, info = loose.step(np.zeros(6))
    assert not terminated and not info["is_success"]


def test_truncation_after_100_steps() -> None:
    env = gym.make("ippo_ctrl/UR5eReach-v0", mode="kinematic")
    env.reset(seed=0)
    for k in range(1, 101):
        _, _, terminated, truncated, _ = env.step(np.zeros(6, dtype=np.float32))
        assert not terminated
        assert truncated == (k == 100)
    env.close()


@pytest.mark.parametrize("mode", MODES)
def test_render_rgb_array(mode: str) -> None:
    env = gym.make("ippo_ctrl/UR5eReachObstacles-v0", mode=mode, render_mode="rgb_array", render_size=(80, 60))
    env.reset(seed=0)
    image = env_render_passive_checker(env.unwrapped)
    assert image.shape == (60, 80, 3) and image.dtype == np.uint8
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 10
    env.close()


def test_kinematic_mode_needs_no_pybullet_until_it_renders() -> None:
    env = UR5eReachEnv(mode="kinematic")
    env.reset(seed=0)
    env.step(np.zeros(6))
    assert env._sim is None


def test_invalid_arguments() -> None:
    with pytest.raises(UnknownNameError, match=re.escape("unknown mode 'fast'. Expected one of: physics, kinematic")):
        UR5eReachEnv(mode="fast")
    message = "unknown action_mode 'velocity'. Expected one of: delta, absolute"
    with pytest.raises(UnknownNameError, match=re.escape(message)):
        UR5eReachEnv(action_mode="velocity")
    with pytest.raises(ConfigurationError, match="max_delta_rad must be <= the joints' speed limit"):
        UR5eReachEnv(mode="kinematic", max_delta_rad=0.5)
    with pytest.raises(ConfigurationError, match=re.escape("ReachConfig.episode_steps must be an int >= 1. Got: 0")):
        UR5eReachEnv(mode="kinematic", episode_steps=0)
    env = UR5eReachObstacles(mode="kinematic")
    env.reset(seed=0)
    with pytest.raises(InvalidInputError, match=re.escape("action must have shape (6,). Got: (5,)")):
        env.step(np.zeros(5))
    with pytest.raises(InvalidInputError, match="action must be finite"):
        env.step(np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(InvalidInputError, match=re.escape("options['obstacles'] must hold 3 spheres. Got: 1")):
        env.reset(options={"obstacles": [Sphere(np.zeros(3))]})
    with pytest.raises(InvalidInputError, match=re.escape("unknown reset options ['goal']")):
        env.reset(options={"goal": [0, 0, 0]})


@pytest.mark.parametrize("env_id", IDS)
def test_stable_baselines3_ppo_runs(env_id: str) -> None:
    sb3 = pytest.importorskip("stable_baselines3")
    import torch

    torch.set_num_threads(1)
    env = gym.make(env_id)
    model = sb3.PPO(
        "MlpPolicy", env, n_steps=256, batch_size=128, n_epochs=1, seed=0, device="cpu",
        policy_kwargs={"net_arch": [32, 32]},
    )  # fmt: skip
    model.learn(total_timesteps=2000)
    assert model.num_timesteps >= 2000
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action)
    env.close()


def test_settings_are_the_configs_fields_and_nothing_else() -> None:
    env = gym.make("ippo_ctrl/UR5eReach-v0", mode="kinematic", episode_steps=7, reward="authors")
    cfg = env.unwrapped.config
    assert isinstance(cfg, ReachConfig) and cfg.episode_steps == 7 and cfg.reward == RewardConfig.authors()
    assert UR5eReachEnv(mode="kinematic", reward={"w2": 1.0}).config.reward == RewardConfig(w2=1.0)
    assert UR5eReachObstacles(mode="kinematic").config.n_obstacles == 3
    names = ", ".join(f.name for f in dataclasses.fields(ReachConfig))
    for unknown in ("shield", "start_noise_rad", "replay_collisions"):  # not settings of these envs
        message = f"unknown env settings ['{unknown}']. Expected some of: {names}"
        with pytest.raises(ConfigurationError, match=re.escape(message)):
            gym.make("ippo_ctrl/UR5eReach-v0", mode="kinematic", **{unknown: 1.0})
    with pytest.raises(ConfigurationError, match=re.escape("unknown env settings ['mood', 'steps']")):
        UR5eReachEnv(mood="kinematic", steps=3)


@pytest.mark.parametrize("name", ["ur5e_reach", "ur5e_reach_obstacles"])
def test_the_shipped_policies_training_settings_make_an_env(name: str) -> None:
    """Every setting a shipped policy was trained with (its train_config's env_kwargs) still builds its env."""
    from ippo_ctrl._resources import data_dir

    meta = json.loads((data_dir("policies") / name / "config.json").read_text())
    train = meta["train_config"]
    env = gym.make(train["env_id"], **train["env_kwargs"])
    assert env.observation_space.shape == (meta["observation_size"],)
    env.reset(seed=0)
    env.step(np.zeros(6, dtype=np.float32))
    env.close()
