"""Running statistics for observation normalisation and reward scaling, with savable state."""

from __future__ import annotations

import numpy as np


class RunningMeanStd:
    """Mean and variance of a stream of vectors (Chan et al.'s parallel update), shape ``shape``."""

    def __init__(self, shape: tuple[int, ...], epsilon: float = 1e-4) -> None:
        self.mean = np.zeros(shape)
        self.var = np.ones(shape)
        self.count = epsilon

    def update(self, batch: np.ndarray) -> None:
        """Fold in a batch of shape (B, *shape)."""
        batch = np.asarray(batch, dtype=np.float64)
        b_mean, b_var, b_count = batch.mean(axis=0), batch.var(axis=0), batch.shape[0]
        delta = b_mean - self.mean
        total = self.count + b_count
        self.mean = self.mean + delta * b_count / total
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.var = m2 / total
        self.count = total

    def state_dict(self) -> dict[str, np.ndarray | float]:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": float(self.count)}

    def load_state_dict(self, state: dict) -> None:
        self.mean = np.array(state["mean"], dtype=np.float64)
        self.var = np.array(state["var"], dtype=np.float64)
        self.count = float(state["count"])


class ObservationNormalizer:
    """``(obs - mean) / sqrt(var + eps)`` clipped to +-``clip``; the statistics update while training."""

    def __init__(self, size: int, clip: float = 10.0, epsilon: float = 1e-8) -> None:
        self.stats = RunningMeanStd((size,))
        self.clip = clip
        self.epsilon = epsilon

    def __call__(self, obs: np.ndarray, update: bool = True) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if update:
            self.stats.update(obs.reshape(-1, obs.shape[-1]))
        scaled = (obs - self.stats.mean) / np.sqrt(self.stats.var + self.epsilon)
        return np.clip(scaled, -self.clip, self.clip)


class RewardScaler:
    """Divides rewards by the running std of the discounted return (one return per env).

    ``R <- gamma R + r``; reset to 0 where an episode ended. Only the scale changes, not the sign or the
    optimum; the paper's reward has a large offset (its ln term), which this keeps from swamping the critic.
    """

    def __init__(self, num_envs: int, gamma: float = 0.99, epsilon: float = 1e-8) -> None:
        self.stats = RunningMeanStd(())
        self.returns = np.zeros(num_envs)
        self.gamma = gamma
        self.epsilon = epsilon

    def __call__(self, rewards: np.ndarray, done: np.ndarray) -> np.ndarray:
        self.returns = self.returns * self.gamma + rewards
        self.stats.update(self.returns)
        scaled = rewards / np.sqrt(self.stats.var + self.epsilon)
        self.returns = np.where(done, 0.0, self.returns)
        return scaled

    def reset(self) -> None:
        self.returns[:] = 0.0
