"""Hardware: the only part of ippo-ctrl that talks to robots (see ARCHITECTURE.md, "Import rules").

* :class:`Backend`: the interface every robot implements (connect, read_state, send, stop, close, health);
* :class:`MockBackend`: an in-memory arm with tracking lag, latency, noise, dropped packets and faults;
* :class:`PyBulletBackend`: PyBullet physics at the control period (pybullet imported on connect);
* :class:`URRTDEBackend`: a UR e-Series arm over RTDE through ``ur-rtde`` (imported on connect);
* :class:`CANBackend`: CiA 402 drives in cyclic synchronous position over CANopen through ``python-can``
  (imported on connect); the wire constants in :mod:`ippo_ctrl.hardware.cia402`;
* :class:`ControlLoop`: the fixed-rate loop (deadlines, stale-state watchdog, continuity guard, a stop on
  every way out) and its :class:`LoopResult`.

The controller and the safety layer never import this package; it imports the controller. Importing it needs
no simulator.
"""

from ippo_ctrl.hardware.backend import FAULT_FLAGS, Backend, BackendHealth, brake_step
from ippo_ctrl.hardware.can_backend import CANBackend
from ippo_ctrl.hardware.clock import Clock, RealClock, SimulatedClock
from ippo_ctrl.hardware.errors import BackendError, ConnectionLostError, ProtectiveStopError
from ippo_ctrl.hardware.guard import CommandGuard
from ippo_ctrl.hardware.loop import (
    NORMAL_OUTCOMES,
    OUTCOMES,
    ControlLoop,
    LoopConfig,
    LoopCycle,
    LoopResult,
    LoopSeries,
    LoopStats,
    Percentiles,
)
from ippo_ctrl.hardware.mock import FAULT_KINDS, Fault, MockBackend, MockConfig
from ippo_ctrl.hardware.pybullet_backend import PyBulletBackend
from ippo_ctrl.hardware.ur_rtde_backend import EmergencyStopError, ServoConfig, URRTDEBackend

__all__ = [
    "FAULT_FLAGS",
    "FAULT_KINDS",
    "NORMAL_OUTCOMES",
    "OUTCOMES",
    "Backend",
    "BackendError",
    "BackendHealth",
    "CANBackend",
    "Clock",
    "CommandGuard",
    "ConnectionLostError",
    "ControlLoop",
    "EmergencyStopError",
    "Fault",
    "LoopConfig",
    "LoopCycle",
    "LoopResult",
    "LoopSeries",
    "LoopStats",
    "MockBackend",
    "MockConfig",
    "Percentiles",
    "ProtectiveStopError",
    "PyBulletBackend",
    "RealClock",
    "ServoConfig",
    "SimulatedClock",
    "URRTDEBackend",
    "brake_step",
]
