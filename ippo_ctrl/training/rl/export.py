"""Write a trained actor as a deployable policy folder (read by :class:`ippo_ctrl.policy.policy.Policy`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ippo_ctrl.policy.policy import FORMAT_VERSION

if TYPE_CHECKING:
    from ippo_ctrl.training.rl.trainer import Trainer


def export_policy(trainer: Trainer, folder: Path) -> Path:
    """Save the actor's weights, the observation statistics and the config to ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cfg = trainer.config
    linears = trainer.actor.linear_layers()
    arrays: dict[str, np.ndarray] = {}
    for i, layer in enumerate(linears):
        arrays[f"w{i}"] = layer.weight.detach().double().numpy()
        arrays[f"b{i}"] = layer.bias.detach().double().numpy()
    size = trainer.observation_size
    if cfg.norm_obs:
        arrays["obs_mean"] = trainer.obs_norm.stats.mean.copy()
        arrays["obs_var"] = trainer.obs_norm.stats.var.copy()
    else:
        arrays["obs_mean"], arrays["obs_var"] = np.zeros(size), np.ones(size)
    arrays["log_std"] = trainer.actor.log_std.detach().double().numpy()
    np.savez(folder / "weights.npz", **arrays)
    meta = {
        "format": FORMAT_VERSION,
        "env_id": cfg.env_id,
        "env_kwargs": cfg.env_kwargs,
        "observation_size": size,
        "action_size": trainer.action_size,
        "action_max": float(trainer.actor.action_max),
        "action_low": trainer.action_low.tolist(),
        "action_high": trainer.action_high.tolist(),
        "obs_clip": trainer.obs_norm.clip if cfg.norm_obs else None,
        "obs_epsilon": trainer.obs_norm.epsilon,
        "layers": len(linears),
        "steps": trainer.global_step,
        "train_config": cfg.to_dict(),
    }
    layer = trainer.clearance_layer
    if layer is not None:  # the env applied it to every training step: the policy applies it from now on
        meta["clearance_layer"] = layer.to_dict()
    (folder / "config.json").write_text(json.dumps(meta, indent=2) + "\n")
    return folder
