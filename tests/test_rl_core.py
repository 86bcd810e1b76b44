"""The algorithm's pieces against hand computations and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ippo_ctrl import ConfigurationError
from ippo_ctrl.training.rl import aep, feedback
from ippo_ctrl.training.rl.config import PRESETS, TrainConfig
from ippo_ctrl.training.rl.gae import gae
from ippo_ctrl.training.rl.normalization import ObservationNormalizer, RewardScaler, RunningMeanStd


def test_gae_constant_discount_by_hand() -> None:
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.array([[0.5], [0.4], [0.3]])
    nv = np.array([[0.4], [0.3], [0.2]])
    term = np.array([[0], [0], [1]])
    adv, ret = gae(r, v, nv, term, term, 0.9, 0.8)
    # delta2 = 3 - 0.3; delta1 = 2 + 0.9 * 0.3 - 0.4; delta0 = 1 + 0.9 * 0.4 - 0.5
    np.testing.assert_allclose(adv[:, 0], [0.86 + 0.72 * 3.814, 1.87 + 0.72 * 2.7, 2.7], atol=1e-12)
    np.testing.assert_allclose(ret, adv + v, atol=1e-12)


def test_gae_per_sample_discounts_by_hand() -> None:
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.array([[0.5], [0.4], [0.3]])
    nv = np.array([[0.4], [0.3], [0.2]])
    term = np.array([[0], [0], [1]])
    gammas = np.array([[0.6], [0.9], [0.99]])
    adv, _ = gae(r, v, nv, term, term, gammas, 0.8)
    a2 = 2.7
    a1 = (2 + 0.9 * 0.3 - 0.4) + 0.9 * 0.8 * a2
    a0 = (1 + 0.6 * 0.4 - 0.5) + 0.6 * 0.8 * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], atol=1e-12)


def test_gae_truncation_bootstraps_and_cuts_the_trace() -> None:
    r = np.array([[1.0], [1.0], [1.0]])
    v = np.array([[0.2], [0.3], [0.4]])
    nv = np.array([[0.3], [5.0], [0.6]])  # 5.0: value of the final obs of the episode truncated at step 1
    term = np.zeros((3, 1))
    done = np.array([[0], [1], [0]])
    adv, _ = gae(r, v, nv, term, done, 0.9, 0.5)
    a2 = 1 + 0.9 * 0.6 - 0.4
    a1 = 1 + 0.9 * 5.0 - 0.3  # bootstrapped, and nothing from step 2 flows back
    a0 = (1 + 0.9 * 0.3 - 0.2) + 0.9 * 0.5 * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], atol=1e-12)


def test_aep_sample_counts_follow_clipped_poisson() -> None:
    rng = np.random.default_rng(123)
    b = 5.5
    counts = aep.sample_counts(rng, b, 200_000)
    assert counts.min() == 1 and counts.max() == 5
    pmf = [math.exp(-b) * b**k / math.factorial(k) for k in range(6)]
    expected = np.array([pmf[0] + pmf[1], pmf[2], pmf[3], pmf[4], 1.0 - sum(pmf[:5])]) * counts.size
    observed = np.array([(counts == k).sum() for k in range(1, 6)])
    chi2 = float(((observed - expected) ** 2 / expected).sum())
    assert chi2 < 18.47  # 99.9 % quantile of chi-square with 4 degrees of freedom


def test_aep_beta_schedule() -> None:
    assert aep.beta(0.0) == 1.0 and aep.beta(1.0) == 13.0 and aep.beta(0.5, alpha=12) == 7.0
    assert np.all(aep.sample_counts(np.random.default_rng(0), 1.0, 1000) == 1)  # beta = 1: plain PPO


def test_ensemble_of_n_samples_has_std_over_sqrt_n() -> None:
    torch.manual_seed(0)
    mu = torch.zeros(100_000, 2)
    std = torch.tensor([0.4, 1.0])
    counts = torch.full((100_000,), 4)
    a = aep.ensemble_actions(mu, std, counts)
    np.testing.assert_allclose(a.std(0).numpy(), [0.2, 0.5], rtol=0.02)


@pytest.mark.parametrize("likelihood", ["paper", "exact"])
def test_aep_likelihoods_match_closed_forms(likelihood: str) -> None:
    mu = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64)
    std = torch.tensor([0.5, 0.25, 1.0], dtype=torch.float64)
    a = torch.tensor([[0.3, -0.1, -0.4]], dtype=torch.float64)
    n = torch.tensor([4])
    got = aep.log_prob(a, mu, std, n, likelihood).numpy()[0]
    s = std.numpy() / (2.0 if likelihood == "exact" else 1.0)
    z = (a - mu).numpy()[0] / s
    np.testing.assert_allclose(got, -0.5 * z**2 - np.log(s) - 0.5 * math.log(2 * math.pi), atol=1e-12)
    with pytest.raises(ValueError, match="likelihood must be one of"):
        aep.log_prob(a, mu, std, n, "other")


def test_policy_feedback_discounts_by_hand() -> None:
    lp = np.array([[-0.1, -0.2, 0.5, 1.0, -3.0, 2.0], [-5.0] * 6, [40.0] * 6])
    p0 = np.mean([math.exp(-0.1), math.exp(-0.2), math.tanh(0.05), math.tanh(0.1), math.exp(-3), math.tanh(0.2)])
    got = feedback.discounts(lp, eta=0.6, gamma_max=0.99)
    np.testing.assert_allclose(got, [max(p0, 0.6), 0.6, min(math.tanh(4.0), 0.99)], atol=1e-12)
    assert p0 < 0.6  # the first row is clipped up to eta, as the second; the third down to 0.99


def test_running_stats_and_normalisers() -> None:
    rng = np.random.default_rng(1)
    data = rng.normal(3.0, 2.0, size=(5000, 4))
    rms = RunningMeanStd((4,))
    for chunk in np.array_split(data, 37):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean, data.mean(0), atol=1e-3)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-3)
    norm = ObservationNormalizer(4)
    out = norm(data)
    assert np.all(np.abs(out) <= 10.0)
    clone = RunningMeanStd((4,))
    clone.load_state_dict(rms.state_dict())
    np.testing.assert_array_equal(clone.mean, rms.mean)
    scaler = RewardScaler(2, gamma=0.5)
    scaled = scaler(np.array([1.0, 2.0]), np.array([True, False]))
    assert scaled.shape == (2,) and scaler.returns[0] == 0.0 and scaler.returns[1] == 2.0


def test_presets_are_the_two_switches() -> None:
    assert PRESETS["ippo"] == {"aep": True, "policy_feedback": True}
    assert PRESETS["ppo"] == {"aep": False, "policy_feedback": False}
    cfg = TrainConfig.preset("ppo-aep", seed=3)
    assert cfg.aep and not cfg.policy_feedback and cfg.seed == 3
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_envs": 5, "num_workers": 2}, "num_envs must be a multiple of num_workers"),
        ({"aep_likelihood": "mean"}, "aep_likelihood must be one of"),
        ({"minibatch_size": 10_000}, "minibatch_size must be <="),
        ({"total_steps": 0}, "total_steps must be >= 1"),
        ({"pf_eta": 0.995}, "pf_eta <= gamma"),
    ],
)
def test_config_validation(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigurationError, match=message):
        TrainConfig(**kwargs)
    with pytest.raises(ConfigurationError, match="unknown algo 'sac'"):
        TrainConfig.preset("sac")


def test_random_policy_saves_and_loads(tmp_path) -> None:
    from ippo_ctrl.policy.policy import Policy

    policy = Policy.random(16, (32, 32), seed=4, env_kwargs={"dt_s": 0.05})
    loaded = Policy.load(policy.save(tmp_path / "p"))
    obs = np.random.default_rng(0).normal(size=16)
    np.testing.assert_array_equal(policy.act(obs), loaded.act(obs))
    np.testing.assert_allclose(policy.act(obs), policy.act_reference(obs), atol=1e-5)
    assert loaded.env_kwargs == {"dt_s": 0.05} and loaded.observation_size == 16
