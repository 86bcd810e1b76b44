"""A Universal Robots e-Series arm over RTDE, through the ``ur-rtde`` library (imported in :meth:`connect`).

State: :meth:`URRTDEBackend.read_state` reads ``RTDEReceiveInterface`` (``getActualQ`` [rad],
``getActualQd`` [rad/s], ``getTimestamp`` [s], the controller's own clock, so a repeated timestamp is a stale
state) and first checks ``getSafetyStatusBits`` (REFERENCE §4: bit 2 protective stopped, bits 5-7 emergency
stopped): a protective stop raises :class:`~ippo_ctrl.hardware.ProtectiveStopError`, an emergency stop
:class:`EmergencyStopError` (a subclass of it: the arm has halted on its own either way); both show in
:meth:`~URRTDEBackend.health` as ``"protective_stop"``. A receive interface that reports ``isConnected() ==
False`` raises :class:`~ippo_ctrl.hardware.ConnectionLostError`, and so does a controller clock that has not
advanced for ``lost_after_s`` [s] of wall time (a link that stalls that long is treated as lost; shorter stalls
come back as stale states, flagged ``"stalled"`` after ``stalled_after_s``).

Commands: :meth:`~URRTDEBackend.send` calls ``RTDEControlInterface.servoJ(q, speed, acceleration, t,
lookahead_time, gain)`` with the validated servo parameters (:class:`ServoConfig`: ``t`` in [0.002, 0.2] s,
lookahead 0.03-0.2 s, gain 100-2000, REFERENCE §3). Every ``False`` a ``ur-rtde`` call returns becomes an
error: a protective/emergency stop if the safety bits say so, :class:`ConnectionLostError` if the control link
is down or the controller's outputs have stalled, :class:`~ippo_ctrl.hardware.BackendError` otherwise (the
control script is not running). With ``control=False`` (or when no control interface could be connected)
:meth:`send` and :meth:`stop` raise ``BackendError("... control interface not connected ...")``: a
receive-only backend observes the arm and never claims to have stopped it.

Stopping: :meth:`~URRTDEBackend.stop` calls ``servoStop(stop_deceleration_rad_s2)``, which in ``ur-rtde`` 1.6.5
blocks until the control script reports the arm at rest. What was measured against ``hil.ur_sim`` shapes the
rest:

* after a lost link (a failed call, ``isConnected() == False`` on either interface) ``servoStop`` never
  returns, so ``stop`` raises :class:`ConnectionLostError` without calling ``ur-rtde``; the robot must stop the
  arm on its own (the control script keeps servoing the last target, so the arm comes to rest there; with
  ``watchdog_hz`` the RTDE watchdog also ends the program);
* when the controller's outputs have stalled (no newer timestamp within ``stalled_after_s``), a ``servoStop``
  would reach the robot but its "done" could not come back: it would block until ``ur-rtde``'s own receive
  timeout (about 2 s), whose in-interface reconnect can then race the blocked call and crash the process (a
  segmentation fault inside ``ur-rtde``). So ``stop`` brakes open-loop instead: ``servoJ`` targets from the last
  command to rest, the fastest joint at ``stop_deceleration_rad_s2`` and all joints stopping together, one per
  ``ServoConfig.time_s`` (non-blocking calls; they reach the robot when only its outputs stall), then raises
  :class:`ConnectionLostError` saying the stop was not confirmed. After a stall of more than
  :data:`OPEN_LOOP_BRAKE_MAX_STALL_S` it sends nothing;
* the blocking calls (``servoStop``, ``stopJ``, ``disconnect``) run in a helper thread (``ur-rtde`` releases
  the GIL in them) with ``stop_timeout_s``: one that does not return in time makes its interface *abandoned*
  (never called again; kept referenced, since its call is still running) and raises
  :class:`ConnectionLostError`;
* when ``servoStop`` returns ``False``: if the robot reports a protective or emergency stop (waiting up to
  :data:`SAFETY_SETTLE_S` for the receive interface to show it), its safety system has halted the arm and
  ``stop`` returns; otherwise ``stopJ`` is sent as a best effort (it returns nothing to check in ``ur-rtde``
  1.6) and ``stop`` raises the classified error.

Reconnect policy: the backend never retries on its own. Every failure is raised to the caller (the
:class:`~ippo_ctrl.hardware.ControlLoop` then ends the run and commands a stop), and after a
:class:`ConnectionLostError` the interfaces are not used again. Calling :meth:`connect` again after a lost link
or a stop throws away both interfaces and builds fresh ones (a fresh control interface uploads its URScript
again; if a script still runs on the controller, ``ur-rtde`` stops it and uploads a new one; the arm must not
be protective- or emergency-stopped, else ``connect`` raises), then reads the measured ``q``. (``ur-rtde``
1.6.5 itself reconnects inside a live interface when its receive thread times out or its socket fails, and
re-uploads the script there; the backend cannot switch that off, so it treats every such event, a failed call
or ``isConnected() == False``, as the end of those interfaces.) The trajectory is re-seeded from
that measured state: the first :meth:`send` after a ``connect`` must lie within ``reseed_tolerance_rad`` [rad]
of it on every joint (else ``BackendError``), so a controller that kept integrating its own old command
cannot make the arm jump. ``ControlLoop.start`` resets the controller from the first state read, which
satisfies this.

``ur-rtde`` is not thread-safe: use one backend from one thread.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ippo_ctrl.control import JointCommand, RobotState
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.hardware.backend import Backend, BackendHealth, brake_step
from ippo_ctrl.hardware.errors import BackendError, ConnectionLostError, ProtectiveStopError

#: ``safety_status_bits`` bit of a protective stop.
PROTECTIVE_STOP_BIT = 2
#: ``safety_status_bits`` bits of an emergency stop (system, robot, any).
EMERGENCY_STOP_BITS = (5, 6, 7)
#: Number of joints of a UR arm.
N_JOINTS = 6

NOT_CONNECTED = "control interface not connected"
#: How long [s] a False from the control interface waits for the receive interface to show a safety stop
#: before it is classified otherwise (10 packages at 500 Hz).
SAFETY_SETTLE_S = 0.02
#: A stop on outputs stalled for longer than this [s] sends nothing at all: ur-rtde's own receive timeout
#: (about 2 s in 1.6.5) is near, after which it reconnects inside the interface, and a call into the interface
#: while it does can crash the process (seen against hil.ur_sim: a segmentation fault in ur-rtde's reconnect).
OPEN_LOOP_BRAKE_MAX_STALL_S = 1.0

#: The watchdog frequency [Hz] a stop leaves set (see ``URRTDEBackend(watchdog_hz=...)``): 10 s for the
#: blocking servoStop and the pause until the next run.
WATCHDOG_IDLE_HZ = 0.1

#: ur-rtde interfaces whose blocking call did not return within ``stop_timeout_s``: never used again, but kept
#: referenced so that each object outlives the call still running inside it.
_ABANDONED: list[Any] = []


class EmergencyStopError(ProtectiveStopError):
    """The robot reports an emergency stop (safety status bits 5-7): it has halted and needs a person."""


def _finite(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class ServoConfig:
    """Parameters of ``servoJ`` (UR's ranges, REFERENCE §3; ``ur-rtde`` rejects values outside them).

    Attributes:
        time_s: How long [s] each set-point is followed (the control period; 0.002 at 500 Hz), in [0.002, 0.2].
        lookahead_time_s: Lookahead [s] that smooths the trajectory, in [0.03, 0.2] (UR default 0.1).
        gain: Proportional gain of the tracking, in [100, 2000] (UR default 300).
        speed_rad_s: ``speed`` argument of ``servoJ`` [rad/s] (not used by the controller today), in (0, 3.14].
        acceleration_rad_s2: ``acceleration`` argument of ``servoJ`` [rad/s^2] (not used today), in (0, 40].
        stop_deceleration_rad_s2: Deceleration [rad/s^2] of ``servoStop``/``stopJ``, in (0, 40].
    """

    time_s: float = 0.002
    lookahead_time_s: float = 0.1
    gain: float = 300.0
    speed_rad_s: float = 0.5
    acceleration_rad_s2: float = 0.5
    stop_deceleration_rad_s2: float = 4.0

    def __post_init__(self) -> None:
        checks = (
            ("time_s", 0.002, 0.2, "[s]"),
            ("lookahead_time_s", 0.03, 0.2, "[s]"),
            ("gain", 100.0, 2000.0, ""),
        )
        for name, low, high, unit in checks:
            value = getattr(self, name)
            if not (_finite(value) and low <= value <= high):
                raise ConfigurationError(f"ServoConfig.{name} must be in [{low}, {high}] {unit}. Got: {value!r}")
        for name, high in (("speed_rad_s", 3.14), ("acceleration_rad_s2", 40.0), ("stop_deceleration_rad_s2", 40.0)):
            value = getattr(self, name)
            if not (_finite(value) and 0 < value <= high):
                raise ConfigurationError(f"ServoConfig.{name} must be in (0, {high}]. Got: {value!r}")


def _import_receive() -> Callable[..., Any]:
    try:
        import rtde_receive
    except ImportError as exc:
        raise BackendError(f"ur-rtde is not installed (pip install ur-rtde): {exc}") from exc
    return rtde_receive.RTDEReceiveInterface


def _import_control() -> Callable[..., Any]:
    try:
        import rtde_control
    except ImportError as exc:
        raise BackendError(f"ur-rtde is not installed (pip install ur-rtde): {exc}") from exc
    return rtde_control.RTDEControlInterface


class URRTDEBackend(Backend):
    """A UR e-Series arm over RTDE; see the module docs (reconnect policy included).

    Args:
        host: The robot's address (the controller's RTDE port is 30004, fixed by ``ur-rtde``).
        frequency: RTDE output rate [Hz] asked of the controller (500 on e-Series, 125 on CB3).
        servo: ``servoJ`` parameters (default :class:`ServoConfig`).
        control: Connect ``RTDEControlInterface`` too (needed for :meth:`send` and :meth:`stop`).
        stalled_after_s: Wall time [s] without a new controller timestamp after which health reports
            ``"stalled"``.
        lost_after_s: Wall time [s] without a new controller timestamp after which :meth:`read_state` raises
            :class:`ConnectionLostError` (> ``stalled_after_s``).
        reseed_tolerance_rad: Largest distance [rad] per joint of the first command after :meth:`connect`
            from the measured ``q``.
        receive_factory: Builds the receive interface as ``factory(host, frequency)`` (default
            ``rtde_receive.RTDEReceiveInterface``, imported on connect); for tests.
        control_factory: Builds the control interface likewise (default ``rtde_control.RTDEControlInterface``).
        clock: Wall clock [s] for the stall timers (``time.monotonic``).
        stop_timeout_s: Longest wait [s] for each blocking ``ur-rtde`` call of :meth:`stop` and :meth:`close`
            (``servoStop``, ``stopJ``, ``disconnect``); see the module docs.
        watchdog_hz: The RTDE watchdog (``setWatchdog``), off with ``None`` (default). With a value, the first
            :meth:`send` of a stream arms it: from then on the robot stops its control program, and with it the
            arm, when no command arrives for ``1 / watchdog_hz`` s (a PC that hangs or dies mid-motion).
            Arming is one blocking round trip (a few ms: the first cycle of a run may miss its deadline).
            :meth:`stop` relaxes it to :data:`WATCHDOG_IDLE_HZ` before its blocking ``servoStop``, during which
            no commands flow; after that period without a run the program ends, and the next :meth:`connect`
            uploads it again.
    """

    def __init__(
        self,
        host: str,
        frequency: float = 500.0,
        servo: ServoConfig | None = None,
        control: bool = True,
        stalled_after_s: float = 0.02,
        lost_after_s: float = 0.5,
        reseed_tolerance_rad: float = 0.05,
        receive_factory: Callable[[str, float], Any] | None = None,
        control_factory: Callable[[str, float], Any] | None = None,
        clock: Callable[[], float] = time.monotonic,
        stop_timeout_s: float = 5.0,
        watchdog_hz: float | None = None,
    ) -> None:
        if not isinstance(host, str) or not host:
            raise ConfigurationError(f"host must be a non-empty string. Got: {host!r}")
        if not (_finite(frequency) and 0 < frequency <= 500):
            raise ConfigurationError(f"frequency must be in (0, 500] [Hz]. Got: {frequency!r}")
        self.servo = ServoConfig() if servo is None else servo
        if not isinstance(self.servo, ServoConfig):
            raise ConfigurationError(f"servo must be a ServoConfig. Got: {type(servo).__name__}")
        if not (_finite(stalled_after_s) and stalled_after_s > 0):
            raise ConfigurationError(f"stalled_after_s must be a finite number > 0 [s]. Got: {stalled_after_s!r}")
        if not (_finite(lost_after_s) and lost_after_s > stalled_after_s):
            raise ConfigurationError(
                f"lost_after_s must be a finite number > stalled_after_s [s]. Got: {lost_after_s!r}"
            )
        if not (_finite(reseed_tolerance_rad) and reseed_tolerance_rad > 0):
            raise ConfigurationError(f"reseed_tolerance_rad must be a finite number > 0. Got: {reseed_tolerance_rad!r}")
        if not (_finite(stop_timeout_s) and stop_timeout_s > 0):
            raise ConfigurationError(f"stop_timeout_s must be a finite number > 0 [s]. Got: {stop_timeout_s!r}")
        self.host = host
        self.frequency = float(frequency)
        self.use_control = bool(control)
        self.stalled_after_s = float(stalled_after_s)
        self.lost_after_s = float(lost_after_s)
        self.reseed_tolerance_rad = float(reseed_tolerance_rad)
        self.stop_timeout_s = float(stop_timeout_s)
        if watchdog_hz is not None and not (_finite(watchdog_hz) and watchdog_hz > WATCHDOG_IDLE_HZ):
            raise ConfigurationError(
                f"watchdog_hz must be None or a finite number > {WATCHDOG_IDLE_HZ} [Hz]. Got: {watchdog_hz!r}"
            )
        self.watchdog_hz = None if watchdog_hz is None else float(watchdog_hz)
        self._watchdog_armed = False
        self._receive_factory = receive_factory
        self._control_factory = control_factory
        self._clock = clock
        self._rx: Any = None
        self._ctrl: Any = None
        self._connected = False
        self._lost = False
        self._safety = ""  # "protective_stop", "emergency_stop" or ""
        self._streaming = False
        self._seed_q: np.ndarray | None = None
        self._last_sent: tuple[np.ndarray, np.ndarray | None] | None = None  # (q, qd) of the last servoJ
        self._last_t: float | None = None
        self._last_change_s = 0.0
        self._last_state: RobotState | None = None
        self._reset_counters()

    # -- helpers ------------------------------------------------------------------------------------------------

    def _fail(self, exc: Exception) -> Exception:
        if isinstance(exc, ConnectionLostError):
            self._lost = True
            self._connected = False
        return super()._fail(exc)

    def _call(self, what: str, fn: Callable[..., Any], *args: object) -> Any:
        """Call a ur-rtde method; its RuntimeError (a socket error inside ur-rtde) means the link is lost."""
        try:
            return fn(*args)
        except RuntimeError as exc:
            raise self._fail(ConnectionLostError(f"UR {self.host}: {what} failed: {exc}")) from exc

    def _bounded(self, what: str, fn: Callable[..., Any], *args: object) -> Any:
        """Call a blocking ur-rtde method in a helper thread and wait at most ``stop_timeout_s``. A call that does
        not return in time abandons its interface (see the module docs) and raises ConnectionLostError; its
        RuntimeError is a lost link, as in :meth:`_call`."""
        outcome: dict[str, Any] = {}

        def run() -> None:
            try:
                outcome["value"] = fn(*args)
            except BaseException as exc:  # handed to the caller's thread
                outcome["error"] = exc

        thread = threading.Thread(target=run, name=f"ur_rtde-{what}", daemon=True)
        thread.start()
        thread.join(self.stop_timeout_s)
        if thread.is_alive():
            iface = getattr(fn, "__self__", None)
            _ABANDONED.append(iface)
            if iface is self._ctrl:
                self._ctrl = None
            if iface is self._rx:
                self._rx = None
            msg = f"UR {self.host}: {what} did not return within {self.stop_timeout_s} s (interface abandoned)"
            raise self._fail(ConnectionLostError(msg))
        error = outcome.get("error")
        if isinstance(error, RuntimeError):
            raise self._fail(ConnectionLostError(f"UR {self.host}: {what} failed: {error}")) from error
        if error is not None:
            raise error
        return outcome.get("value")

    def _await_outputs(self, timeout_s: float) -> float:
        """Wait up to ``timeout_s`` [s] (wall time) for a controller timestamp newer than the last one read;
        returns 0 when one came, else how long [s] the outputs have stalled."""
        deadline = time.monotonic() + timeout_s
        while True:
            stalled = self._outputs_stalled()
            if stalled == 0.0 or time.monotonic() >= deadline:
                return stalled
            time.sleep(0.001)

    def _brake_open_loop(self) -> int:
        """Stream servoJ targets from the last command (q, qd) to rest, the fastest joint at
        ``stop_deceleration_rad_s2`` and all stopping together, one per ``ServoConfig.time_s``, without
        feedback; returns how many were sent (0 without a last command or when servoJ refuses)."""
        if self._last_sent is None or self._last_sent[1] is None or self._ctrl is None:
            return 0
        q, qd = self._last_sent[0].copy(), self._last_sent[1].copy()
        s = self.servo
        lead = float(np.max(np.abs(qd)))
        if lead == 0.0:
            return 0
        deceleration = s.stop_deceleration_rad_s2 * np.abs(qd) / lead
        sent, next_t = 0, time.perf_counter()
        while np.any(qd):
            q, qd = brake_step(q, qd, deceleration, s.time_s)
            args = (q.tolist(), s.speed_rad_s, s.acceleration_rad_s2, s.time_s, s.lookahead_time_s, s.gain)
            if not self._call("servoJ", self._ctrl.servoJ, *args):
                break
            sent += 1
            next_t += s.time_s
            time.sleep(max(0.0, next_t - time.perf_counter()))
        return sent

    def _safety_stopped(self, settle_s: float = 0.0) -> str:
        """``"protective_stop"``, ``"emergency_stop"`` or '' from the safety bits (never raises). With
        ``settle_s`` > 0 [s], a normal answer is checked again on the receive interface's newer packages for up
        to that long: the control and receive interfaces have separate RTDE connections, so the control
        interface can see a stopped script a few packages before the receive interface sees the stop's bits."""
        deadline = time.monotonic() + settle_s  # wall time even when a test gives the backend its own clock
        while True:
            with contextlib.suppress(Exception):
                self._check_safety()
            if self._safety or time.monotonic() >= deadline:
                return self._safety
            time.sleep(0.001)

    def _outputs_stalled(self) -> float:
        """How long [s] the controller's timestamp has not advanced (0 when it has since the last read)."""
        with contextlib.suppress(Exception):
            t = float(self._rx.getTimestamp())
            if self._last_t is None or t > self._last_t:
                return 0.0
        return max(0.0, self._clock() - self._last_change_s)

    def _check_safety(self) -> None:
        bits = int(self._call("getSafetyStatusBits", self._rx.getSafetyStatusBits))
        if any(bits & (1 << b) for b in EMERGENCY_STOP_BITS):
            self._safety = "emergency_stop"
            raise self._fail(EmergencyStopError(f"UR {self.host}: emergency stop (safety status bits {bits:#x})"))
        if bits & (1 << PROTECTIVE_STOP_BIT):
            self._safety = "protective_stop"
            raise self._fail(ProtectiveStopError(f"UR {self.host}: protective stop (safety status bits {bits:#x})"))
        self._safety = ""

    def _disconnect(self) -> None:
        for iface in (self._ctrl, self._rx):
            if iface is not None:
                with contextlib.suppress(Exception):  # the link may be gone already; we are discarding it
                    self._bounded("disconnect", iface.disconnect)
        self._ctrl = self._rx = None

    # -- Backend ------------------------------------------------------------------------------------------------

    def links_up(self) -> bool:
        """Whether ur-rtde reports every interface this backend holds as connected, now (never raises)."""
        interfaces = [iface for iface in (self._rx, self._ctrl) if iface is not None]
        try:
            return bool(interfaces) and all(iface.isConnected() for iface in interfaces)
        except Exception:
            return False

    @property
    def control_connected(self) -> bool:
        """Whether a control interface is connected (so :meth:`send` and :meth:`stop` can reach the arm)."""
        return self._ctrl is not None

    def connect(self) -> None:
        """Build fresh interfaces (see the reconnect policy in the module docs) and read the measured ``q``
        that the first command must start from. Idempotent while the link is up, the arm not stopped and the
        control program running (with the watchdog it ends after a pause between runs)."""
        if self._connected and not self._lost and not self._safety and not self._program_ended():
            return
        self._disconnect()
        self._connected = self._lost = self._streaming = self._watchdog_armed = False
        self._last_sent = None
        make_rx = self._receive_factory or _import_receive()
        try:
            self._rx = make_rx(self.host, self.frequency)
        except RuntimeError as exc:
            raise self._fail(ConnectionLostError(f"UR {self.host}: RTDE receive interface: {exc}")) from exc
        if not self._call("isConnected", self._rx.isConnected):
            raise self._fail(ConnectionLostError(f"UR {self.host}: the RTDE receive interface is not connected"))
        self._check_safety()
        if self.use_control:
            make_ctrl = self._control_factory or _import_control()
            try:
                self._ctrl = make_ctrl(self.host, self.frequency)
            except RuntimeError as exc:
                self._disconnect()
                raise self._fail(ConnectionLostError(f"UR {self.host}: RTDE control interface: {exc}")) from exc
            if not self._call("isConnected", self._ctrl.isConnected):
                self._disconnect()
                raise self._fail(ConnectionLostError(f"UR {self.host}: the RTDE control interface is not connected"))
        self._connected = True
        self._last_t, self._last_state = None, None
        self._last_change_s = self._clock()
        self._seed_q = self.read_state().q.copy()
        self._reads -= 1  # the seed read is not the caller's

    def _program_ended(self) -> bool:
        """With the watchdog: whether the control program has ended (the watchdog fired after a run)."""
        if self.watchdog_hz is None or self._ctrl is None:
            return False
        return not self._call("isProgramRunning", self._ctrl.isProgramRunning)

    def read_state(self) -> RobotState:
        """The newest state (q [rad], qd [rad/s], controller time t [s]); raises on a stop or a lost link."""
        if self._rx is None or not self._connected:
            raise self._fail(ConnectionLostError(f"UR {self.host}: not connected (call connect() first)"))
        if not self._call("isConnected", self._rx.isConnected):
            raise self._fail(ConnectionLostError(f"UR {self.host}: the RTDE connection is lost"))
        if self._ctrl is not None and not self._call("isConnected", self._ctrl.isConnected):
            raise self._fail(ConnectionLostError(f"UR {self.host}: the RTDE control connection is lost"))
        self._check_safety()
        t = float(self._call("getTimestamp", self._rx.getTimestamp))
        q = np.array(self._call("getActualQ", self._rx.getActualQ), dtype=float)
        qd = np.array(self._call("getActualQd", self._rx.getActualQd), dtype=float)
        if q.shape != (N_JOINTS,) or qd.shape != (N_JOINTS,):
            raise self._fail(BackendError(f"UR {self.host}: expected 6 joints. Got: q {q.tolist()}, qd {qd.tolist()}"))
        now = self._clock()
        if self._last_t is not None and t <= self._last_t:
            if now - self._last_change_s > self.lost_after_s:
                msg = f"UR {self.host}: no new state for {now - self._last_change_s:.3f} s (lost_after_s)"
                raise self._fail(ConnectionLostError(msg))
            self._stale_reads += 1
        else:
            self._last_t, self._last_change_s = t, now
        self._reads += 1
        self._last_state = RobotState(q, qd, t)
        return self._last_state

    def _control_error(self, what: str) -> BackendError:
        """Why a control call returned False: a stop, a lost link, stalled outputs, or else a refusal."""
        safety = self._safety_stopped(SAFETY_SETTLE_S)
        if safety == "emergency_stop":
            return self._fail(EmergencyStopError(f"UR {self.host}: {what} returned False (emergency stop)"))
        if safety == "protective_stop":
            return self._fail(ProtectiveStopError(f"UR {self.host}: {what} returned False (protective stop)"))
        if self._ctrl is None or not self._call("isConnected", self._ctrl.isConnected):
            return self._fail(ConnectionLostError(f"UR {self.host}: {what} returned False (control link lost)"))
        stalled = self._outputs_stalled()
        if stalled > self.stalled_after_s:
            msg = f"UR {self.host}: {what} returned False (the controller's outputs stalled for {stalled:.3f} s)"
            return self._fail(ConnectionLostError(msg))
        if self.watchdog_hz is not None and self._program_ended():
            period = 1.0 / self.watchdog_hz
            msg = f"UR {self.host}: {what} returned False: the control program has ended (the RTDE watchdog ends it"
            msg += f" after {period:.3g} s without a command; connect() uploads it again)"
            return self._fail(BackendError(msg))
        return self._fail(BackendError(f"UR {self.host}: {what} returned False (control script not running?)"))

    def send(self, command: JointCommand) -> None:
        """``servoJ`` to ``command.q`` [rad] with the :class:`ServoConfig`; see the module docs."""
        if self._ctrl is None:
            raise self._fail(BackendError(f"UR {self.host}: {NOT_CONNECTED} (send needs RTDEControlInterface)"))
        if not self._connected:
            raise self._fail(ConnectionLostError(f"UR {self.host}: not connected (call connect() first)"))
        try:
            q = np.asarray(command.q, dtype=float)
        except (AttributeError, TypeError, ValueError) as exc:
            raise self._fail(BackendError(f"UR {self.host}: malformed command: {exc}")) from exc
        if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
            raise self._fail(BackendError(f"UR {self.host}: command must be 6 finite values [rad]. Got: {q.tolist()}"))
        self._check_reseed(q, self._seed_q, self.reseed_tolerance_rad, f"UR {self.host}")
        if self.watchdog_hz is not None and not self._watchdog_armed:
            if not self._call("setWatchdog", self._ctrl.setWatchdog, self.watchdog_hz):
                raise self._control_error("setWatchdog")
            self._watchdog_armed = True
        s = self.servo
        args = (q.tolist(), s.speed_rad_s, s.acceleration_rad_s2, s.time_s, s.lookahead_time_s, s.gain)
        # Checked again right before the call (read_state checked it at the cycle's start): ur-rtde 1.6.5 can
        # crash in a servoJ that runs while its own thread tears down a link the controller closed.
        if not self._call("isConnected", self._ctrl.isConnected):
            raise self._fail(ConnectionLostError(f"UR {self.host}: the RTDE control connection is lost"))
        if not self._call("servoJ", self._ctrl.servoJ, *args):
            raise self._control_error("servoJ")
        self._seed_q = None
        self._streaming = True
        qd = np.asarray(getattr(command, "qd", np.zeros(N_JOINTS)), dtype=float)
        self._last_sent = (q.copy(), qd.copy() if qd.shape == (N_JOINTS,) and np.all(np.isfinite(qd)) else None)
        self._sends += 1

    def stop(self) -> None:
        """``servoStop`` at ``stop_deceleration_rad_s2``, blocking until the arm is at rest; see "Stopping" in
        the module docs. Raises when the stop cannot be confirmed (no control interface, a lost link, stalled
        outputs, a control script that is not running); returns without error when the robot's safety system
        has halted the arm already (protective or emergency stop)."""
        self._stops += 1
        if self._ctrl is None:
            raise self._fail(BackendError(f"UR {self.host}: {NOT_CONNECTED}: stop cannot reach the robot"))
        if self._lost or not self._connected:
            raise self._fail(ConnectionLostError(f"UR {self.host}: the link is lost: stop cannot reach the robot"))
        ctrl_up = self._call("isConnected", self._ctrl.isConnected)
        rx_up = self._rx is not None and self._call("isConnected", self._rx.isConnected)
        if not (ctrl_up and rx_up):
            link = "control" if not ctrl_up else "receive"
            msg = f"UR {self.host}: the {link} link is lost: stop cannot reach the robot"
            raise self._fail(ConnectionLostError(msg))
        decel = self.servo.stop_deceleration_rad_s2
        stalled = self._await_outputs(self.stalled_after_s)
        if stalled > 0.0:
            targets = self._brake_open_loop() if stalled < OPEN_LOOP_BRAKE_MAX_STALL_S else 0
            self._streaming = False
            how = (
                f"braked open-loop instead: {targets} servoJ targets from the last command to rest at {decel} rad/s^2"
                if targets
                else "no command sent (the arm holds the last servoJ target)"
            )
            msg = (
                f"UR {self.host}: the controller's outputs stalled for {stalled:.3f} s: servoStop cannot be "
                f"confirmed (ur-rtde would block until its receive timeout, then reconnect on its own); {how}; "
                "not confirmed"
            )
            raise self._fail(ConnectionLostError(msg))
        if self._watchdog_armed:  # no commands flow during the blocking servoStop
            self._watchdog_armed = False
            self._bounded("setWatchdog", self._ctrl.setWatchdog, WATCHDOG_IDLE_HZ)
        if self._bounded("servoStop", self._ctrl.servoStop, decel) is not False:
            self._streaming = False
            return
        if self._safety_stopped(SAFETY_SETTLE_S):
            self._streaming = False  # the safety system has halted the arm: nothing is left to stop
            return
        if self._ctrl is not None and self._call("isConnected", self._ctrl.isConnected):
            self._bounded("stopJ", self._ctrl.stopJ, decel)  # best effort; returns None in ur-rtde 1.6
        self._streaming = False
        raise self._control_error("servoStop")

    def close(self) -> None:
        """Stop the arm if it was streaming (an error there is recorded, not raised), then disconnect."""
        if self._streaming and self._ctrl is not None:
            with contextlib.suppress(BackendError):
                self.stop()
        self._disconnect()
        self._connected = False
        self._streaming = False

    def health(self) -> BackendHealth:
        """The link, the safety state and the counters."""
        faults = []
        if self._lost:
            faults.append("connection_lost")
        if self._safety:
            faults.append("protective_stop")
        if self._connected and self._last_t is not None and self._clock() - self._last_change_s > self.stalled_after_s:
            faults.append("stalled")
        return self._health(self._connected, tuple(faults))
