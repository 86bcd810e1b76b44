"""A small env for the vector env's tests: its info holds an array (not a scalar) and the step count."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class ArrayInfoEnv(gym.Env[np.ndarray, np.ndarray]):
    """Observation: the last action and the step count; info: the action as an array; 3-step episodes."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(3,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._steps = 0
        return np.zeros(3, dtype=np.float32), {"steps": 0, "action": np.zeros(2)}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._steps += 1
        a = np.asarray(action, dtype=np.float64)
        obs = np.array([a[0], a[1], self._steps], dtype=np.float32)
        return obs, float(a.sum()), False, self._steps >= 3, {"steps": self._steps, "action": a.copy()}


gym.register("ArrayInfo-v0", entry_point=ArrayInfoEnv)
