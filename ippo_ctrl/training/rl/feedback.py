"""Policy feedback: the discount of each sample comes from the policy's own likelihood (paper eq. 15).

The paper writes gamma(s, a; eta) = clip(pi(s, a), eta, 1). A Gaussian density is not a probability and
can exceed 1, so the authors' code maps each joint's log-density ``l_j`` into (0, 1] first,

    p_j = tanh(0.1 l_j)  if l_j > 0,   exp(l_j) otherwise,

averages over the joints and clips: gamma = clip(mean_j p_j, eta, gamma_max), eta = 0.6, gamma_max = 0.99.
Actions the policy finds likely keep the usual horizon; unlikely (exploratory) ones are discounted harder,
which shortens the credit they receive.
"""

from __future__ import annotations

import numpy as np


def discounts(log_probs: np.ndarray, eta: float = 0.6, gamma_max: float = 0.99) -> np.ndarray:
    """Per-sample discounts from per-joint log-densities of shape (..., A); returns shape (...)."""
    lp = np.asarray(log_probs, dtype=np.float64)
    mapped = np.where(lp > 0.0, np.tanh(0.1 * np.maximum(lp, 0.0)), np.exp(np.minimum(lp, 0.0)))
    return np.clip(mapped.mean(axis=-1), eta, gamma_max)
