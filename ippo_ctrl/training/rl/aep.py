"""Action ensembles based on the Poisson distribution, AEP (paper eq. 13-14).

At training progress ``p`` in [0, 1] (the paper's e_n / e_a, episode over final episode):

    beta = 1 + alpha p,          alpha = 12
    n    = clip(Poisson(beta), 1, beta)      (an integer: the clip's upper bound is floor(beta))
    a    = (1/n) sum_{j<n} a_j,  a_j ~ N(mu(s), sigma)

Early in training n is mostly 1 (plain PPO's exploration); late, actions average several samples and so
vary less. The log-likelihood PPO stores for ``a`` can be

* ``"paper"``: log N(a | mu, sigma), the single-sample density, as the authors' code does;
* ``"exact"``: log N(a | mu, sigma / sqrt(n)), the true density of a mean of n samples.
"""

from __future__ import annotations

import math

import numpy as np
import torch

LIKELIHOODS = ("paper", "exact")


def beta(progress: float, alpha: float = 12.0) -> float:
    """``1 + alpha * progress`` with progress clipped to [0, 1]."""
    return 1.0 + alpha * min(1.0, max(0.0, progress))


def sample_counts(rng: np.random.Generator, beta_value: float, size: int) -> np.ndarray:
    """``size`` draws of n = clip(Poisson(beta), 1, floor(beta)), as int64."""
    upper = max(1, math.floor(beta_value))
    return np.clip(rng.poisson(beta_value, size=size), 1, upper).astype(np.int64)


def ensemble_actions(mu: torch.Tensor, std: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Mean of ``counts[i]`` Gaussian samples N(mu[i], std) per row; shapes (B, A), (A,) or (B, A), (B,).

    A mean of n iid N(mu, std) samples is distributed N(mu, std / sqrt(n)); drawing it that way is exact and
    costs one sample per row whatever n is.
    """
    scale = std / torch.sqrt(counts.to(mu.dtype)).unsqueeze(-1)
    return mu + scale * torch.randn_like(mu)


def log_prob(
    actions: torch.Tensor, mu: torch.Tensor, std: torch.Tensor, counts: torch.Tensor, likelihood: str
) -> torch.Tensor:
    """Per-joint log-density of ``actions`` (shape (B, A)) under the chosen AEP likelihood (see module doc)."""
    if likelihood == "paper":
        scale = std.expand_as(mu)
    elif likelihood == "exact":
        scale = std / torch.sqrt(counts.to(mu.dtype)).unsqueeze(-1)
    else:
        raise ValueError(f"likelihood must be one of {LIKELIHOODS}. Got: {likelihood!r}")
    return torch.distributions.Normal(mu, scale).log_prob(actions)
