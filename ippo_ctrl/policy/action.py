"""The action mapping: how a policy's action becomes a joint target [rad]. The training env and the Controller
both call :meth:`ActionSpec.joint_target`; nothing else maps actions.

* ``"delta"`` (default): ``a`` in [-1, 1]^nq, the joint increment ``max_delta_rad * a`` from the joint
  positions ``q`` (at most 0.1 rad per 50 ms step: 2 rad/s, within the UR5e's 3.14 rad/s).
* ``"absolute"`` (the paper's reading, ``a_max = 3.14``): ``a`` in [-a_max, a_max]^nq is the joint target
  itself, approached at the joints' speed limit: at most ``v_max dt_s`` per step.

The action is clipped to its bounds first, the joint target to ``[lower, upper]`` last.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ippo_ctrl.exceptions import ConfigurationError

ACTION_MODES = ("delta", "absolute")


@dataclass(frozen=True)
class ActionSpec:
    """What a policy's action means.

    Attributes:
        mode: ``"delta"`` (bounded joint increments) or ``"absolute"`` (joint targets).
        max_delta_rad: Largest joint increment per step in delta mode [rad]; the paper's env uses 0.1.
        a_max_rad: Bound of the absolute joint targets [rad] (paper: 3.14).
        dt_s: Duration of one policy step [s] (20 Hz: 0.05).
    """

    mode: str = "delta"
    max_delta_rad: float = 0.1
    a_max_rad: float = 3.14
    dt_s: float = 0.05

    def __post_init__(self) -> None:
        if self.mode not in ACTION_MODES:
            raise ConfigurationError(f"action mode must be one of {', '.join(ACTION_MODES)}. Got: {self.mode!r}")
        for name in ("max_delta_rad", "a_max_rad", "dt_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ConfigurationError(f"ActionSpec.{name} must be a finite number > 0. Got: {value!r}")

    @classmethod
    def from_settings(cls, settings: dict[str, Any]) -> ActionSpec:
        """The spec of an env's settings (``action_mode``, ``max_delta_rad``, ``a_max_rad``, ``dt_s``; defaults
        for the ones missing)."""
        default = cls()
        return cls(
            mode=str(settings.get("action_mode", default.mode)),
            max_delta_rad=float(settings.get("max_delta_rad", default.max_delta_rad)),
            a_max_rad=float(settings.get("a_max_rad", default.a_max_rad)),
            dt_s=float(settings.get("dt_s", default.dt_s)),
        )

    @property
    def bound(self) -> float:
        """The action bound: each value lies in ``[-bound, bound]`` (1 for delta, ``a_max_rad`` for absolute)."""
        return 1.0 if self.mode == "delta" else self.a_max_rad

    def joint_target(
        self,
        q: np.ndarray,
        action: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        velocity: np.ndarray | None = None,
    ) -> np.ndarray:
        """The joint target [rad] of ``action`` at joint positions ``q`` [rad].

        Args:
            q: Joint positions, shape (nq,) or (n, nq) for n at once (row by row the same values).
            action: The action, the shape of ``q``; clipped to ``[-bound, bound]``.
            lower, upper: The joint target's range [rad], shape (nq,).
            velocity: Joint speed limits [rad/s], shape (nq,): the absolute mode's step is ``velocity dt_s``
                (the delta mode does not use it).
        """
        bound = self.bound
        a = np.minimum(np.maximum(action, -bound), bound)
        if self.mode == "delta":
            dq = self.max_delta_rad * a
        else:
            if velocity is None:
                raise ConfigurationError("ActionSpec.joint_target: the absolute mode needs the joint speed limits")
            step_limit = velocity * self.dt_s
            dq = np.minimum(np.maximum(a - q, -step_limit), step_limit)
        return np.minimum(np.maximum(q + dq, lower), upper)
