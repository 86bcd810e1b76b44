"""A simulated UR e-Series controller on loopback: RTDE (30004), a minimal dashboard (29999) and the script port
(30003), on which ur-rtde's control script is accepted and emulated.

It speaks enough of RTDE protocol version 2 that the unmodified ``ur-rtde`` 1.6.5 interfaces connect:
``rtde_receive.RTDEReceiveInterface`` and ``rtde_control.RTDEControlInterface`` (which uploads its URScript and
drives the arm through RTDE registers):

* header: big-endian ``uint16 size`` (header included) + ``uint8 type``;
* ``'V'`` request protocol version (``uint16``) -> ``'V'`` ``uint8 accepted`` (versions 1 and 2);
* ``'v'`` get URControl version -> ``'v'`` four ``uint32`` (major, minor, bugfix, build);
* ``'O'`` setup outputs (v2: ``double frequency`` [Hz] + comma-separated names) -> ``'O'`` ``uint8 recipe id``
  + comma-separated types, each field answered with its real RTDE type (:data:`RTDE_OUTPUT_TYPES`, and the
  ``*_register_N`` patterns), ``NOT_FOUND`` for names the controller does not know (as a real one does);
* ``'I'`` setup inputs -> ``'I'`` ``uint8 recipe id`` + types (values sent in ``'U'`` packages are kept in
  :attr:`URSimulator.inputs`); recipe ids count from 1 per connection, separately for inputs and outputs
  (ur-rtde's control interface sends its input packages with ids 1-19 fixed);
* ``'S'`` start / ``'P'`` pause -> ``uint8 accepted``; after a start, ``'U'`` output packages (``uint8 recipe id``
  + the fields, big-endian) at the recipe's frequency (at most :attr:`URSimulator.max_frequency_hz`).

The script port: URScript text is read until a complete top-level program (``def name():`` ... ``end``) has
arrived, which then replaces the running program (:meth:`URSimulator.run_program`; the text is kept in
:attr:`URSimulator.last_script`). URScript is not interpreted: ur-rtde's ``rtde_control`` program is recognised
by its name and emulated by :class:`ControlScript` (the register handshake, servoJ, speedJ, servoStop,
speedStop, stopJ/stopL, setWatchdog and its watchdog, stopScript, and a few commands without motion); any other
program is kept but not run. While a program runs, ``robot_status_bits`` has bit 1 (program running) and
``runtime_state`` is PLAYING (2); the dashboard's ``running``/``programState`` agree, and its ``stop`` ends it.

The arm: joint positions and velocities come from a :class:`StateSource` sampled at the package's timestamp
(the controller's uptime [s] since :meth:`URSimulator.start`). The default :class:`ServoArm` starts at rest at
``q0``, moves at constant velocity after :meth:`URSimulator.set_state`, and is moved by the emulated script
(servo tracking with a first-order lag, speed ramps, decelerating stops; joint speed limit checked: a violation
is a protective stop). ``target_q``/``target_qd`` mirror the actual ones; Cartesian fields, currents and the
like are zeros.

Fault injection (thread-safe, takes effect at the next package):

* :meth:`~URSimulator.protective_stop`, :meth:`~URSimulator.emergency_stop`, :meth:`~URSimulator.clear_faults`,
  or any :meth:`~URSimulator.set_safety_status_bits` (bit numbers in :data:`SAFETY_BIT`); the arm is held
  where it is while stopped and the running program is aborted (a new one is refused until the stop is
  cleared); ``safety_mode``/``safety_status``/``robot_mode``/``runtime_state`` follow;
* :meth:`~URSimulator.stall`: stop sending output packages while the sockets stay open (inputs are still
  processed, the program keeps running);
* :meth:`~URSimulator.drop_connections`: close every client socket now; ``refuse=True`` also closes every
  new connection as soon as it is accepted (until :meth:`~URSimulator.accept_connections`). The program keeps
  running (as on a UR; an RTDE watchdog set with setWatchdog stops it), so the arm comes to rest on the last
  servo target.

The dashboard answers ``robotmode``, ``safetystatus``, ``safetymode``, ``programState``, ``running``,
``is in remote control``, ``PolyscopeVersion``, ``get serial number``, ``get robot model``, ``unlock protective
stop`` (clears a protective stop, as on a real robot), ``close safety popup``, ``popup ...``, ``close popup``,
``power on``/``brake release``/``power off``, ``stop``, ``quit``; anything else gets ``could not understand:
'...'``.

Not simulated: URScript itself (only ur-rtde's control script, emulated), the primary/secondary interfaces
(30001/30002) and the real-time state stream of 30003 (nothing is sent back on the script port), the ~10 s
disconnect of a client that does not read. ``hil/README.md`` lists precisely what the emulation covers.

In-process use with ``ur-rtde``: its constructors hold the GIL (they are pybind11 calls that do not release
it), so an :class:`URSimulator` in the same process never gets to answer and the client hangs. Run it in a
child process with :class:`URSimProcess` (same fault-injection methods, over a pipe), or as ``python -m
hil.ur_sim``. ``ur-rtde`` 1.6.5 dials fixed ports (RTDE 30004, dashboard 29999, script 30003); to run several
simulators side by side, give each its own loopback address (any of 127.0.0.0/8 on Linux).

Threading: one thread accepts per port; each RTDE client gets a reader thread and, once started, a sender
thread; each dashboard and script-port client a thread; one controller thread runs every 2 ms (the arm's
speed check, the script's blocking commands and watchdog). All threads are daemons and end on
:meth:`URSimulator.close`.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import multiprocessing
import re
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Protocol

import numpy as np

# -- RTDE wire format -------------------------------------------------------------------------------------------

RTDE_REQUEST_PROTOCOL_VERSION = 86  # 'V'
RTDE_GET_URCONTROL_VERSION = 118  # 'v'
RTDE_TEXT_MESSAGE = 77  # 'M'
RTDE_DATA_PACKAGE = 85  # 'U'
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # 'O'
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = 73  # 'I'
RTDE_CONTROL_PACKAGE_START = 83  # 'S'
RTDE_CONTROL_PACKAGE_PAUSE = 80  # 'P'

HEADER = struct.Struct(">HB")

#: struct format (big-endian, no prefix) of each RTDE data type.
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_V6 = "VECTOR6D"
_V3 = "VECTOR3D"

#: Output fields a UR e-Series controller (software 5.x) knows, with their RTDE types (UR's RTDE guide). The
#: ``output_/input_ {bit,int,double}_register_N`` fields are matched by :func:`rtde_type`.
RTDE_OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": _V6,
    "target_qd": _V6,
    "target_qdd": _V6,
    "target_current": _V6,
    "target_moment": _V6,
    "actual_q": _V6,
    "actual_qd": _V6,
    "actual_current": _V6,
    "actual_current_window": _V6,
    "joint_control_output": _V6,
    "actual_TCP_pose": _V6,
    "actual_TCP_speed": _V6,
    "actual_TCP_force": _V6,
    "target_TCP_pose": _V6,
    "target_TCP_speed": _V6,
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": _V6,
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": _V3,
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": _V6,
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": _V3,
    "elbow_velocity": _V3,
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE",
    "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "payload": "DOUBLE",
    "payload_cog": _V3,
    "payload_inertia": _V6,
    "script_control_line": "UINT32",
    "ft_raw_wrench": _V6,
    "joint_position_deviation_ratio": "DOUBLE",
    "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "UINT32",
    "tool_output_mode": "UINT8",
    "tool_digital_output0_mode": "UINT8",
    "tool_digital_output1_mode": "UINT8",
    "actual_current_as_torque": _V6,
    # Inputs may be read back as outputs too.
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "external_force_torque": _V6,
}

_REGISTER = re.compile(r"^(input|output)_(bit|int|double)_register_(\d+)$")
_REGISTER_TYPES = {"bit": "BOOL", "int": "INT32", "double": "DOUBLE"}
#: Register numbers a controller has (bit registers 64-127, int/double 0-47).
_REGISTER_RANGE = {"bit": range(64, 128), "int": range(48), "double": range(48)}


#: Name prefixes of the fields a client may write (input recipes).
_INPUT_PREFIXES = ("input_", "speed_slider", "standard_", "configurable_", "tool_digital_output", "external_")


def rtde_type(name: str) -> str | None:
    """The RTDE type of field ``name`` (``"DOUBLE"``, ``"VECTOR6D"``, ...), or ``None`` (``NOT_FOUND``)."""
    match = _REGISTER.match(name)
    if match:
        kind, number = match.group(2), int(match.group(3))
        return _REGISTER_TYPES[kind] if number in _REGISTER_RANGE[kind] else None
    return RTDE_OUTPUT_TYPES.get(name)


def _width(rtde: str) -> int:
    """How many values a field of RTDE type ``rtde`` has (6 for ``VECTOR6D``, 1 for ``DOUBLE``)."""
    fmt = TYPE_FORMATS[rtde]
    return int(fmt[:-1]) if len(fmt) > 1 else 1


def _zero(rtde: str) -> object:
    fmt = TYPE_FORMATS[rtde]
    n = int(fmt[:-1]) if len(fmt) > 1 else 1
    value: object = False if rtde == "BOOL" else (0.0 if fmt[-1] == "d" else 0)
    return [value] * n if n > 1 else value


# -- the simulated arm ------------------------------------------------------------------------------------------

#: Bit numbers of ``safety_status_bits`` (UR's RTDE guide).
SAFETY_BIT: dict[str, int] = {
    "normal_mode": 0,
    "reduced_mode": 1,
    "protective_stopped": 2,
    "recovery_mode": 3,
    "safeguard_stopped": 4,
    "system_emergency_stopped": 5,
    "robot_emergency_stopped": 6,
    "emergency_stopped": 7,
    "violation": 8,
    "fault": 9,
    "stopped_due_to_safety": 10,
}

#: Bits of a robot that runs normally.
SAFETY_NORMAL = 1 << SAFETY_BIT["normal_mode"]
#: Bits of a protective stop.
SAFETY_PROTECTIVE_STOP = (1 << SAFETY_BIT["protective_stopped"]) | (1 << SAFETY_BIT["stopped_due_to_safety"])
#: Bits of an emergency stop pressed on the robot (teach pendant).
SAFETY_EMERGENCY_STOP = (
    (1 << SAFETY_BIT["robot_emergency_stopped"])
    | (1 << SAFETY_BIT["emergency_stopped"])
    | (1 << SAFETY_BIT["stopped_due_to_safety"])
)

ROBOT_MODE_RUNNING = 7
JOINT_MODE_RUNNING = 253
RUNTIME_STATE_STOPPED = 1
RUNTIME_STATE_PLAYING = 2
#: ``robot_status_bits``: bit 0 power on, bit 1 program running.
ROBOT_STATUS_POWER_ON = 1
ROBOT_STATUS_PROGRAM_RUNNING = 2


def _safety_mode(bits: int) -> int:
    """The ``safety_mode`` integer (1 normal, 2 reduced, 3 protective stop, 5 safeguard stop, 6 system
    emergency stop, 7 robot emergency stop, 8 violation, 9 fault) implied by ``safety_status_bits``."""
    for bit, mode in ((9, 9), (8, 8), (6, 7), (5, 6), (7, 7), (2, 3), (4, 5), (3, 4), (1, 2)):
        if bits & (1 << bit):
            return mode
    return 1


class StateSource(Protocol):
    """Where the simulated joint state comes from (the default is :class:`IntegratorSource`)."""

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions [rad] and velocities [rad/s], shape (6,), at controller time ``t_s`` [s]."""
        ...

    def set_state(self, q: np.ndarray, qd: np.ndarray, t_s: float) -> None:
        """From controller time ``t_s`` [s] on, the arm is at ``q`` [rad] moving at ``qd`` [rad/s]."""
        ...


