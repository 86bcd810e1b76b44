"""The reaching envs' settings, declared once: :class:`ReachConfig`.

``UR5eReachEnv(**settings)`` and ``gymnasium.make(id, **settings)`` take exactly these fields as keyword
arguments (:meth:`ReachConfig.from_settings`); ``reward`` may also be a name or a mapping
(:func:`ippo_ctrl.training.reward.reward_config`). What each setting does is described in
:mod:`ippo_ctrl.training.envs.reach`; the training devices (``projection_*``, ``focus_targets``) in
:mod:`ippo_ctrl.training.envs.devices`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.policy.action import ACTION_MODES
from ippo_ctrl.policy.features import OBSTACLE_FEATURES
from ippo_ctrl.training.reward import RewardConfig, reward_config

MODES = ("physics", "kinematic")
PROJECTION_ROWS = ("pairs", "observation")


@dataclass(frozen=True)
class ReachConfig:
    """Settings of a reaching env; the defaults are the paper's task (see :mod:`ippo_ctrl.training.envs.reach`).

    Attributes:
        n_obstacles: 0 (16-value observation) or more (16 + n values); the paper uses 3.
        mode: ``"physics"`` (PyBullet) or ``"kinematic"`` (joints set directly, Pinocchio and Coal only).
        action_mode: ``"delta"`` (bounded joint increments) or ``"absolute"`` (joint targets); see
            :class:`ippo_ctrl.policy.action.ActionSpec`.
        max_delta_rad: Largest joint increment per step in delta mode [rad].
        a_max_rad: Bound of the absolute joint targets [rad] (paper: 3.14).
        dt_s: Duration of one env step [s] (a 20 Hz policy: 0.05).
        substeps: PyBullet steps per env step in physics mode (each lasts ``dt_s / substeps``).
        solver_iterations: PyBullet constraint-solver iterations per physics step.
        episode_steps: Steps before ``truncated`` (paper: 100).
        success_threshold_m: Error below which the episode ends as a success [m] (paper's training: 1 mm).
        terminate_on_collision: End the episode on any collision.
        reward: The reward constants (paper's by default).
        robot: Shipped robot description (``"ur5e"``: TCP at the flange; ``"ur5e_2f140"``: at the gripper's).
        obstacle_features: ``"distance"`` (the paper's ``d_obs``, 16 + n values), ``"geometry"`` (also each
            obstacle's position relative to the nearest link point and to the TCP, 16 + 7 n values) or
            ``"gradient"`` (also each distance's gradient with respect to the joints, 16 + 7 n values); see
            :mod:`ippo_ctrl.policy.features`.
        projection_m: Training device: 0 (off) or a clearance [m] that each step's joint increment is
            projected to keep (:class:`ippo_ctrl.training.envs.devices.Projection`); ``info["shielded"]`` says
            the projection changed the step. Off for evaluation.
        projection_penalty: Subtracted from the reward per ``max_delta_rad`` of change the projection made.
        projection_rows: The projection's rows: ``"pairs"`` (every pair in reach, from the collision model) or
            ``"observation"`` (the policy's own clearance layer, from the observation; needs delta actions and,
            with obstacles, ``obstacle_features="gradient"``).
        focus_targets: Training device: the probability [0, 1] that a reset without options draws its
            target from :data:`ippo_ctrl.training.envs.devices.FOCUS_WORKSPACE`. 0 by default; off for evaluation.
    """

    n_obstacles: int = 0
    mode: str = "physics"
    action_mode: str = "delta"
    max_delta_rad: float = 0.1
    a_max_rad: float = 3.14
    dt_s: float = 0.05
    substeps: int = 4
    solver_iterations: int = 50
    episode_steps: int = 100
    success_threshold_m: float = 1e-3
    terminate_on_collision: bool = True
    reward: RewardConfig = field(default_factory=RewardConfig)
    robot: str = "ur5e"
    obstacle_features: str = "distance"
    projection_m: float = 0.0
    projection_penalty: float = 0.0
    projection_rows: str = "pairs"
    focus_targets: float = 0.0

    def __post_init__(self) -> None:
        _validate.known_name(self.mode, MODES, "mode")
        _validate.known_name(self.obstacle_features, OBSTACLE_FEATURES, "obstacle_features")
        _validate.known_name(self.action_mode, ACTION_MODES, "action_mode")
        _validate.known_name(self.projection_rows, PROJECTION_ROWS, "projection_rows")
        for name in ("n_obstacles", "substeps", "solver_iterations", "episode_steps"):
            value = getattr(self, name)
            low = 0 if name == "n_obstacles" else 1
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= low):
                raise ConfigurationError(f"ReachConfig.{name} must be an int >= {low}. Got: {value!r}")
        for name in ("max_delta_rad", "a_max_rad", "dt_s", "success_threshold_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ConfigurationError(f"ReachConfig.{name} must be a finite number > 0. Got: {value!r}")
        for name in ("projection_m", "projection_penalty"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
                raise ConfigurationError(f"ReachConfig.{name} must be a finite number >= 0. Got: {value!r}")
        if not (isinstance(self.focus_targets, int | float) and 0.0 <= self.focus_targets <= 1.0):
            raise ConfigurationError(f"ReachConfig.focus_targets must be in [0, 1]. Got: {self.focus_targets!r}")
        if self.projection_rows == "observation" and (
            (self.n_obstacles and self.obstacle_features != "gradient") or self.action_mode != "delta"
        ):
            raise ConfigurationError(
                "ReachConfig.projection_rows='observation' needs action_mode='delta' and, with obstacles, "
                f"obstacle_features='gradient'. Got: {self.n_obstacles} obstacles, {self.obstacle_features!r}, "
                f"{self.action_mode!r}"
            )
        if not isinstance(self.reward, RewardConfig):
            raise ConfigurationError(f"ReachConfig.reward must be a RewardConfig. Got: {type(self.reward).__name__}")
        if self.dt_s / self.substeps > 0.05:
            raise ConfigurationError(
                f"physics steps longer than 0.05 s are unstable: dt_s / substeps must be <= 0.05 s. "
                f"Got: {self.dt_s} / {self.substeps}"
            )

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> ReachConfig:
        """The config of an env's keyword settings, each one of this class's fields; ``reward`` may also be
        ``"paper"``, ``"authors"`` or a mapping of :class:`RewardConfig` fields. Equal settings give one
        shared object (the batched step checks that its envs share it).

        Raises:
            ConfigurationError: A name that is not a field (the message lists the fields), or a bad value.
        """
        names = tuple(f.name for f in dataclasses.fields(cls))
        unknown = sorted(set(settings) - set(names))
        if unknown:
            raise ConfigurationError(f"unknown env settings {unknown}. Expected some of: {', '.join(names)}")
        values = dict(settings)
        if "reward" in values:
            values["reward"] = reward_config(values["reward"])
        return _interned(cls(**values))


@functools.cache
def _interned(config: ReachConfig) -> ReachConfig:
    """The first-made of the configs equal to ``config``: envs with the same settings share one object."""
    return config
