"""The runtime policy: the trained actor in numpy (:class:`Policy`), its folder format
(:mod:`~ippo_ctrl.policy.folder`), its observation and action spec (:class:`PolicySpec`,
:mod:`~ippo_ctrl.policy.spec`), its observation (:mod:`~ippo_ctrl.policy.features`), its action mapping
(:mod:`~ippo_ctrl.policy.action`) and its clearance layer (:mod:`~ippo_ctrl.policy.clearance`).
Needs neither torch nor a simulator."""

from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.policy.spec import ObservationSpec, PolicyMismatchError, PolicySpec

__all__ = ["ObservationSpec", "Policy", "PolicyMismatchError", "PolicySpec"]