class IntegratorSource:
    """A constant-velocity integrator: ``q(t) = q_s + qd_s (t - t_s)`` after ``set_state(q_s, qd_s, t_s)``.

    Starts at rest at ``q0`` [rad]. Exact (no accumulated steps): with ``qd = 0`` every sample is ``q_s`` to the bit.
    """

    def __init__(self, q0: Iterable[float]) -> None:
        self._lock = threading.Lock()
        q = np.array(list(q0), dtype=float)
        self._q, self._qd, self._t = q, np.zeros_like(q), 0.0

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """See :meth:`StateSource.sample`."""
        with self._lock:
            q, qd, t0 = self._q, self._qd, self._t
        if not np.any(qd):
            return q.copy(), qd.copy()
        return q + qd * (t_s - t0), qd.copy()

    def set_state(self, q: np.ndarray, qd: np.ndarray, t_s: float) -> None:
        """See :meth:`StateSource.set_state`."""
        with self._lock:
            self._q, self._qd, self._t = np.array(q, dtype=float), np.array(qd, dtype=float), float(t_s)


def _vector6(values: Iterable[float], what: str) -> np.ndarray:
    v = np.array(list(values), dtype=float)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be 6 finite values. Got: {v.tolist()}")
    return v


# -- the arm as the control script drives it ---------------------------------------------------------------------

#: The controller's cycle [s] (e-Series: 500 Hz); the servo, speed and stop dynamics are stepped at it.
CONTROL_PERIOD_S = 0.002
#: UR5e joint speed limit [rad/s] on every joint (180 deg/s).
JOINT_SPEED_LIMIT_RAD_S = math.pi
#: How far [rad/s] past the limit a commanded joint speed may go before it is a protective stop (UR's joint-speed
#: safety tolerance, 1.15 deg/s).
JOINT_SPEED_TOLERANCE_RAD_S = math.radians(1.15)
#: Deceleration [rad/s^2] of the leading joint when a program ends or is stopped while the arm moves.
PROGRAM_STOP_DECELERATION_RAD_S2 = 4.0


def servo_time_constant(lookahead_time_s: float, gain: float) -> float:
    """The first-order lag [s] with which :class:`ServoArm` tracks a ``servoj`` reference: ``lookahead / (0.03
    gain)``, i.e. ``1 / gain`` at the shortest lookahead (0.03 s) and proportionally longer with more lookahead
    (0.1 s, 300: 11 ms; 0.03 s, 2000: 0.5 ms; 0.2 s, 100: 67 ms). A model, not identified on a real UR."""
    return lookahead_time_s / (0.03 * gain)


