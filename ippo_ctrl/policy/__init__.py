"""The runtime policy: the trained actor in numpy (:class:`Policy`), its observation
(:mod:`~ippo_ctrl.policy.features`) and its clearance layer (:mod:`~ippo_ctrl.policy.clearance`).
Needs neither torch nor a simulator."""

from ippo_ctrl.policy.policy import Policy

__all__ = ["Policy"]
