"""The simulated arm: its safety state (``safety_status_bits`` and the modes they imply) and its joints.

Joint positions and velocities come from a :class:`StateSource` sampled at the package's timestamp (the
controller's uptime [s] since :meth:`URSimulator.start`). The default :class:`ServoArm` starts at rest at
``q0``, moves at constant velocity after :meth:`URSimulator.set_state`, and is moved by the emulated script
(servo tracking with a first-order lag, speed ramps, decelerating stops; joint speed limit checked: a violation
is a protective stop). ``target_q``/``target_qd`` mirror the actual ones; Cartesian fields, currents and the
like are zeros.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable
from typing import Protocol

import numpy as np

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