class ServoArm:
    """The simulated arm, moved by the emulated control script (and by :meth:`set_state` for tests).

    Modes (see ``hil/README.md`` for what this models and what it does not):

    * ``free``: constant velocity, exact (``q = q_s + qd_s (t - t_s)``), what :meth:`set_state` sets; at rest
      by default. No speed limit is checked (a test may inject any state).
    * ``servo`` (:meth:`servo`, ``servoj``): every streamed target is reached over its time ``t``: the
      *reference* moves linearly from where it was to the new target during ``t`` and then holds (a target
      that comes late makes the arm slow down, as on a UR); the arm follows the reference with a first-order
      lag of :func:`servo_time_constant` ``(lookahead_time, gain)``, stepped every :data:`CONTROL_PERIOD_S`.
      Without new targets the arm comes to rest at the last one.
    * ``speed`` (:meth:`speed`, ``speedj``): each joint's velocity ramps linearly to its target, the leading
      joint at the given acceleration, the others scaled so all arrive together.
    * ``stop`` (:meth:`stop`, ``stopj``/``stopl``/``servoStop``/``speedStop``): every joint decelerates
      linearly to rest, the leading one at the given deceleration, all arriving together; exact.

    In the commanded modes (servo, speed) the joint speed is checked against ``speed_limit_rad_s`` plus
    :data:`JOINT_SPEED_TOLERANCE_RAD_S`: the first step beyond it is recorded in :attr:`violation` (the
    simulator turns it into a protective stop).
    :attr:`peak_speed_rad_s` keeps the largest joint speed of the commanded modes.

    Args:
        q0: Start joint positions [rad], shape (6,) (at rest).
        period_s: Step of the servo and speed dynamics [s].
        speed_limit_rad_s: Joint speed limit [rad/s] of the commanded modes.
    """

    def __init__(
        self,
        q0: Iterable[float],
        period_s: float = CONTROL_PERIOD_S,
        speed_limit_rad_s: float = JOINT_SPEED_LIMIT_RAD_S,
    ) -> None:
        self._lock = threading.RLock()
        self.period_s = float(period_s)
        self.speed_limit_rad_s = float(speed_limit_rad_s)
        q = np.array(list(q0), dtype=float)
        self._q, self._qd, self._t = q, np.zeros_like(q), 0.0
        self.mode = "free"
        self._ref_from = self._ref_to = q.copy()
        self._ref_t0, self._ref_duration, self._tau = 0.0, self.period_s, self.period_s
        self._speed_target = np.zeros_like(q)
        self._speed_rate = np.zeros_like(q)
        self._stop_q0, self._stop_qd0, self._stop_t0, self._stop_duration = q.copy(), np.zeros_like(q), 0.0, 0.0
        #: Largest joint speed [rad/s] reached in the servo and speed modes.
        self.peak_speed_rad_s = 0.0
        #: The first speed-limit violation of a commanded mode ('' if none), e.g. ``"joint 2 at 3.3 rad/s"``.
        self.violation = ""

    # -- StateSource --------------------------------------------------------------------------------------------

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions [rad] and velocities [rad/s] at controller time ``t_s`` [s] (in the stepped modes,
        at the last step at or before it)."""
        with self._lock:
            self._advance(t_s)
            if self.mode == "free" and np.any(self._qd):
                return self._q + self._qd * (t_s - self._t), self._qd.copy()
            return self._q.copy(), self._qd.copy()

    def set_state(self, q: np.ndarray, qd: np.ndarray, t_s: float) -> None:
        """From ``t_s`` [s] on, move freely at constant velocity ``qd`` [rad/s] from ``q`` [rad] (any commanded
        motion is dropped)."""
        with self._lock:
            self._q, self._qd, self._t = np.array(q, dtype=float), np.array(qd, dtype=float), float(t_s)
            self.mode = "free"

    # -- commands (each takes effect at controller time now_s) ---------------------------------------------------

    def servo(self, target: np.ndarray, time_s: float, lookahead_time_s: float, gain: float, now_s: float) -> None:
        """Stream one ``servoj`` target [rad]: reached over ``time_s`` [s], tracked with the lag of
        :func:`servo_time_constant` (see the class docs)."""
        with self._lock:
            self._advance(now_s)
            self._anchor(now_s)
            if self.mode == "servo":
                start = self._reference(self._t)
            else:
                start = self._q.copy()
                self.mode = "servo"
            self._ref_from, self._ref_to = start, np.array(target, dtype=float)
            self._ref_t0, self._ref_duration = self._t, max(float(time_s), self.period_s)
            self._tau = servo_time_constant(lookahead_time_s, gain)

    def speed(self, qd_target: np.ndarray, acceleration: float, now_s: float) -> None:
        """``speedj``: ramp the joint velocities to ``qd_target`` [rad/s], the leading joint at ``acceleration``
        [rad/s^2]."""
        with self._lock:
            self._advance(now_s)
            self._anchor(now_s)
            target = np.array(qd_target, dtype=float)
            delta = np.abs(target - self._qd)
            lead = float(np.max(delta))
            self._speed_target = target
            self._speed_rate = np.full(6, float(acceleration)) if lead == 0 else acceleration * delta / lead
            self.mode = "speed"

    def stop(self, deceleration: float, now_s: float) -> float:
        """Decelerate to rest, the leading joint at ``deceleration`` [rad/s^2]; returns when [s] it is at rest."""
        with self._lock:
            self._advance(now_s)
            self._anchor(now_s)
            lead = float(np.max(np.abs(self._qd)))
            if lead == 0.0 or deceleration <= 0:
                self._qd = np.zeros(6)
                self.mode = "free"
                return self._t
            self._stop_q0, self._stop_qd0, self._stop_t0 = self._q.copy(), self._qd.copy(), self._t
            self._stop_duration = lead / float(deceleration)
            self.mode = "stop"
            return self._t + self._stop_duration

    def at_rest(self, now_s: float) -> bool:
        """Whether the arm is at rest (and stays so) at ``now_s`` [s]."""
        with self._lock:
            self._advance(now_s)
            return self.mode == "free" and not np.any(self._qd)

    def take_violation(self) -> str:
        """The recorded speed-limit violation ('' if none), cleared."""
        with self._lock:
            violation, self.violation = self.violation, ""
            return violation

    def reset_peak(self) -> None:
        """Forget :attr:`peak_speed_rad_s` (and a recorded violation)."""
        with self._lock:
            self.peak_speed_rad_s, self.violation = 0.0, ""

    # -- dynamics -----------------------------------------------------------------------------------------------

    def _anchor(self, now_s: float) -> None:
        """In free mode, move the exact state's anchor to ``now_s`` (a mode change starts from there)."""
        if self.mode == "free":
            self._q = self._q + self._qd * (now_s - self._t)
            self._t = float(now_s)

    def _reference(self, t_s: float) -> np.ndarray:
        frac = min(1.0, max(0.0, (t_s - self._ref_t0) / self._ref_duration))
        return self._ref_from + (self._ref_to - self._ref_from) * frac

    def _advance(self, t_s: float) -> None:
        if self.mode == "stop":
            self._advance_stop(t_s)
        dt = self.period_s
        while self.mode in ("servo", "speed") and self._t + dt <= t_s + 1e-12:
            q, qd = self._q, self._qd
            if self.mode == "servo":
                ref = self._reference(self._t + dt)
                q_new = ref + (q - ref) * math.exp(-dt / self._tau)
                held = self._t + dt >= self._ref_t0 + self._ref_duration
                if held and float(np.max(np.abs(q_new - ref))) < 1e-10:
                    q_new = ref.copy()  # converged on a held target: exactly at rest
                qd_new = (q_new - q) / dt
            else:
                step = np.clip(self._speed_target - qd, -self._speed_rate * dt, self._speed_rate * dt)
                qd_new = qd + step
                q_new = q + 0.5 * (qd + qd_new) * dt
            self._q, self._qd, self._t = q_new, qd_new, self._t + dt
            self._check_speed()

    def _advance_stop(self, t_s: float) -> None:
        duration = self._stop_duration
        s = min(max(t_s - self._stop_t0, 0.0), duration)
        self._q = self._stop_q0 + self._stop_qd0 * (s - s * s / (2.0 * duration))
        self._qd = self._stop_qd0 * (1.0 - s / duration)
        self._t = self._stop_t0 + s
        if s >= duration:
            self._qd = np.zeros(6)
            self.mode = "free"

    def _check_speed(self) -> None:
        speed = float(np.max(np.abs(self._qd)))
        self.peak_speed_rad_s = max(self.peak_speed_rad_s, speed)
        if speed > self.speed_limit_rad_s + JOINT_SPEED_TOLERANCE_RAD_S and not self.violation:
            joint = int(np.argmax(np.abs(self._qd)))
            self.violation = (
                f"joint {joint} at {speed:.3f} rad/s exceeds the joint speed limit {self.speed_limit_rad_s:.3f} rad/s"
            )


# -- ur-rtde's control script, emulated --------------------------------------------------------------------------

#: Values of ``output_int_register_0`` (+ offset) that the control script writes: ready for a command, done.
SCRIPT_READY = 1
SCRIPT_DONE = 2
#: Command codes of ur-rtde's control script (``input_int_register_0`` + offset) that are emulated.
CMD_NONE = 0
CMD_SPEEDJ = 9
CMD_SERVOJ = 11
CMD_SPEED_STOP = 15
CMD_SERVO_STOP = 16
CMD_SET_PAYLOAD = 17
CMD_FORCE_MODE_SET_DAMPING = 20
CMD_FORCE_MODE_SET_GAIN_SCALING = 21
CMD_GET_STEPTIME = 26
CMD_SET_TCP = 29
CMD_PROTECTIVE_STOP = 31
CMD_STOPL = 33
CMD_STOPJ = 34
CMD_SET_WATCHDOG = 35
CMD_IS_STEADY = 47
CMD_STOP_SCRIPT = 255
#: Names of the emulated command codes (for logs and :attr:`ControlScript.commands`).
SCRIPT_COMMANDS: dict[int, str] = {
    CMD_SPEEDJ: "speedJ",
    CMD_SERVOJ: "servoJ",
    CMD_SPEED_STOP: "speedStop",
    CMD_SERVO_STOP: "servoStop",
    CMD_SET_PAYLOAD: "setPayload",
    CMD_FORCE_MODE_SET_DAMPING: "forceModeSetDamping",
    CMD_FORCE_MODE_SET_GAIN_SCALING: "forceModeSetGainScaling",
    CMD_GET_STEPTIME: "getStepTime",
    CMD_SET_TCP: "setTcp",
    CMD_PROTECTIVE_STOP: "triggerProtectiveStop",
    CMD_STOPL: "stopL",
    CMD_STOPJ: "stopJ",
    CMD_SET_WATCHDOG: "setWatchdog",
    CMD_IS_STEADY: "isSteady",
    CMD_STOP_SCRIPT: "stopScript",
}
#: Commands the script processes every loop iteration and answers with "ready" (ur-rtde does not wait for
#: "done"); the script's list, restricted to the emulated ones.
REALTIME_COMMANDS = frozenset({CMD_SPEEDJ, CMD_SERVOJ, CMD_GET_STEPTIME})
#: Commands that move the arm (they need a :class:`ServoArm` as the simulator's source).
MOTION_COMMANDS = frozenset({CMD_SERVOJ, CMD_SPEEDJ, CMD_SERVO_STOP, CMD_SPEED_STOP, CMD_STOPJ, CMD_STOPL})
#: Commands accepted without an effect on the simulated arm (payload, TCP, force-mode tuning).
NO_EFFECT_COMMANDS = frozenset(
    {CMD_SET_PAYLOAD, CMD_FORCE_MODE_SET_DAMPING, CMD_FORCE_MODE_SET_GAIN_SCALING, CMD_SET_TCP}
)
#: The name of ur-rtde's control program (its first line is ``def rtde_control():``).
CONTROL_SCRIPT_NAME = "rtde_control"
_PROGRAM_START = re.compile(r"^def\s+(\w+)\s*\(\s*\)\s*:", re.MULTILINE)
_PROGRAM_END = re.compile(r"^end[ \t]*(?:#[^\n]*)?$", re.MULTILINE)
_INT_OFFSET = re.compile(r"# int register offset\n\s*(\d+)")
_FLOAT_OFFSET = re.compile(r"# float register offset\n\s*(\d+)")


