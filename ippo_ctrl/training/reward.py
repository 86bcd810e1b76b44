"""The paper's reaching reward (Sec. III-C) and the authors' variant of it.

The paper's reward for one step is

    R = -[ w1 e^2 + ln(e^2 + tau_e) + w2 sum_i psi_i ],    psi_i = max(0, 1 - d_i / d_max)

with ``e = |p_t - p_e|`` the distance from the end-effector to the target [m], ``d_i`` the distance of
obstacle ``i`` to the arm's moving links [m], and the constants ``w1 = 1e-3``, ``w2 = 0.1``,
``d_max = 0.05 m``, ``tau_e = 1e-4``. The ``ln`` term dominates: it grows without bound as ``e -> 0``
(``R ~ -ln(tau_e) = 9.2`` at the target) and is about ``+1.2`` at ``e = 0.55 m``.

The authors' released code uses ``d_max = 0.08 m`` and subtracts 1 more on any contact
(:meth:`RewardConfig.authors`). Select either by name with :func:`reward_config`.

``d_i`` here are the observation's ``d_obs`` values (:mod:`ippo_ctrl.policy.features`): surface distances (negative
when overlapping), not the paper's distances from the obstacle centre to a link's centre line. The paper's
``d_max = 0.05`` measured to the centre line would only penalise an obstacle that already overlaps a link
(the links are 5-8 cm thick); measured between surfaces it is a 5 cm warning band, which is what the term is
for. ``psi_i`` keeps growing past 1 as the overlap deepens.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import ConfigurationError


@dataclass(frozen=True)
class RewardConfig:
    """Constants of the reward; the defaults are the paper's.

    Attributes:
        w1: Weight of the squared error [1/m^2]. Paper: 1e-3.
        w2: Weight of the obstacle term. Paper: 0.1.
        d_max: Distance below which an obstacle is penalised [m]. Paper: 0.05; authors' code: 0.08.
        tau_e: Offset inside the logarithm [m^2]; bounds the reward at ``e = 0``. Paper: 1e-4.
        contact_penalty: Subtracted once per step with any contact (robot-obstacle, robot-table or self).
            Paper: 0; authors' code: 1.
        w_clearance: Weight of ``psi`` of the robot's clearance to the table and to itself, with the same
            ``d_max``: ``w_clearance * max(0, 1 - d_c / d_max)``. Not in the paper (whose test added joint
            constraints against table and self collisions instead); 0 by default.
    """

    w1: float = 1e-3
    w2: float = 0.1
    d_max: float = 0.05
    tau_e: float = 1e-4
    contact_penalty: float = 0.0
    w_clearance: float = 0.0

    def __post_init__(self) -> None:
        for name in ("w1", "w2", "contact_penalty", "w_clearance"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
                raise ConfigurationError(f"RewardConfig.{name} must be a finite number >= 0. Got: {value!r}")
        for name in ("d_max", "tau_e"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ConfigurationError(f"RewardConfig.{name} must be a finite number > 0. Got: {value!r}")

    @classmethod
    def paper(cls) -> RewardConfig:
        """The paper's constants (the defaults)."""
        return cls()

    @classmethod
    def authors(cls) -> RewardConfig:
        """The authors' released code: ``d_max = 0.08`` m and -1 on any contact."""
        return cls(d_max=0.08, contact_penalty=1.0)


#: Reward configurations selectable by name.
REWARDS: dict[str, RewardConfig] = {"paper": RewardConfig.paper(), "authors": RewardConfig.authors()}


def reward_config(reward: str | RewardConfig | Mapping[str, float]) -> RewardConfig:
    """A :class:`RewardConfig` from a name in :data:`REWARDS` (``"paper"``, ``"authors"``), from a mapping of
    its fields (``{"w2": 1.0}``: the paper's constants with those changed), or as given."""
    if isinstance(reward, RewardConfig):
        return reward
    if isinstance(reward, Mapping):
        known = {f.name for f in dataclasses.fields(RewardConfig)}
        unknown = sorted(set(reward) - known)
        if unknown:
            raise ConfigurationError(f"unknown reward fields {unknown}. Expected some of: {', '.join(sorted(known))}")
        return RewardConfig(**reward)
    if not isinstance(reward, str):
        raise ConfigurationError(f"reward must be a name or a RewardConfig. Got: {type(reward).__name__}")
    return REWARDS[_validate.known_name(reward, REWARDS, "reward")]


def obstacle_penalty(d_obs: ArrayLike, d_max: float) -> np.ndarray:
    """``sum_i psi_i`` with ``psi_i = max(0, 1 - d_i / d_max)``, per row of distances ``d_obs`` [m] (shape
    (n, n_obstacles), or (n_obstacles,) for one row), added obstacle after obstacle; shape (n,) (or ())."""
    d = np.asarray(d_obs, dtype=np.float64)
    if d.ndim == 1:
        return obstacle_penalty(d[None], d_max)[0]
    penalty = np.zeros(d.shape[0])
    if d.shape[1]:
        for column in (1.0 - d / d_max).T:
            penalty = penalty + np.maximum(column, 0.0)
    return penalty


def reach_rewards(
    error: np.ndarray,
    d_obs: np.ndarray,
    contact: np.ndarray,
    config: RewardConfig = RewardConfig(),
    clearance: np.ndarray | float = math.inf,
) -> np.ndarray:
    """The rewards of ``n`` steps: ``-[w1 e^2 + ln(e^2 + tau_e) + w2 sum_i psi_i] - w_clearance psi_c
    - contact_penalty [contact]``.

    The logarithm is ``math.log``'s, value by value: numpy's vectorised ``log`` may round the last bit
    differently, and the shipped policies' training and figures used this one.

    Args:
        error: ``e = |p_t - p_e|`` [m], shape (n,).
        d_obs: Per step and obstacle, the distance to the moving links [m] (the observation's ``d_obs``),
            shape (n, n_obstacles); (n, 0) for the obstacle-free task.
        contact: Whether the robot touches an obstacle, the table or itself, shape (n,), bool.
        config: The constants (:class:`RewardConfig`; the paper's by default).
        clearance: The robot's smallest distance to the table and to itself [m], shape (n,) or one value,
            for ``w_clearance``.
    """
    e2 = error * error
    logs = np.fromiter(map(math.log, (e2 + config.tau_e).tolist()), dtype=float, count=len(e2))
    value = -(config.w1 * e2 + logs + config.w2 * obstacle_penalty(d_obs, config.d_max))
    if config.w_clearance:
        value = value - config.w_clearance * np.maximum(1.0 - np.asarray(clearance) / config.d_max, 0.0)
    if config.contact_penalty:
        value = np.where(contact, value - config.contact_penalty, value)
    return value


def reach_reward(
    error: float,
    d_obs: Sequence[float] | np.ndarray = (),
    contact: bool = False,
    config: RewardConfig = RewardConfig(),
    clearance: float = math.inf,
) -> float:
    """One step's reward: :func:`reach_rewards` of a batch of one.

    Args:
        error: ``e`` [m], >= 0.
        d_obs: Per obstacle, the distance to the moving links [m]; empty for the obstacle-free task.
        contact: Whether the robot touches an obstacle, the table or itself this step.
        config: The constants.
        clearance: The robot's smallest distance to the table and to itself [m].
    """
    d = np.asarray(d_obs, dtype=np.float64).reshape(1, -1)
    return float(reach_rewards(np.array([float(error)]), d, np.array([bool(contact)]), config, clearance)[0])
