"""The paper's reward (ippo_ctrl/training/reward.py) on hand-computed cases."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from ippo_ctrl.exceptions import ConfigurationError, UnknownNameError
from ippo_ctrl.training.reward import (
    REWARDS,
    RewardConfig,
    obstacle_penalty,
    reach_reward,
    reach_rewards,
    reward_config,
)


def test_defaults_are_the_papers_constants() -> None:
    cfg = RewardConfig()
    assert (cfg.w1, cfg.w2, cfg.d_max, cfg.tau_e, cfg.contact_penalty) == (1e-3, 0.1, 0.05, 1e-4, 0.0)
    assert RewardConfig.paper() == cfg == REWARDS["paper"]


def test_authors_variant() -> None:
    cfg = reward_config("authors")
    assert (cfg.d_max, cfg.contact_penalty) == (0.08, 1.0)
    assert (cfg.w1, cfg.w2, cfg.tau_e) == (1e-3, 0.1, 1e-4)


def test_no_obstacles_hand_computed() -> None:
    # e = 0.1 m: -(1e-3 * 0.01 + ln(0.01 + 1e-4)) = -(1e-5 + ln 0.0101)
    assert reach_reward(0.1) == pytest.approx(-(1e-5 + math.log(0.0101)), abs=1e-12)
    assert reach_reward(0.1) == pytest.approx(4.595210, abs=1e-6)
    # At the target the ln term is -ln(tau_e) = 9.2103...
    assert reach_reward(0.0) == pytest.approx(-math.log(1e-4), abs=1e-12)
    # e = 0.5 m
    assert reach_reward(0.5) == pytest.approx(-(2.5e-4 + math.log(0.2501)), abs=1e-12)


def test_obstacle_term_hand_computed() -> None:
    # d = 0.01 -> psi = 0.8; d = 0.1 -> 0 (beyond d_max); d = -0.01 (overlap) -> 1.2; sum 2.0.
    assert obstacle_penalty([0.01, 0.1, -0.01], 0.05) == pytest.approx(2.0)
    expected = -(1e-3 * 0.04 + math.log(0.04 + 1e-4) + 0.1 * 2.0)
    assert reach_reward(0.2, [0.01, 0.1, -0.01]) == pytest.approx(expected, abs=1e-12)
    # Exactly at d_max the penalty vanishes.
    assert obstacle_penalty([0.05], 0.05) == 0.0


def test_authors_variant_hand_computed() -> None:
    cfg = RewardConfig.authors()
    # d = 0.04 with d_max 0.08 -> psi = 0.5; contact -> -1 more.
    base = -(1e-3 * 0.09 + math.log(0.09 + 1e-4) + 0.1 * 0.5)
    assert reach_reward(0.3, [0.04], contact=False, config=cfg) == pytest.approx(base, abs=1e-12)
    assert reach_reward(0.3, [0.04], contact=True, config=cfg) == pytest.approx(base - 1.0, abs=1e-12)
    # The paper's reward has no contact penalty.
    assert reach_reward(0.3, [], contact=True) == reach_reward(0.3, [], contact=False)


def test_many_steps_at_once_hand_computed() -> None:
    """reach_rewards, row by row the cases above (reach_reward is its batch of one)."""
    error = np.array([0.1, 0.2, 0.3, 0.3, 0.0])
    d_obs = np.array([[1.0, 1.0, 1.0], [0.01, 0.1, -0.01], [0.04, 1.0, 1.0], [0.04, 1.0, 1.0], [0.05, 0.05, 0.05]])
    contact = np.array([False, False, False, True, True])
    cfg = RewardConfig(d_max=0.08, contact_penalty=1.0, w_clearance=0.5)
    clearance = np.array([0.2, 0.2, 0.2, 0.2, 0.04])  # psi_c = 0 in the first four, 0.5 in the last
    expected = [
        -(1e-5 + math.log(0.0101)),
        -(1e-3 * 0.04 + math.log(0.0401) + 0.1 * (0.875 + 0.0 + 1.125)),  # d_max 0.08: psi 0.875, 0, 1.125
        -(1e-3 * 0.09 + math.log(0.0901) + 0.1 * 0.5),
        -(1e-3 * 0.09 + math.log(0.0901) + 0.1 * 0.5) - 1.0,
        -(math.log(1e-4) + 0.1 * 3 * 0.375) - 0.5 * 0.5 - 1.0,  # psi 0.375 each; clearance term; contact
    ]
    values = reach_rewards(error, d_obs, contact, cfg, clearance)
    assert values.shape == (5,) and values == pytest.approx(expected, abs=1e-12)
    for i in range(5):
        assert reach_reward(error[i], d_obs[i], bool(contact[i]), cfg, clearance[i]) == values[i]
    free = reach_rewards(error, np.empty((5, 0)), contact)  # no obstacles, the paper's constants
    assert free == pytest.approx([-(e * e * 1e-3 + math.log(e * e + 1e-4)) for e in error.tolist()], abs=1e-12)
    np.testing.assert_allclose(obstacle_penalty(d_obs, 0.05), [0.0, 2.0, 0.2, 0.2, 0.0], rtol=0, atol=1e-12)


def test_reward_falls_with_error() -> None:
    values = [reach_reward(e) for e in (0.0, 0.001, 0.01, 0.1, 0.5, 1.0)]
    assert values == sorted(values, reverse=True)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("d_max", 0.0, "RewardConfig.d_max must be a finite number > 0. Got: 0.0"),
        ("tau_e", -1e-4, "RewardConfig.tau_e must be a finite number > 0. Got: -0.0001"),
        ("w1", float("nan"), "RewardConfig.w1 must be a finite number >= 0. Got: nan"),
        ("contact_penalty", -1.0, "RewardConfig.contact_penalty must be a finite number >= 0. Got: -1.0"),
    ],
)
def test_config_validation(field: str, value: float, message: str) -> None:
    with pytest.raises(ConfigurationError) as exc:
        RewardConfig(**{field: value})
    assert str(exc.value) == message


def test_unknown_reward_name() -> None:
    with pytest.raises(UnknownNameError, match=re.escape("unknown reward 'linear'. Expected one of: paper, authors")):
        reward_config("linear")


def test_clearance_term_and_mapping_config() -> None:
    cfg = reward_config({"w_clearance": 0.5})
    assert cfg.w_clearance == 0.5 and cfg.w2 == 0.1  # the paper's constants with one field changed
    assert RewardConfig().w_clearance == 0.0  # off by default: the paper's reward is unchanged
    # clearance 0.01 m to the table: psi = 1 - 0.01 / 0.05 = 0.8, weighted 0.5
    base = reach_reward(0.1, config=cfg)
    assert reach_reward(0.1, config=cfg, clearance=0.01) == pytest.approx(base - 0.4, abs=1e-12)
    assert reach_reward(0.1, config=cfg, clearance=0.2) == pytest.approx(base, abs=1e-12)
    with pytest.raises(ConfigurationError, match=re.escape("unknown reward fields ['w9']")):
        reward_config({"w9": 1.0})


def test_env_applies_the_clearance_term() -> None:
    import gymnasium as gym
    import numpy as np

    import ippo_ctrl  # noqa: F401

    plain = gym.make("ippo_ctrl/UR5eReach-v0", mode="kinematic")
    shaped = gym.make("ippo_ctrl/UR5eReach-v0", mode="kinematic", reward={"w_clearance": 1.0})
    low = np.array([1.57, -0.3, 0.6, -1.57, -1.57, 0.0])  # arm stretched low: the wrist 12 mm above the table
    for env in (plain, shaped):
        env.reset(seed=0, options={"q": low})
    r_plain = plain.step(np.zeros(6))[1]
    r_shaped = shaped.step(np.zeros(6))[1]
    clearance = shaped.unwrapped._structure.min_distance(low)
    assert 0.0 < clearance < 0.05
    assert r_shaped == pytest.approx(r_plain - (1.0 - clearance / 0.05), abs=1e-9)