def split_programs(text: str) -> tuple[list[tuple[str, str]], str]:
    """The complete top-level programs (``def name():`` ... ``end`` at column 0) in ``text``, as
    ``(name, program text)``, and the text after the last one (an incomplete program so far)."""
    programs: list[tuple[str, str]] = []
    rest = text
    while True:
        start = _PROGRAM_START.search(rest)
        if start is None:
            return programs, rest
        end = _PROGRAM_END.search(rest, start.end())
        if end is None:
            return programs, rest[start.start() :]
        programs.append((start.group(1), rest[start.start() : end.end()] + "\n"))
        rest = rest[end.end() :].lstrip("\n")


class ControlScript:
    """What ur-rtde's URScript (``rtde_control``) does with the RTDE registers, in Python.

    The register protocol (all numbers plus the register offset the script was uploaded with, 0 or 24):

    * the script's main loop reads the command code in ``input_int_register_0`` and answers in
      ``output_int_register_0``: ``1`` ready, ``2`` done;
    * "real-time" commands (:data:`REALTIME_COMMANDS`: servoJ, speedJ, getStepTime) are applied every loop and
      answered with ready; ur-rtde sends the next one as soon as it sees ready;
    * any other command runs once (``executing``) to its end, which may take time (a stop lasts until the arm
      is at rest), then the script writes done; it runs again only after the client has cleared the command
      register (code 0), which makes the script write ready;
    * ``255`` (stopScript) ends the script without writing done.

    Arguments come in the input double registers (servoJ: q in 0-5, speed 6, acceleration 7, ``t`` 8,
    lookahead 9, gain 10; speedJ: qd in 0-5, acceleration 6, time 7; stops: deceleration in 0, ``async`` in
    int register 1; setWatchdog: minimum frequency in 0). Invalid servo arguments and commands that are not
    emulated are runtime errors: the program stops (as a URScript runtime error stops a real program), with
    the reason in :attr:`error`.

    The script runs in the simulator: :meth:`step` is called for every input package that carries the
    command register, :meth:`tick` every controller cycle (it finishes blocking commands and runs the RTDE
    watchdog set by setWatchdog: no input package with the command register for ``1 / min_frequency`` s
    stops the program, the watchdog action ``"stop"``).
    """

    def __init__(self, sim: URSimulator, text: str) -> None:
        self.sim = sim
        self.text = text
        int_offset = _INT_OFFSET.search(text)
        float_offset = _FLOAT_OFFSET.search(text)
        self.int_offset = int(int_offset.group(1)) if int_offset else 0
        self.float_offset = int(float_offset.group(1)) if float_offset else 0
        self.running = True
        self.executing = False
        #: When [controller s] the blocking command under way ends (``None``: none).
        self.busy_until: float | None = None
        self.error = ""
        self.end_reason = ""
        #: How often each command code was processed (realtime commands once per package).
        self.commands: dict[int, int] = {}
        self.watchdog_period_s: float | None = None
        self.last_command_input_s = sim.now()

    # -- registers ----------------------------------------------------------------------------------------------

    @property
    def command_register(self) -> str:
        """The input register that carries the command code."""
        return f"input_int_register_{self.int_offset}"

    def command(self) -> int:
        """The command code in the command register now."""
        return self._in_int(0)

    def _in_int(self, k: int) -> int:
        return int(self.sim.inputs.get(f"input_int_register_{k + self.int_offset}", 0))  # type: ignore[call-overload]

    def _in_double(self, k: int) -> float:
        return float(self.sim.inputs.get(f"input_double_register_{k + self.float_offset}", 0.0))  # type: ignore[arg-type]

    def _out_int(self, k: int, value: int) -> None:
        self.sim._registers[f"output_int_register_{k + self.int_offset}"] = int(value)

    def _out_double(self, k: int, value: float) -> None:
        self.sim._registers[f"output_double_register_{k + self.float_offset}"] = float(value)

    def signal_ready(self) -> None:
        """``output_int_register_0 = 1``."""
        self._out_int(0, SCRIPT_READY)

    def signal_done(self) -> None:
        """``output_int_register_0 = 2``."""
        self._out_int(0, SCRIPT_DONE)

    # -- the main loop ------------------------------------------------------------------------------------------

    def start(self) -> None:
        """The script's start: reset the async progress register, then ready."""
        self._out_int(2, 1 << 16)  # reset_async_progress(): change count 1, no operation running
        self.signal_ready()

    def step(self, now_s: float) -> None:
        """One pass of the script's main loop over the current command register."""
        if not self.running or self.busy_until is not None:
            return
        cmd = self._in_int(0)
        if cmd in REALTIME_COMMANDS:
            self._process(cmd, now_s)
            if self.running:
                self.signal_ready()
        elif cmd == CMD_NONE:
            self.executing = False
            self.signal_ready()
        elif not self.executing:
            self.executing = True
            self._process(cmd, now_s)
            if self.running and self.busy_until is None and cmd != CMD_STOP_SCRIPT:
                self.signal_done()

    def tick(self, now_s: float) -> None:
        """Every controller cycle: finish a blocking command whose motion has ended; the RTDE watchdog."""
        if not self.running:
            return
        arm = self.sim.arm
        if self.busy_until is not None and now_s >= self.busy_until and (arm is None or arm.at_rest(now_s)):
            self.busy_until = None
            self.signal_done()
            self.step(now_s)
        period = self.watchdog_period_s
        if period is not None and now_s - self.last_command_input_s > period:
            late = now_s - self.last_command_input_s
            self.end(f"RTDE watchdog: no input on {self.command_register} for {late:.3f} s (> {period:.3f} s)")

    def end(self, reason: str, error: str = "") -> None:
        """The program ends (stopScript, a runtime error, a stop from outside): the arm comes to rest."""
        if not self.running:
            return
        self.running = False
        self.busy_until = None
        self.end_reason = reason
        self.error = self.error or error
        self.sim._say(f"control script ended: {reason}")
        arm = self.sim.arm
        if arm is not None and arm.mode in ("servo", "speed"):
            arm.stop(PROGRAM_STOP_DECELERATION_RAD_S2, self.sim.now())

    def _process(self, cmd: int, now_s: float) -> None:
        self.commands[cmd] = self.commands.get(cmd, 0) + 1
        totals = self.sim.command_counts
        totals[cmd] = totals.get(cmd, 0) + 1
        name = SCRIPT_COMMANDS.get(cmd)
        if cmd not in REALTIME_COMMANDS:
            self.sim._say(f"control script: {name or cmd}")
        arm = self.sim.arm
        if cmd in MOTION_COMMANDS:
            if arm is None:
                self.end("runtime error", f"{name}: the simulator's state source is not a ServoArm")
            else:
                self._motion(cmd, arm, now_s)
        elif cmd == CMD_SET_WATCHDOG:
            frequency = self._in_double(0)
            self.watchdog_period_s = 1.0 / frequency if math.isfinite(frequency) and frequency > 0 else None
            self.last_command_input_s = now_s
        elif cmd == CMD_GET_STEPTIME:
            self._out_double(0, CONTROL_PERIOD_S)
        elif cmd == CMD_IS_STEADY:
            self._out_int(1, int(arm is not None and arm.at_rest(now_s)))
        elif cmd == CMD_PROTECTIVE_STOP:
            self.sim.protective_stop()
        elif cmd == CMD_STOP_SCRIPT:
            self.end("stopScript")
        elif cmd not in NO_EFFECT_COMMANDS:
            self.end("runtime error", f"command {cmd} is not emulated by hil.ur_sim (see hil/README.md)")

    def _motion(self, cmd: int, arm: ServoArm, now_s: float) -> None:
        """servoJ, speedJ and the stops (see the class docs for their registers)."""
        name = SCRIPT_COMMANDS[cmd]
        if cmd == CMD_SERVOJ:
            q = np.array([self._in_double(k) for k in range(6)])
            t, lookahead, gain = self._in_double(8), self._in_double(9), self._in_double(10)
            problem = _servo_problem(q, t, lookahead, gain)
            if problem:
                self.end("runtime error", f"servoj: {problem}")
                return
            arm.servo(q, t, lookahead, gain, now_s)
        elif cmd == CMD_SPEEDJ:
            qd = np.array([self._in_double(k) for k in range(6)])
            acceleration = self._in_double(6)
            if not (np.all(np.isfinite(qd)) and math.isfinite(acceleration) and acceleration > 0):
                self.end("runtime error", f"speedj: bad arguments qd={qd.tolist()}, a={acceleration!r}")
                return
            arm.speed(qd, acceleration, now_s)
        else:
            deceleration = self._in_double(0)
            if not (math.isfinite(deceleration) and deceleration > 0):
                self.end("runtime error", f"{name}: deceleration must be > 0. Got: {deceleration!r}")
                return
            ends = arm.stop(deceleration, now_s)
            asynchronous = cmd in (CMD_STOPJ, CMD_STOPL) and self._in_int(1) == 1
            if not asynchronous:
                self.busy_until = ends


