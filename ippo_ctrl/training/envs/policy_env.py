"""A policy's own env: the settings the evaluation protocol runs it with, the env itself, and the check that an
env gives the policy what it was trained on (robot, TCP, observation slots, actions).

:meth:`ippo_ctrl.policy.policy.Policy.make_env` calls :func:`make_env`; the evaluation protocol
(:mod:`ippo_ctrl.training.rl.evaluate`) runs every policy through it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, Protocol

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.policy.spec import REMEDY, PolicyMismatchError, PolicySpec, check_match


class Trained(Protocol):
    """What pairing needs of a policy: our :class:`~ippo_ctrl.policy.policy.Policy`, or a baseline's adapter."""

    env_id: str
    env_kwargs: dict[str, Any]
    observation_size: int


def env_settings(
    policy: Trained, env_id: str | None = None, overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """The env settings a policy is run with: its own, with the reaching envs' training-only settings
    (:data:`ippo_ctrl.training.envs.devices.TRAINING_ONLY`) off, then ``overrides``."""
    kwargs = dict(policy.env_kwargs)
    if (env_id or policy.env_id).startswith("ippo_ctrl/"):
        from ippo_ctrl.training.envs.devices import TRAINING_ONLY

        kwargs.update({key: value for key, value in TRAINING_ONLY.items() if key in kwargs})
    return {**kwargs, **(overrides or {})}


def make_env(policy: Trained, env_id: str | None = None, allow_mismatch: bool = False, **overrides: Any) -> Any:
    """The env ``policy`` runs in: ``env_id`` (default: the policy's) made with :func:`env_settings` and
    ``overrides``, checked by :func:`check_env`."""
    import gymnasium as gym

    import ippo_ctrl.training.envs  # noqa: F401  (registers the env ids)

    env_id = env_id or policy.env_id
    env = gym.make(env_id, **env_settings(policy, env_id, overrides))
    try:
        check_env(policy, env, env_id, allow_mismatch)
    except ConfigurationError:
        env.close()
        raise
    return env


def env_spec(env: Any) -> PolicySpec | None:
    """What a reaching env gives a policy and takes from it: its ``policy_spec`` when it has one, else the spec
    of its settings (``config``) and robot; None for an env that has neither."""
    unwrapped = env.unwrapped
    spec = getattr(unwrapped, "policy_spec", None)
    if isinstance(spec, PolicySpec):
        return spec
    config = getattr(unwrapped, "config", None)
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        return None
    settings = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    if not {"robot", "n_obstacles"} <= settings.keys():  # not a reaching env's settings
        return None
    spec = PolicySpec.from_settings(settings)
    robot = getattr(unwrapped, "robot", None)
    tcp_frame = getattr(robot, "tcp_frame", spec.observation.tcp_frame)
    return dataclasses.replace(spec, observation=dataclasses.replace(spec.observation, tcp_frame=tcp_frame))


def check_env(policy: Trained, env: Any, env_id: str, allow_mismatch: bool = False) -> None:
    """Refuse to run ``policy`` in ``env`` when the env's robot, TCP, obstacle slots, obstacle features or action
    settings differ from the policy's spec (a policy without a spec: when the observation sizes differ).

    Raises:
        PolicyMismatchError: What differs, and how to get the policy's env; ``allow_mismatch`` warns instead
            (a size that differs always raises: the policy cannot read the observation).
    """
    spec, theirs = getattr(policy, "spec", None), env_spec(env)
    what = f"env {env_id}"
    if isinstance(spec, PolicySpec) and theirs is not None:
        check_match(spec.differences(theirs), what, REMEDY, allow_mismatch)
    if env.observation_space.shape != (policy.observation_size,):
        raise PolicyMismatchError(
            f"policy expects {policy.observation_size} observation values; {env_id} gives "
            f"{env.observation_space.shape}. {REMEDY}"
        )
