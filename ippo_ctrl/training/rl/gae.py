"""Generalised advantage estimation (paper eq. 2-3) with a discount per sample (eq. 15).

For a rollout of T steps over N envs, with V the critic:

    delta_t = r_t + gamma_t (1 - terminated_t) V(s_{t+1}) - V(s_t)
    A_t     = delta_t + gamma_t lambda (1 - done_t) A_{t+1}
    R_t     = A_t + V(s_t)              (the critic's target, eq. 6)

``done_t`` is the end of an episode (terminated or truncated). A truncated step still bootstraps from the
value of the state it reached (``next_values`` then holds V of the final observation, not of the reset one).
With policy feedback ``gamma_t`` varies per sample; plain PPO passes the constant 0.99.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Advantages(NamedTuple):
    """Advantages and critic targets, both of shape (T, N)."""

    advantages: np.ndarray
    returns: np.ndarray


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    done: np.ndarray,
    gammas: np.ndarray | float,
    lam: float,
) -> Advantages:
    """Compute GAE over a (T, N) rollout; see the module docstring for the recursion.

    Args:
        rewards: r_t, shape (T, N).
        values: V(s_t), shape (T, N).
        next_values: V(s_{t+1}) of the state each step reached, shape (T, N).
        terminated: 1 where s_{t+1} is terminal (no bootstrap), shape (T, N).
        done: 1 where the episode ended at step t (terminated or truncated), shape (T, N).
        gammas: Discount per sample, shape (T, N), or one float.
        lam: GAE lambda.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    T = rewards.shape[0]
    gam = np.broadcast_to(np.asarray(gammas, dtype=np.float64), rewards.shape)
    not_term = 1.0 - np.asarray(terminated, dtype=np.float64)
    not_done = 1.0 - np.asarray(done, dtype=np.float64)
    deltas = rewards + gam * not_term * next_values - values
    adv = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1:])
    for t in range(T - 1, -1, -1):
        running = deltas[t] + gam[t] * lam * not_done[t] * running
        adv[t] = running
    return Advantages(adv, adv + values)