def _servo_problem(q: np.ndarray, t: float, lookahead: float, gain: float) -> str:
    """Why ``servoj(q, t, lookahead_time, gain)`` is a runtime error on a UR ('' if it is not)."""
    if not np.all(np.isfinite(q)):
        return f"q must be finite. Got: {q.tolist()}"
    if not (math.isfinite(t) and t > 0):
        return f"t must be > 0. Got: {t!r}"
    if not (math.isfinite(lookahead) and 0.03 <= lookahead <= 0.2):
        return f"lookahead_time must be in [0.03, 0.2]. Got: {lookahead!r}"
    if not (math.isfinite(gain) and 100 <= gain <= 2000):
        return f"gain must be in [100, 2000]. Got: {gain!r}"
    return ""


# -- the server -------------------------------------------------------------------------------------------------


@dataclass
class _Recipe:
    recipe_id: int
    names: list[str]
    fmt: struct.Struct
    period_s: float
    next_s: float = 0.0
    #: Per field: its name and the value sent when the simulator has none (precomputed at setup).
    fields: list[tuple[str, object]] = field(default_factory=list)
    #: Controller time [s] of the last package sent (``None`` before one, and during an injected stall).
    last_sent_s: float | None = None

    def __post_init__(self) -> None:
        self.fields = [(name, _zero(rtde_type(name) or "DOUBLE")) for name in self.names]


@dataclass
class _Client:
    sock: socket.socket
    address: tuple[str, int]
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    outputs: list[_Recipe] = field(default_factory=list)
    #: Input recipes by id: the names, the packing, and how many values each field has.
    inputs: dict[int, tuple[list[str], struct.Struct, list[int]]] = field(default_factory=dict)
    protocol: int = 1
    next_output_recipe: int = 1
    next_input_recipe: int = 1
    started: threading.Event = field(default_factory=threading.Event)
    closed: threading.Event = field(default_factory=threading.Event)

    def send(self, kind: int, payload: bytes = b"") -> None:
        with self.send_lock:
            self.sock.sendall(HEADER.pack(HEADER.size + len(payload), kind) + payload)

    def close(self) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.sock.close()


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("peer closed")
        data += chunk
    return data


