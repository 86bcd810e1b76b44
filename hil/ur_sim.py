"""A simulated UR e-Series controller on loopback: RTDE (30004) and a minimal dashboard (29999).

It speaks enough of RTDE protocol version 2 that the unmodified ``rtde_receive.RTDEReceiveInterface`` of
``ur-rtde`` connects, negotiates, sets up its output recipe, starts, and receives data packages:

* header: big-endian ``uint16 size`` (header included) + ``uint8 type``;
* ``'V'`` request protocol version (``uint16``) -> ``'V'`` ``uint8 accepted`` (versions 1 and 2);
* ``'v'`` get URControl version -> ``'v'`` four ``uint32`` (major, minor, bugfix, build);
* ``'O'`` setup outputs (v2: ``double frequency`` [Hz] + comma-separated names) -> ``'O'`` ``uint8 recipe id``
  + comma-separated types, each field answered with its real RTDE type (:data:`RTDE_OUTPUT_TYPES`, and the
  ``*_register_N`` patterns), ``NOT_FOUND`` for names the controller does not know (as a real one does);
* ``'I'`` setup inputs -> ``'I'`` ``uint8 recipe id`` + types (values sent in ``'U'`` packages are kept in
  :attr:`URSimulator.inputs`);
* ``'S'`` start / ``'P'`` pause -> ``uint8 accepted``; after a start, ``'U'`` output packages (``uint8 recipe id``
  + the fields, big-endian) at the recipe's frequency (at most :attr:`URSimulator.max_frequency_hz`).

The arm: joint positions and velocities come from a :class:`StateSource` sampled at the package's timestamp
(the controller's uptime [s] since :meth:`URSimulator.start`). The default :class:`IntegratorSource` holds the
arm at rest at ``q0`` and integrates a constant velocity set with :meth:`URSimulator.set_state`. ``target_q``/
``target_qd`` mirror the actual ones; Cartesian fields, currents and the like are zeros.

Fault injection (thread-safe, takes effect at the next package):

* :meth:`~URSimulator.protective_stop`, :meth:`~URSimulator.emergency_stop`, :meth:`~URSimulator.clear_faults`,
  or any :meth:`~URSimulator.set_safety_status_bits` (bit numbers in :data:`SAFETY_BIT`); the arm is held
  where it is while stopped; ``safety_mode``/``safety_status``/``robot_mode``/``runtime_state`` follow;
* :meth:`~URSimulator.stall`: stop sending output packages while the sockets stay open;
* :meth:`~URSimulator.drop_connections`: close every client socket now; ``refuse=True`` also closes every
  new connection as soon as it is accepted (until :meth:`~URSimulator.accept_connections`).

The dashboard answers ``robotmode``, ``safetystatus``, ``safetymode``, ``programState``, ``running``,
``is in remote control``, ``PolyscopeVersion``, ``unlock protective stop`` (clears a protective stop, as on
a real robot), ``close safety popup``, ``power on``/``brake release``/``power off``, ``stop``, ``quit``;
anything else gets ``could not understand: '...'``.

Not simulated: the control interface's script (URScript is not interpreted; see ``hil/README.md``), the
primary/secondary/real-time interfaces (30001-30003), the RTDE watchdog, the ~10 s disconnect of a client
that does not read.

In-process use with ``ur-rtde``: its constructors and blocking calls hold the GIL (they are pybind11 calls that
do not release it), so an :class:`URSimulator` in the same process never gets to answer and the client hangs.
Run it in a child process with :class:`URSimProcess` (same fault-injection methods, over a pipe), or as
``python -m hil.ur_sim``. ``ur-rtde`` 1.6.5's ``RTDEReceiveInterface`` always connects to port 30004; to run
several simulators side by side, give each its own loopback address (any of 127.0.0.0/8 on Linux).

Threading: one thread accepts per port; each RTDE client gets a reader thread and, once started, a sender
thread; each dashboard client a thread. All threads are daemons and end on :meth:`URSimulator.close`.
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
ROBOT_STATUS_POWER_ON = 1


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


# -- the server -------------------------------------------------------------------------------------------------


@dataclass
class _Recipe:
    recipe_id: int
    names: list[str]
    fmt: struct.Struct
    period_s: float
    next_s: float = 0.0


@dataclass
class _Client:
    sock: socket.socket
    address: tuple[str, int]
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    outputs: list[_Recipe] = field(default_factory=list)
    inputs: dict[int, tuple[list[str], struct.Struct]] = field(default_factory=dict)
    protocol: int = 1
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
        q0: Start joint positions [rad], shape (6,) (the arm at rest).
        source: Where the joint state comes from (default :class:`IntegratorSource` at ``q0``).
        max_frequency_hz: Highest output rate [Hz] (500 on e-Series); a recipe asking more gets this.
        controller_version: (major, minor, bugfix, build) answered to ``'v'``.
        log: Called with one line per request (``None``: silent).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        rtde_port: int = 30004,
        dashboard_port: int | None = 29999,
        q0: Sequence[float] = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0),
        source: StateSource | None = None,
        max_frequency_hz: float = 500.0,
        controller_version: tuple[int, int, int, int] = (5, 11, 0, 0),
        log: Callable[[str], None] | None = None,
    ) -> None:
        if not (math.isfinite(max_frequency_hz) and max_frequency_hz > 0):
            raise ValueError(f"max_frequency_hz must be a finite number > 0 [Hz]. Got: {max_frequency_hz!r}")
        self.host = host
        self._ports = {"rtde": rtde_port, "dashboard": dashboard_port}
        self.source: StateSource = IntegratorSource(_vector6(q0, "q0")) if source is None else source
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
        self._next_recipe = 1
        self.packages_sent = 0

    # -- life cycle ---------------------------------------------------------------------------------------------

    @property
    def rtde_port(self) -> int:
        """The RTDE port listened on (known after :meth:`start` when 0 was asked)."""
        return int(self._ports["rtde"] or 0)

    @property
    def dashboard_port(self) -> int | None:
        """The dashboard port listened on, or ``None`` when there is no dashboard."""
        return self._ports["dashboard"]

    def now(self) -> float:
        """Controller time [s]: seconds since :meth:`start` (the ``timestamp`` field)."""
        return time.monotonic() - self._t0

    def start(self) -> URSimulator:
        """Listen on the ports and serve in background threads; returns self."""
        if self._running:
            return self
        self._t0 = time.monotonic()
        self._running = True
        for name, serve in (("rtde", self._serve_rtde), ("dashboard", self._serve_dashboard)):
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
        mode stops the arm where it is (velocity 0)."""
        if not isinstance(bits, int) or not 0 <= bits < 1 << 32:
            raise ValueError(f"bits must be an int in [0, 2**32). Got: {bits!r}")
        if bits & ~0b11:
            q, _ = self.state()
            self.source.set_state(q, np.zeros(6), self.now())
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

    @property
    def client_count(self) -> int:
        """Connected clients (RTDE and dashboard)."""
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
            recipe = _Recipe(self._next_recipe, names, fmt, 1.0 / frequency)
            self._next_recipe = self._next_recipe % 255 + 1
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
            recipe_id = self._next_recipe
            self._next_recipe = self._next_recipe % 255 + 1
            client.inputs[recipe_id] = (names, struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in types if t)))
        answer = ",".join(t or "NOT_FOUND" for t in types)
        client.send(RTDE_CONTROL_PACKAGE_SETUP_INPUTS, struct.pack(">B", recipe_id) + answer.encode())

    def _receive_inputs(self, client: _Client, payload: bytes) -> None:
        recipe = client.inputs.get(payload[0]) if payload else None
        if recipe is None:
            self._say(f"U for unknown input recipe {payload[:1]!r}")
            return
        names, fmt = recipe
        flat = list(fmt.unpack(payload[1 : 1 + fmt.size]))
        for name in names:
            zero = _zero(rtde_type(name) or "DOUBLE")
            n = len(zero) if isinstance(zero, list) else 1
            value = flat[:n] if n > 1 else flat[0]
            del flat[:n]
            self.inputs[name] = value

    def _values(self, t_s: float) -> dict[str, object]:
        q, qd = self.source.sample(t_s)
        bits = self._safety_bits
        stopped = bool(bits & ~0b11)
        mode = _safety_mode(bits)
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
            "runtime_state": RUNTIME_STATE_STOPPED,
            "robot_status_bits": ROBOT_STATUS_POWER_ON,
            "safety_status_bits": bits,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0,
            "joint_temperatures": [30.0] * 6,
        }
        values.update(self._registers)
        return values

    def _package(self, recipe: _Recipe, values: dict[str, object]) -> bytes:
        flat: list[object] = [recipe.recipe_id]
        for name in recipe.names:
            rtde = rtde_type(name) or "DOUBLE"
            value = values.get(name, _zero(rtde))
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
                        continue
                    values = self._values(now) if values is None else values
                    client.send(RTDE_DATA_PACKAGE, self._package(recipe, values))
                    self.packages_sent += 1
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
        if low == "programstate":
            return "STOPPED <unnamed>"
        if low == "running":
            return "Program running: false"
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
            return "Stopped"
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
    "output_requests",
    "inputs",
)


def _child(conn: Connection, kwargs: dict[str, object]) -> None:
    try:
        sim = URSimulator(**kwargs).start()  # type: ignore[arg-type]
    except Exception as exc:  # reported to the parent, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ok", (sim.rtde_port, sim.dashboard_port)))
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
        self.rtde_port, self.dashboard_port = value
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
        description="A simulated UR e-Series controller on loopback: RTDE and a minimal dashboard server.",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--rtde-port", type=int, default=30004, help="RTDE port (default 30004; 0: any free)")
    parser.add_argument("--dashboard-port", type=int, default=29999, help="dashboard port (default 29999; -1: off)")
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
        max_frequency_hz=args.max_frequency,
        controller_version=(version[0], version[1], version[2], version[3]),
        log=print if args.verbose else None,
        **kwargs,  # type: ignore[arg-type]
    )
    sim.start()
    print(f"ur_sim: RTDE on {sim.host}:{sim.rtde_port}, dashboard on {sim.dashboard_port} (Ctrl-C to stop)")
    sim.serve_forever()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
