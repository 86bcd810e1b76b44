"""A trained actor as a deployable policy folder: its arrays and ``config.json`` contents, written by the one
writer of the format (:func:`ippo_ctrl.policy.folder.write`) and read by :class:`ippo_ctrl.policy.policy.Policy`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ippo_ctrl.policy import folder as policy_folder
from ippo_ctrl.policy.spec import PolicySpec

if TYPE_CHECKING:
    from ippo_ctrl.policy.clearance import ClearanceLayer
    from ippo_ctrl.training.rl.config import TrainConfig
    from ippo_ctrl.training.rl.networks import Actor
    from ippo_ctrl.training.rl.normalization import ObservationNormalizer


def policy_arrays(actor: Actor, obs_norm: ObservationNormalizer | None) -> dict[str, np.ndarray]:
    """``weights.npz``'s arrays: the actor's affine layers (``w{i}``, ``b{i}``), the observation statistics
    (zero mean and unit variance when ``obs_norm`` is None: no normalisation) and ``log_std``, in float64."""
    linears = actor.linear_layers()
    arrays: dict[str, np.ndarray] = {}
    for i, layer in enumerate(linears):
        arrays[f"w{i}"] = layer.weight.detach().double().numpy()
        arrays[f"b{i}"] = layer.bias.detach().double().numpy()
    size = int(linears[0].weight.shape[1])
    if obs_norm is not None:
        arrays["obs_mean"] = obs_norm.stats.mean.copy()
        arrays["obs_var"] = obs_norm.stats.var.copy()
    else:
        arrays["obs_mean"], arrays["obs_var"] = np.zeros(size), np.ones(size)
    arrays["log_std"] = actor.log_std.detach().double().numpy()
    return arrays


def policy_meta(
    config: TrainConfig,
    actor: Actor,
    obs_norm: ObservationNormalizer,
    action_low: np.ndarray,
    action_high: np.ndarray,
    steps: int,
    clearance_layer: ClearanceLayer | None = None,
) -> dict[str, Any]:
    """``config.json``'s contents for the actor trained by ``config`` after ``steps`` env steps, with its spec
    (:class:`~ippo_ctrl.policy.spec.PolicySpec` of the run's env settings) and, for a run whose env applied a
    clearance layer to every step, that layer (the policy applies it from now on)."""
    linears = actor.linear_layers()
    observation_size = int(linears[0].weight.shape[1])
    meta: dict[str, Any] = {
        "format": policy_folder.FORMAT_VERSION,
        "env_id": config.env_id,
        "env_kwargs": config.env_kwargs,
        "observation_size": observation_size,
        "action_size": int(linears[-1].weight.shape[0]),
        "action_max": float(actor.action_max),
        "action_low": np.asarray(action_low).tolist(),
        "action_high": np.asarray(action_high).tolist(),
        "obs_clip": obs_norm.clip if config.norm_obs else None,
        "obs_epsilon": obs_norm.epsilon,
        "layers": len(linears),
        "steps": int(steps),
        **PolicySpec.from_settings(config.env_kwargs, observation_size).to_dict(),
        "train_config": config.to_dict(),
    }
    if clearance_layer is not None:
        meta["clearance_layer"] = clearance_layer.to_dict()
    return meta


def export_policy(
    folder: Path,
    config: TrainConfig,
    actor: Actor,
    obs_norm: ObservationNormalizer,
    action_low: np.ndarray,
    action_high: np.ndarray,
    steps: int,
    clearance_layer: ClearanceLayer | None = None,
) -> Path:
    """Write the policy folder of a trained actor (:func:`policy_arrays`, :func:`policy_meta`) to ``folder``."""
    arrays = policy_arrays(actor, obs_norm if config.norm_obs else None)
    meta = policy_meta(config, actor, obs_norm, action_low, action_high, steps, clearance_layer)
    return policy_folder.write(folder, arrays, meta)