class URSimulator:
    """A simulated UR e-Series controller; see the module docs.

    Args:
        host: Address to listen on.
        rtde_port: RTDE port (0: a free port, read it back from :attr:`rtde_port` after :meth:`start`).
        dashboard_port: Dashboard port (0: a free port; ``None``: no dashboard).
        script_port: Script port, where programs are uploaded as URScript text (30003, the real-time
            interface's port, as ur-rtde uses it; 0: a free port; ``None``: not served).
        q0: Start joint positions [rad], shape (6,) (the arm at rest).
        source: Where the joint state comes from (default a :class:`ServoArm` at ``q0``, which the emulated
            control script moves; any other source cannot be moved by servoJ and the like).
        max_frequency_hz: Highest output rate [Hz] (500 on e-Series); a recipe asking more gets this.
        controller_version: (major, minor, bugfix, build) answered to ``'v'``.
        log: Called with one line per request (``None``: silent).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        rtde_port: int = 30004,
        dashboard_port: int | None = 29999,
        script_port: int | None = 30003,
        q0: Sequence[float] = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0),
        source: StateSource | None = None,
        max_frequency_hz: float = 500.0,
        controller_version: tuple[int, int, int, int] = (5, 11, 0, 0),
        log: Callable[[str], None] | None = None,
    ) -> None:
        if not (math.isfinite(max_frequency_hz) and max_frequency_hz > 0):
            raise ValueError(f"max_frequency_hz must be a finite number > 0 [Hz]. Got: {max_frequency_hz!r}")
        self.host = host
        self._ports = {"rtde": rtde_port, "dashboard": dashboard_port, "script": script_port}
        self.source: StateSource = ServoArm(_vector6(q0, "q0")) if source is None else source
        #: The arm the control script moves (``None`` when ``source`` is not a :class:`ServoArm`).
        self.arm: ServoArm | None = self.source if isinstance(self.source, ServoArm) else None
        self.max_frequency_hz = float(max_frequency_hz)
        self.controller_version = controller_version
        self._log = log
        self._lock = threading.Lock()
        self._safety_bits = SAFETY_NORMAL
        self._registers: dict[str, object] = {}
        #: The last value received for each input field (from ``'U'`` packages of input recipes).
        self.inputs: dict[str, object] = {}
        #: Every output name list requested with ``'O'``, in order (to see what a client asks for).
        self.output_requests: list[list[str]] = []
        self._stalled = False
        self._refuse = False
        self._clients: list[_Client] = []
        self._listeners: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self._running = False
        self.packages_sent = 0
        #: The longest an output package came late [s] (beyond its period; not counting injected stalls), and
        #: when [controller s]: how far the simulator itself (a Python process) fell behind real time.
        self.max_output_delay_s = 0.0
        self.max_output_delay_at_s = 0.0
        # The program (uploaded on the script port); guards it, the inputs it reads and the registers it writes.
        self._program_lock = threading.RLock()
        self._script: ControlScript | None = None
        self._program_name = ""
        #: The text of the last program received on the script port ('' before one).
        self.last_script = ""
        #: Programs received on the script port.
        self.scripts_received = 0
        #: Why the last program ended ('' while it runs or before one).
        self.program_end_reason = ""
        #: Command codes processed by every control script so far (code -> count).
        self.command_counts: dict[int, int] = {}

    # -- life cycle ---------------------------------------------------------------------------------------------

    @property
    def rtde_port(self) -> int:
        """The RTDE port listened on (known after :meth:`start` when 0 was asked)."""
        return int(self._ports["rtde"] or 0)

    @property
    def dashboard_port(self) -> int | None:
        """The dashboard port listened on, or ``None`` when there is no dashboard."""
        return self._ports["dashboard"]

    @property
    def script_port(self) -> int | None:
        """The script port listened on, or ``None`` when it is not served."""
        return self._ports["script"]

    def now(self) -> float:
        """Controller time [s]: seconds since :meth:`start` (the ``timestamp`` field)."""
        return time.monotonic() - self._t0

    def start(self) -> URSimulator:
        """Listen on the ports and serve in background threads; returns self."""
        if self._running:
            return self
        self._t0 = time.monotonic()
        self._running = True
        services = (("rtde", self._serve_rtde), ("dashboard", self._serve_dashboard), ("script", self._serve_script))
        for name, serve in services:
            port = self._ports[name]
            if port is None:
                continue
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                listener.bind((self.host, port))
            except OSError:
                listener.close()
                self.close()
                raise
            listener.listen(8)
            self._ports[name] = listener.getsockname()[1]
            self._listeners.append(listener)
            self._spawn(self._accept, listener, serve, name=f"ur_sim-{name}-accept")
        self._spawn(self._run_controller, name="ur_sim-controller")
        return self

    def close(self) -> None:
        """Close every socket and end the threads (idempotent)."""
        self._running = False
        for listener in self._listeners:
            with contextlib.suppress(OSError):
                listener.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                listener.close()
        self._listeners.clear()
        self.drop_connections()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._threads.clear()

    def __enter__(self) -> URSimulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve_forever(self) -> None:
        """Start (if needed) and block until interrupted (Ctrl-C), then close."""
        self.start()
        try:
            while self._running:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    # -- state and faults ---------------------------------------------------------------------------------------

    def set_state(self, q: Iterable[float], qd: Iterable[float] | None = None) -> None:
        """From now on the arm is at ``q`` [rad] moving at ``qd`` [rad/s] (default at rest)."""
        q_arr = _vector6(q, "q")
        qd_arr = np.zeros(6) if qd is None else _vector6(qd, "qd")
        self.source.set_state(q_arr, qd_arr, self.now())

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """The arm now: joint positions [rad] and velocities [rad/s]."""
        return self.source.sample(self.now())

    @property
    def safety_status_bits(self) -> int:
        """The ``safety_status_bits`` sent now (bit numbers in :data:`SAFETY_BIT`)."""
        return self._safety_bits

    def set_safety_status_bits(self, bits: int) -> None:
        """Send ``bits`` as ``safety_status_bits`` from the next package on. Any bit other than normal/reduced
        mode stops the arm where it is (velocity 0) and aborts the running program (as a protective or
        emergency stop aborts a UR's program)."""
        if not isinstance(bits, int) or not 0 <= bits < 1 << 32:
            raise ValueError(f"bits must be an int in [0, 2**32). Got: {bits!r}")
        with self._program_lock:
            if bits & ~0b11:
                q, _ = self.state()
                self.source.set_state(q, np.zeros(6), self.now())
                if self._script is not None:
                    self._script.end(f"safety stop (safety status bits {bits:#x})")
            with self._lock:
                self._safety_bits = bits

    def protective_stop(self) -> None:
        """Inject a protective stop (bits 2 and 10; the arm halts)."""
        self.set_safety_status_bits(SAFETY_PROTECTIVE_STOP)

    def emergency_stop(self) -> None:
        """Inject a robot emergency stop (bits 6, 7 and 10; the arm halts)."""
        self.set_safety_status_bits(SAFETY_EMERGENCY_STOP)

    def clear_faults(self) -> None:
        """Back to normal mode (as an unlock on the pendant or the dashboard would)."""
        self.set_safety_status_bits(SAFETY_NORMAL)

    def set_output_register(self, name: str, value: float | int | bool) -> None:
        """Set an ``output_{bit,int,double}_register_N`` field's value."""
        if _REGISTER.match(name) is None or rtde_type(name) is None:
            raise ValueError(f"name must be an output register such as output_int_register_12. Got: {name!r}")
        self._registers[name] = value

    def stall(self, stalled: bool = True) -> None:
        """Stop (``True``) or resume (``False``) sending output packages; the sockets stay open."""
        self._stalled = stalled

    def drop_connections(self, refuse: bool = False) -> None:
        """Close every client socket now; with ``refuse`` also close new ones on accept (until
        :meth:`accept_connections`)."""
        self._refuse = self._refuse or refuse
        with self._lock:
            clients, self._clients = list(self._clients), []
        for client in clients:
            client.close()

    def accept_connections(self) -> None:
        """Serve new connections again after ``drop_connections(refuse=True)``."""
        self._refuse = False

    # -- the program --------------------------------------------------------------------------------------------

    @property
    def program_running(self) -> bool:
        """Whether a program runs (``robot_status_bits`` bit 1, ``runtime_state`` PLAYING)."""
        script = self._script
        return script is not None and script.running

    def stop_program(self, reason: str = "stopped from outside") -> None:
        """End the running program (as the dashboard's ``stop`` does); the arm comes to rest."""
        with self._program_lock:
            if self._script is not None:
                self._script.end(reason)

    def program_status(self) -> dict[str, object]:
        """The program: its name, whether it runs, why it ended, its error, the command codes it processed
        (``commands``: code -> count; ``commands_total``: over every control script so far), the register
        offset and the watchdog period [s] (``None``: no watchdog)."""
        with self._program_lock:
            script = self._script
            return {
                "name": self._program_name,
                "running": self.program_running,
                "end_reason": self.program_end_reason if script is None else script.end_reason,
                "error": "" if script is None else script.error,
                "commands": {} if script is None else dict(script.commands),
                "commands_total": dict(self.command_counts),
                "register_offset": None if script is None else script.int_offset,
                "watchdog_period_s": None if script is None else script.watchdog_period_s,
                "scripts_received": self.scripts_received,
            }

    def peak_joint_speed(self) -> float:
        """The largest joint speed [rad/s] the control script has moved the arm at (0 without a ServoArm)."""
        return 0.0 if self.arm is None else self.arm.peak_speed_rad_s

    def reset_peak_joint_speed(self) -> None:
        """Forget :meth:`peak_joint_speed`."""
        if self.arm is not None:
            self.arm.reset_peak()

    def run_program(self, text: str) -> None:
        """Run ``text``, a complete program (``def name(): ... end``), as if uploaded on the script port: the
        running program stops first (the arm comes to rest); ur-rtde's control script (``rtde_control``) is
        emulated by :class:`ControlScript`; any other program is kept in :attr:`last_script` but not run
        (URScript is not interpreted). A protective or emergency stop refuses every program."""
        match = _PROGRAM_START.search(text)
        name = match.group(1) if match else "<unnamed>"
        with self._program_lock:
            self.last_script = text
            self.scripts_received += 1
            if self._script is not None:
                self._script.end(f"replaced by a new program ({name})")
                self.program_end_reason = self._script.end_reason
            self._script = None
            self._program_name = name
            if self._safety_bits & ~0b11:
                self.program_end_reason = f"refused: safety status bits {self._safety_bits:#x} (unlock first)"
                self._say(f"program {name}: {self.program_end_reason}")
                return
            if name != CONTROL_SCRIPT_NAME:
                self.program_end_reason = f"{name} is not emulated (URScript is not interpreted)"
                self._say(f"program {name}: {self.program_end_reason}")
                return
            script = ControlScript(self, text)
            self._script = script
            self.program_end_reason = ""
            script.start()
            # The first pass over the command register, except over a stopScript (255) left from the program
            # before: ur-rtde clears the register (command 0) right after that program ended, and a real
            # controller has that clear long before the new script is compiled; here it comes on the RTDE
            # socket's thread, which a busy host can let this upload overtake. The clear, when it arrives,
            # makes the first pass.
            if script.command() != CMD_STOP_SCRIPT:
                script.step(self.now())
            self._say(f"program {name} running (register offset {script.int_offset})")

    @property
    def client_count(self) -> int:
        """Connected clients (RTDE, dashboard and script port)."""
        with self._lock:
            return len(self._clients)

    # -- threads ------------------------------------------------------------------------------------------------

    def _spawn(self, target: Callable[..., None], *args: object, name: str) -> None:
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        self._threads = [t for t in self._threads if t.is_alive()]
        self._threads.append(thread)
        thread.start()

    def _say(self, line: str) -> None:
        if self._log is not None:
            self._log(line)

    def _accept(self, listener: socket.socket, serve: Callable[[_Client], None]) -> None:
        while self._running:
            try:
                sock, address = listener.accept()
            except OSError:
                return
            client = _Client(sock, address)
            if self._refuse or not self._running:
                client.close()
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._clients.append(client)
            self._spawn(self._run_client, client, serve, name=f"ur_sim-client-{address[1]}")

    def _run_controller(self) -> None:
        """The controller's cycle: the arm's speed check (a violation is a protective stop) and the script's
        tick (blocking commands, the RTDE watchdog)."""
        period = CONTROL_PERIOD_S
        next_s = time.monotonic()
        while self._running:
            next_s += period
            wait = next_s - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:
                next_s = time.monotonic()  # after a hiccup, do not run a burst of ticks
            with self._program_lock:
                now = self.now()
                if self.arm is not None:
                    self.arm.sample(now)
                    violation = self.arm.take_violation()
                    if violation and not self._safety_bits & ~0b11:
                        self._say(f"protective stop: {violation}")
                        self.protective_stop()
                        if self._script is not None:
                            self._script.error = self._script.error or violation
                if self._script is not None:
                    self._script.tick(now)

    def _run_client(self, client: _Client, serve: Callable[[_Client], None]) -> None:
        try:
            serve(client)
        except (OSError, ConnectionError, struct.error, ValueError) as exc:
            self._say(f"client {client.address}: {type(exc).__name__}: {exc}")
        finally:
            client.close()
            with self._lock:
                if client in self._clients:
                    self._clients.remove(client)

    # -- RTDE ---------------------------------------------------------------------------------------------------

    def _serve_rtde(self, client: _Client) -> None:
        while self._running and not client.closed.is_set():
            size, kind = HEADER.unpack(_recv_exact(client.sock, HEADER.size))
            if size < HEADER.size:
                raise ValueError(f"bad RTDE package size {size}")
            payload = _recv_exact(client.sock, size - HEADER.size)
            self._handle(client, kind, payload)

    def _handle(self, client: _Client, kind: int, payload: bytes) -> None:
        if kind == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            accepted = version in (1, 2)
            if accepted:
                client.protocol = version
            self._say(f"V protocol {version}: {'accepted' if accepted else 'refused'}")
            client.send(kind, struct.pack(">B", int(accepted)))
        elif kind == RTDE_GET_URCONTROL_VERSION:
            self._say("v controller version")
            client.send(kind, struct.pack(">IIII", *self.controller_version))
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            self._setup_outputs(client, payload)
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            self._setup_inputs(client, payload)
        elif kind == RTDE_CONTROL_PACKAGE_START:
            self._say("S start")
            client.send(kind, struct.pack(">B", 1))
            if not client.started.is_set():
                client.started.set()
                self._spawn(self._stream, client, name=f"ur_sim-stream-{client.address[1]}")
        elif kind == RTDE_CONTROL_PACKAGE_PAUSE:
            self._say("P pause")
            client.started.clear()
            client.send(kind, struct.pack(">B", 1))
        elif kind == RTDE_DATA_PACKAGE:
            self._receive_inputs(client, payload)
        elif kind == RTDE_TEXT_MESSAGE:
            self._say(f"M {payload!r}")
        else:
            self._say(f"unknown package type {kind}")

    def _setup_outputs(self, client: _Client, payload: bytes) -> None:
        if client.protocol >= 2:
            (frequency,) = struct.unpack(">d", payload[:8])
            text = payload[8:].decode()
        else:
            frequency, text = self.max_frequency_hz, payload.decode()
        names = [n.strip() for n in text.split(",") if n.strip()]
        self.output_requests.append(names)
        types = [rtde_type(n) for n in names]
        self._say(f"O {len(names)} outputs at {frequency:g} Hz: {','.join(names)}")
        answer = ",".join(t or "NOT_FOUND" for t in types)
        if all(types) and names:
            if not (math.isfinite(frequency) and 0 < frequency <= self.max_frequency_hz):
                frequency = self.max_frequency_hz
            fmt = struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in types if t))
            recipe = _Recipe(client.next_output_recipe, names, fmt, 1.0 / frequency)
            client.next_output_recipe = client.next_output_recipe % 255 + 1
            client.outputs.append(recipe)
            recipe_id = recipe.recipe_id
        else:
            recipe_id = 0
        reply = struct.pack(">B", recipe_id) + answer.encode() if client.protocol >= 2 else answer.encode()
        client.send(RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS, reply)

    def _setup_inputs(self, client: _Client, payload: bytes) -> None:
        names = [n.strip() for n in payload.decode().split(",") if n.strip()]
        types = [rtde_type(n) if n.startswith(_INPUT_PREFIXES) else None for n in names]
        self._say(f"I {len(names)} inputs: {','.join(names)}")
        recipe_id = 0
        if all(types) and names:
            recipe_id = client.next_input_recipe
            client.next_input_recipe = client.next_input_recipe % 255 + 1
            known = [t for t in types if t]
            packing = struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in known))
            client.inputs[recipe_id] = (names, packing, [_width(t) for t in known])
        answer = ",".join(t or "NOT_FOUND" for t in types)
        client.send(RTDE_CONTROL_PACKAGE_SETUP_INPUTS, struct.pack(">B", recipe_id) + answer.encode())

    def _receive_inputs(self, client: _Client, payload: bytes) -> None:
        recipe = client.inputs.get(payload[0]) if payload else None
        if recipe is None:
            self._say(f"U for unknown input recipe {payload[:1]!r}")
            return
        names, fmt, widths = recipe
        flat = fmt.unpack(payload[1 : 1 + fmt.size])
        with self._program_lock:
            k = 0
            for name, n in zip(names, widths, strict=True):
                self.inputs[name] = list(flat[k : k + n]) if n > 1 else flat[k]
                k += n
            script = self._script
            if script is not None and script.running and script.command_register in names:
                now = self.now()
                script.last_command_input_s = now
                script.step(now)

    def _values(self, t_s: float) -> dict[str, object]:
        q, qd = self.source.sample(t_s)
        bits = self._safety_bits
        stopped = bool(bits & ~0b11)
        mode = _safety_mode(bits)
        running = self.program_running
        values: dict[str, object] = {
            "timestamp": t_s,
            "target_q": q.tolist(),
            "target_qd": qd.tolist(),
            "actual_q": q.tolist(),
            "actual_qd": qd.tolist(),
            "robot_mode": ROBOT_MODE_RUNNING,
            "joint_mode": [JOINT_MODE_RUNNING] * 6,
            "safety_mode": mode,
            "safety_status": mode,
            "speed_scaling": 0.0 if stopped else 1.0,
            "target_speed_fraction": 1.0,
            "runtime_state": RUNTIME_STATE_PLAYING if running else RUNTIME_STATE_STOPPED,
            "robot_status_bits": ROBOT_STATUS_POWER_ON | (ROBOT_STATUS_PROGRAM_RUNNING if running else 0),
            "safety_status_bits": bits,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0,
            "joint_temperatures": [30.0] * 6,
        }
        values.update(self._registers)
        return values

    def _package(self, recipe: _Recipe, values: dict[str, object]) -> bytes:
        flat: list[object] = [recipe.recipe_id]
        for name, zero in recipe.fields:
            value = values.get(name, zero)
            if isinstance(value, list):
                flat.extend(value)
            else:
                flat.append(value)
        return recipe.fmt.pack(*flat)

    def _stream(self, client: _Client) -> None:
        start = self.now()
        for recipe in client.outputs:
            recipe.next_s = start
        try:
            while self._running and client.started.is_set() and not client.closed.is_set():
                if not client.outputs:
                    time.sleep(0.01)
                    continue
                due = min(r.next_s for r in client.outputs)
                wait = due - self.now()
                if wait > 0:
                    time.sleep(wait)
                now = self.now()
                values: dict[str, object] | None = None
                for recipe in client.outputs:
                    if recipe.next_s > now:
                        continue
                    # Keep the schedule; after a long hiccup skip the lost periods rather than burst.
                    recipe.next_s += recipe.period_s
                    if recipe.next_s < now:
                        recipe.next_s = now + recipe.period_s
                    if self._stalled:
                        recipe.last_sent_s = None  # an injected stall is not the simulator's own delay
                        continue
                    values = self._values(now) if values is None else values
                    client.send(RTDE_DATA_PACKAGE, self._package(recipe, values))
                    self.packages_sent += 1
                    if recipe.last_sent_s is not None:
                        gap = now - recipe.last_sent_s - recipe.period_s
                        if gap > self.max_output_delay_s:
                            self.max_output_delay_s, self.max_output_delay_at_s = gap, now
                    recipe.last_sent_s = now
        except OSError as exc:
            self._say(f"stream to {client.address}: {exc}")
            client.close()

    # -- dashboard ----------------------------------------------------------------------------------------------

    def _dashboard_answer(self, command: str) -> str:
        c = command.strip()
        low = c.lower()
        bits = self._safety_bits
        if low == "robotmode":
            return "Robotmode: RUNNING"
        if low in ("safetystatus", "safetymode"):
            names = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP"}
            names |= {6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
            return f"{'Safetystatus' if low == 'safetystatus' else 'Safetymode'}: {names[_safety_mode(bits)]}"
        running = self.program_running
        if low == "programstate":
            return f"{'PLAYING' if running else 'STOPPED'} {self._program_name or '<unnamed>'}"
        if low == "running":
            return f"Program running: {'true' if running else 'false'}"
        if low == "is in remote control":
            return "true"
        if low == "polyscopeversion":
            return "URSoftware {}.{}.{}.{} (simulated)".format(*self.controller_version)
        if low == "unlock protective stop":
            if bits & (1 << SAFETY_BIT["protective_stopped"]):
                self.clear_faults()
                return "Protective stop releasing"
            return "Cannot unlock protective stop until 5s after occurrence"
        if low == "get serial number":
            return "20205500001"
        if low == "get robot model":
            return "UR5"
        if low == "close safety popup":
            return "closing safety popup"
        if low in ("power on", "power off", "brake release"):
            return {"power on": "Powering on", "power off": "Powering off", "brake release": "Brake releasing"}[low]
        if low == "stop":
            # "Stopped" also when nothing runs: ur-rtde stops its script, then sends "stop", and throws on any
            # other answer.
            self.stop_program("dashboard stop")
            return "Stopped"
        if low.startswith("popup "):
            return "showing popup"
        if low == "close popup":
            return "closing popup"
        return f"could not understand: '{c}'"

    def _serve_dashboard(self, client: _Client) -> None:
        client.sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buffer = b""
        while self._running and not client.closed.is_set():
            chunk = client.sock.recv(1024)
            if not chunk:
                return
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                command = line.decode(errors="replace").strip()
                self._say(f"dashboard: {command}")
                if command.lower() == "quit":
                    client.sock.sendall(b"Disconnected\n")
                    return
                client.sock.sendall(self._dashboard_answer(command).encode() + b"\n")

    # -- script port --------------------------------------------------------------------------------------------

    def _serve_script(self, client: _Client) -> None:
        """Read URScript text; every complete top-level program (``def name():`` ... ``end``) runs (see
        :meth:`run_program`). Nothing is sent back (a real controller streams its real-time state here)."""
        buffer = ""
        while self._running and not client.closed.is_set():
            chunk = client.sock.recv(65536)
            if not chunk:
                if buffer.strip():
                    self._say(f"script port: {len(buffer)} characters without a complete program, ignored")
                return
            buffer += chunk.decode(errors="replace")
            programs, buffer = split_programs(buffer)
            for name, text in programs:
                self._say(f"script port: program {name} ({len(text)} characters)")
                self.run_program(text)


# -- in a child process ----------------------------------------------------------------------------------------

#: The :class:`URSimulator` methods a :class:`URSimProcess` forwards.
REMOTE_METHODS = (
    "set_state",
    "state",
    "now",
    "set_safety_status_bits",
    "protective_stop",
    "emergency_stop",
    "clear_faults",
    "set_output_register",
    "stall",
    "drop_connections",
    "accept_connections",
    "safety_status_bits",
    "client_count",
    "packages_sent",
    "max_output_delay_s",
    "max_output_delay_at_s",
    "output_requests",
    "inputs",
    "last_script",
    "scripts_received",
    "program_running",
    "program_status",
    "stop_program",
    "run_program",
    "peak_joint_speed",
    "reset_peak_joint_speed",
)


def _child(conn: Connection, kwargs: dict[str, object]) -> None:
    try:
        sim = URSimulator(**kwargs).start()  # type: ignore[arg-type]
    except Exception as exc:  # reported to the parent, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ok", (sim.rtde_port, sim.dashboard_port, sim.script_port)))
    try:
        while True:
            try:
                name, args = conn.recv()
            except EOFError:
                break
            if name == "close":
                break
            try:
                attr = getattr(sim, name)
                result = attr(*args) if callable(attr) else attr
                conn.send(("ok", result))
            except Exception as exc:  # the parent re-raises it
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        sim.close()
        with contextlib.suppress(OSError):
            conn.send(("ok", None))


class URSimProcess:
    """A :class:`URSimulator` in a child process (``spawn``), driven over a pipe.

    Takes :class:`URSimulator`'s arguments (but not ``source`` or ``log``, which do not cross processes) and
    forwards :data:`REMOTE_METHODS`: e.g. ``sim.set_state(q)``, ``sim.protective_stop()``,
    ``sim.drop_connections(refuse=True)``; attributes and properties are methods here (``sim.client_count()``).

    Args:
        start_timeout_s: How long [s] :meth:`start` waits for the child to listen.
        **kwargs: Passed to :class:`URSimulator`.
    """

    def __init__(self, start_timeout_s: float = 20.0, **kwargs: object) -> None:
        if "source" in kwargs or "log" in kwargs:
            raise ValueError("URSimProcess cannot take source or log (they do not cross processes)")
        self._kwargs = kwargs
        self._timeout_s = start_timeout_s
        self._conn: Connection | None = None
        self._process: multiprocessing.process.BaseProcess | None = None
        self._lock = threading.Lock()
        self.rtde_port = 0
        self.dashboard_port: int | None = None
        self.script_port: int | None = None
        self.host = str(kwargs.get("host", "127.0.0.1"))

    def start(self) -> URSimProcess:
        """Start the child and wait until it listens; raises ``RuntimeError`` if it cannot."""
        if self._process is not None:
            return self
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        self._process = ctx.Process(target=_child, args=(child, self._kwargs), daemon=True, name="ur_sim")
        self._process.start()
        child.close()
        self._conn = parent
        if not parent.poll(self._timeout_s):
            self.close()
            raise RuntimeError(f"ur_sim child did not start within {self._timeout_s} s")
        status, value = parent.recv()
        if status != "ok":
            self.close()
            raise RuntimeError(f"ur_sim child failed to start: {value}")
        self.rtde_port, self.dashboard_port, self.script_port = value
        return self

    def call(self, name: str, *args: object) -> object:
        """Call (or read) ``name`` on the simulator in the child; its errors come back as ``RuntimeError``."""
        if name not in REMOTE_METHODS:
            raise ValueError(f"name must be one of {', '.join(REMOTE_METHODS)}. Got: {name!r}")
        with self._lock:
            if self._conn is None:
                raise RuntimeError("ur_sim child is not running (call start() first)")
            self._conn.send((name, args))
            if not self._conn.poll(10.0):
                raise RuntimeError(f"ur_sim child did not answer {name} within 10 s")
            status, value = self._conn.recv()
        if status != "ok":
            raise RuntimeError(f"ur_sim child: {name} failed: {value}")
        return value

    def __getattr__(self, name: str) -> Callable[..., object]:
        if name in REMOTE_METHODS:
            return lambda *args: self.call(name, *args)
        raise AttributeError(name)

    def close(self) -> None:
        """Stop the child (idempotent)."""
        conn, process = self._conn, self._process
        self._conn = self._process = None
        if conn is not None:
            with contextlib.suppress(OSError, EOFError, BrokenPipeError):
                conn.send(("close", ()))
                if conn.poll(5.0):
                    conn.recv()
            conn.close()
        if process is not None:
            process.join(timeout=5.0)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5.0)

    def __enter__(self) -> URSimProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- command line -----------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.ur_sim``: serve a simulated UR controller until interrupted."""
    parser = argparse.ArgumentParser(
        prog="python -m hil.ur_sim",
        description=(
            "A simulated UR e-Series controller on loopback: RTDE, a minimal dashboard server, and the script port "
            "on which ur-rtde's control script is accepted and emulated."
        ),
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--rtde-port", type=int, default=30004, help="RTDE port (default 30004; 0: any free)")
    parser.add_argument("--dashboard-port", type=int, default=29999, help="dashboard port (default 29999; -1: off)")
    parser.add_argument(
        "--script-port", type=int, default=30003, help="script upload port (default 30003; 0: any free; -1: off)"
    )
    parser.add_argument("--q0", type=float, nargs=6, metavar="Q", help="start joint positions [rad]")
    parser.add_argument("--max-frequency", type=float, default=500.0, help="highest output rate [Hz] (500)")
    parser.add_argument("--version", default="5.11.0.0", help="controller version answered (default 5.11.0.0)")
    parser.add_argument("--verbose", action="store_true", help="log every request")
    args = parser.parse_args(argv)
    version = tuple(int(x) for x in args.version.split("."))
    if len(version) != 4:
        parser.error(f"--version must be major.minor.bugfix.build. Got: {args.version!r}")
    kwargs: dict[str, object] = {}
    if args.q0 is not None:
        kwargs["q0"] = tuple(args.q0)
    sim = URSimulator(
        host=args.host,
        rtde_port=args.rtde_port,
        dashboard_port=None if args.dashboard_port < 0 else args.dashboard_port,
        script_port=None if args.script_port < 0 else args.script_port,
        max_frequency_hz=args.max_frequency,
        controller_version=(version[0], version[1], version[2], version[3]),
        log=print if args.verbose else None,
        **kwargs,  # type: ignore[arg-type]
    )
    sim.start()
    print(
        f"ur_sim: RTDE on {sim.host}:{sim.rtde_port}, dashboard on {sim.dashboard_port}, "
        f"script port {sim.script_port} (Ctrl-C to stop)"
    )
    sim.serve_forever()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
