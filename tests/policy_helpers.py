"""Policy folders with random weights, and a policy whose output a test dictates, for the controller tests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ippo_ctrl.policy import folder as policy_folder
from ippo_ctrl.policy.policy import Policy


def write_random_policy(
    folder: Path,
    observation_size: int = 19,
    hidden: int = 32,
    seed: int = 0,
    scale: float = 1.0,
    env_kwargs: dict[str, Any] | None = None,
) -> Path:
    """A policy folder (``weights.npz``, ``config.json``) in the exporter's format, with random weights."""
    policy = Policy.random(observation_size, (hidden, hidden), seed=seed, scale=scale, env_kwargs=env_kwargs)
    return policy.save(folder)


def random_policy(tmp: Path, **kwargs: Any) -> Policy:
    """:func:`write_random_policy`, loaded."""
    return Policy.load(write_random_policy(tmp, **kwargs))


class ScriptedPolicy(Policy):
    """A random-weight policy whose ``act`` returns whatever ``self.next_action`` holds (NaN and extremes too)."""

    next_action: np.ndarray

    @classmethod
    def make(cls, tmp: Path, observation_size: int = 19, **kwargs: Any) -> ScriptedPolicy:
        weights, meta = policy_folder.read(write_random_policy(tmp, observation_size=observation_size, **kwargs))
        policy = cls(weights, meta)
        policy.next_action = np.zeros(6)
        return policy

    def act(self, obs: object) -> np.ndarray:
        return np.array(self.next_action, dtype=float)
