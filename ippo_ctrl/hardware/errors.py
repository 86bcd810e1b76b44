"""Errors of the hardware layer, all under the library's root :class:`~ippo_ctrl.exceptions.IppoCtrlError`.

A backend raises these from :meth:`~ippo_ctrl.hardware.Backend.read_state`, :meth:`~ippo_ctrl.hardware.Backend.send`
and :meth:`~ippo_ctrl.hardware.Backend.stop`; :class:`~ippo_ctrl.hardware.ControlLoop` catches them (and any
other exception), commands a stop and reports them in its :class:`~ippo_ctrl.hardware.LoopResult`.
"""

from __future__ import annotations

from ippo_ctrl.exceptions import IppoCtrlError


class BackendError(IppoCtrlError, RuntimeError):
    """The robot (or its link) refused or failed a request: a malformed command, a rejected move, a fault."""


class ConnectionLostError(BackendError):
    """The link to the robot is down (socket closed, bus off, heartbeat lost); nothing reaches the arm."""


class ProtectiveStopError(BackendError):
    """The robot reports a protective stop: it has halted on its own and accepts no motion until unlocked."""
