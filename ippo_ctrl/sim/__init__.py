"""Simulation: the only part of ippo-ctrl that imports pybullet (see DESIGN.md, "Import rules").

Importing this package imports pybullet. Nothing outside ``ippo_ctrl/sim/`` (and the training envs built on
it) may import it, so the controller and the safety layer run where no simulator is installed.
"""

from ippo_ctrl.sim.pybullet_sim import Clearances, Contacts, PyBulletSim, SimConfig, SimError

__all__ = ["Clearances", "Contacts", "PyBulletSim", "SimConfig", "SimError"]
