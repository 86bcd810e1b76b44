"""Simulation: the only part of ippo-ctrl that imports pybullet or mujoco (see ARCHITECTURE.md, "Import rules").

Importing this package imports pybullet. Nothing outside ``ippo_ctrl/sim/`` (and the training envs built on
it) may import it, so the controller and the safety layer run where no simulator is installed. MuJoCo (the
``sim2sim`` extra) is imported only when :class:`MuJoCoSim` or :class:`MuJoCoSimConfig` is first used.
"""

from typing import Any

from ippo_ctrl.sim.pybullet_sim import Clearances, Contacts, PyBulletSim, SimConfig, SimError

__all__ = ["Clearances", "Contacts", "MuJoCoSim", "MuJoCoSimConfig", "PyBulletSim", "SimConfig", "SimError"]

_MUJOCO = ("MuJoCoSim", "MuJoCoSimConfig")


def __getattr__(name: str) -> Any:
    """Import :mod:`ippo_ctrl.sim.mujoco_sim` (and mujoco) on first use of its names."""
    if name in _MUJOCO:
        from ippo_ctrl.sim import mujoco_sim

        return getattr(mujoco_sim, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
