"""The simulated controller, :class:`URSimulator`: its state, the program it runs, fault injection, and the
threads that serve RTDE (:class:`~hil.ur_sim.rtde.RTDEServer`), the dashboard
(:class:`~hil.ur_sim.dashboard.DashboardServer`) and the script port
(:class:`~hil.ur_sim.script.ScriptPortServer`).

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

Threading: one thread accepts per port; each RTDE client gets a reader thread and, once started, a sender
thread; each dashboard and script-port client a thread; one controller thread runs every 2 ms (the arm's
speed check, the script's blocking commands and watchdog). All threads are daemons and end on
:meth:`URSimulator.close`.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable, Sequence

import numpy as np

from hil.ur_sim.arm import (
    CONTROL_PERIOD_S,
    SAFETY_EMERGENCY_STOP,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE_STOP,
    ServoArm,
    StateSource,
    _vector6,
)
from hil.ur_sim.dashboard import DashboardServer
from hil.ur_sim.rtde import RTDEServer, _Client
from hil.ur_sim.script import (
    _PROGRAM_START,
    CMD_STOP_SCRIPT,
    CONTROL_SCRIPT_NAME,
    ControlScript,
    ScriptPortServer,
)
from hil.ur_sim.wire import _REGISTER, rtde_type


class URSimulator(RTDEServer, DashboardServer, ScriptPortServer):
    """A simulated UR e-Series controller; see :mod:`hil.ur_sim`.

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
