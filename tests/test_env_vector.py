"""Vectorised envs (ippo_ctrl/training/envs/vector.py): same results as the single envs, same-step autoreset."""

from __future__ import annotations

import re
import time

import gymnasium as gym
import numpy as np
import pytest

import ippo_ctrl  # noqa: F401  (registers the ids)
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError
from ippo_ctrl.training.envs.vector import BatchedVectorEnv, WorkerError, make_vector_env, stack_infos

ENV_ID = "ippo_ctrl/UR5eReachObstacles-v0"


@pytest.fixture(scope="module")
def venv():
    env = make_vector_env(ENV_ID, num_envs=4, num_processes=2, mode="kinematic", episode_steps=5)
    yield env
    env.close()


def test_matches_single_envs(venv: BatchedVectorEnv) -> None:
    singles = [gym.make(ENV_ID, mode="kinematic", episode_steps=5) for _ in range(4)]
    obs, infos = venv.reset(seed=10)
    assert obs.shape == (4, 19) and obs.dtype == np.float32
    assert venv.single_observation_space.shape == (19,) and venv.action_space.shape == (4, 6)
    for i, env in enumerate(singles):
        np.testing.assert_array_equal(obs[i], env.reset(seed=10 + i)[0])
    rng = np.random.default_rng(0)
    for _ in range(7):  # past the end of the 5-step episodes
        actions = rng.uniform(-1, 1, size=(4, 6)).astype(np.float32)
        obs, rewards, terminated, truncated, infos = venv.step(actions)
        for i, env in enumerate(singles):
            o, r, te, tr, info = env.step(actions[i])
            assert (rewards[i], terminated[i], truncated[i]) == (r, te, tr)
            if te or tr:  # same-step autoreset: the old episode's last step is in final_obs / final_info
                assert infos["_final_obs"][i]
                np.testing.assert_array_equal(infos["final_obs"][i], o)
                assert infos["final_info"]["error"][i] == info["error"]
                o, info = env.reset()
            np.testing.assert_array_equal(obs[i], o)
            assert infos["error"][i] == info["error"] and infos["collision"][i] == info["collision"]
    for env in singles:
        env.close()


def test_call_reads_every_env(venv: BatchedVectorEnv) -> None:
    venv.reset(seed=0)
    targets = venv.call("target")
    assert len(targets) == 4 and all(t.shape == (3,) for t in targets)


def test_errors_surface(venv: BatchedVectorEnv) -> None:
    venv.reset(seed=0)
    with pytest.raises(InvalidInputError, match=re.escape("actions must have shape (4, 6). Got: (4, 5)")):
        venv.step(np.zeros((4, 5)))  # raised by the envs in this process
    actions = np.zeros((4, 6))
    actions[2:] = np.nan  # only the worker's envs get the bad rows
    with pytest.raises(WorkerError, match="action must be finite"):
        venv.step(actions)
    obs, *_ = venv.step(np.zeros((4, 6)))  # the worker goes on
    assert obs.shape == (4, 19)


def test_in_process_option() -> None:
    env = make_vector_env("ippo_ctrl/UR5eReach-v0", num_envs=2, num_processes=1, mode="kinematic")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2, 16)
    env.close()


def test_uneven_groups_keep_the_env_order() -> None:
    """1 env here and 2 in the worker (the default split of 3), then 1 here and 3 in the worker: each env
    answers as the single env with its seed does."""
    for num_envs, local_envs in ((3, None), (4, 1)):
        env = make_vector_env(ENV_ID, num_envs, 2, local_envs=local_envs, mode="kinematic", episode_steps=5)
        singles = [gym.make(ENV_ID, mode="kinematic", episode_steps=5) for _ in range(num_envs)]
        obs, _ = env.reset(seed=3)
        expected = [s.reset(seed=3 + i)[0] for i, s in enumerate(singles)]
        np.testing.assert_array_equal(obs, np.stack(expected))
        actions = np.random.default_rng(1).uniform(-1, 1, size=(num_envs, 6))
        obs, rewards, *_ = env.step(actions)
        for i, single in enumerate(singles):
            o, r, *_ = single.step(actions[i])
            np.testing.assert_array_equal(obs[i], o)
            assert rewards[i] == r
            single.close()
        env.close()


def test_group_sizes_are_checked() -> None:
    with pytest.raises(ConfigurationError, match="num_envs must be an int >= num_processes"):
        BatchedVectorEnv(ENV_ID, num_envs=1, num_processes=2)
    with pytest.raises(ConfigurationError, match=r"local_envs must be an int from 1 to .* = 3"):
        BatchedVectorEnv(ENV_ID, num_envs=4, num_processes=2, local_envs=4)


def test_stack_infos_masks_missing_keys() -> None:
    out = stack_infos([{"a": 1.0, "b": True}, {"a": 2.0}])
    np.testing.assert_array_equal(out["a"], [1.0, 2.0])
    np.testing.assert_array_equal(out["_b"], [True, False])
    np.testing.assert_array_equal(out["b"], [True, False])


def test_infos_that_are_not_scalars_come_through_the_pipe() -> None:
    env = BatchedVectorEnv("tests.vector_helpers:ArrayInfo-v0", num_envs=4, num_processes=2)
    env.reset(seed=0)
    for step in range(1, 5):
        actions = np.full((4, 2), 0.1) * np.arange(4)[:, None] + 0.01 * step
        obs, rewards, _, truncated, infos = env.step(actions)
        np.testing.assert_allclose(rewards, actions.sum(axis=1))
        if step == 3:  # the 3-step episodes end: the last info is in final_info, the new episode's in infos
            assert truncated.all() and infos["_final_info"].all()
            np.testing.assert_array_equal(infos["final_info"]["steps"], [3, 3, 3, 3])
            for i in range(4):
                np.testing.assert_allclose(infos["final_info"]["action"][i], actions[i])
                np.testing.assert_array_equal(infos["action"][i], [0.0, 0.0])
            np.testing.assert_array_equal(infos["steps"], [0, 0, 0, 0])
        else:
            for i in range(4):
                np.testing.assert_allclose(infos["action"][i], actions[i])
            assert "final_info" not in infos
            np.testing.assert_array_equal(obs[:, 2], [step % 3] * 4)
    env.close()


def test_a_worker_that_dies_is_reported_not_waited_for() -> None:
    env = make_vector_env("ippo_ctrl/UR5eReach-v0", num_envs=2, num_processes=2, mode="kinematic")
    env.reset(seed=0)
    env.step(np.zeros((2, 6)))
    time.sleep(0.05)  # past the worker's spin: it sleeps on its pipe, and the step rings a closed one
    env._procs[0].kill()
    env._procs[0].join(timeout=5)
    with pytest.raises(WorkerError, match="ended unexpectedly"):
        env.step(np.zeros((2, 6)))
    with pytest.raises(WorkerError, match="ended unexpectedly"):
        env.reset(seed=0)
    env.close()
