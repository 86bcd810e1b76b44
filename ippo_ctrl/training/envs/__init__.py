"""Gymnasium environments of the paper's task, registered with Gymnasium when this package is imported (and,
through :mod:`ippo_ctrl._gymnasium`, as soon as Gymnasium itself is imported after ``import ippo_ctrl``):

* ``ippo_ctrl/UR5eReach-v0``: :class:`UR5eReachEnv`, no obstacles, 16-value observation;
* ``ippo_ctrl/UR5eReachObstacles-v0``: :class:`UR5eReachObstacles`, three obstacles, 19 values.

``gymnasium.make(id, **settings)`` takes the settings of :class:`ReachConfig` (``mode``, ``action_mode``,
``reward``, ...) and ``render_mode`` / ``render_size``; :func:`make_vector_env` steps many copies in a few
processes (:class:`BatchedVectorEnv`). The training devices (``projection_m``, ``focus_targets``) live in
:mod:`ippo_ctrl.training.envs.devices`.

This package's own import is light: the env classes (which need pybullet for the physics mode) load on first
use, so ``import ippo_ctrl`` and ``import ippo_ctrl.policy.features`` never pull in a simulator.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "UR5eReachEnv": "ippo_ctrl.training.envs.reach",
    "UR5eReachObstacles": "ippo_ctrl.training.envs.reach",
    "ReachConfig": "ippo_ctrl.training.envs.config",
    "make_vector_env": "ippo_ctrl.training.envs.vector",
    "BatchedVectorEnv": "ippo_ctrl.training.envs.vector",
}

__all__ = [*sorted(_LAZY), "ENV_IDS", "register_envs"]

#: Registered ids and their entry points (strings: registering imports neither the env module nor pybullet).
ENV_IDS: dict[str, str] = {
    "ippo_ctrl/UR5eReach-v0": "ippo_ctrl.training.envs.reach:UR5eReachEnv",
    "ippo_ctrl/UR5eReachObstacles-v0": "ippo_ctrl.training.envs.reach:UR5eReachObstacles",
}


def register_envs() -> None:
    """Register :data:`ENV_IDS` with Gymnasium (idempotent; nothing to do without Gymnasium, the ``train``
    extra: the modules of this package that do not make envs still import)."""
    try:
        import gymnasium
    except ImportError:
        return

    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            # Truncation after 100 steps is the env's own (``episode_steps``): it holds when the class is
            # used directly too, and gymnasium.make(..., max_episode_steps=n) can still shorten it.
            gymnasium.register(id=env_id, entry_point=entry_point)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


register_envs()
