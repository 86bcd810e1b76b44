"""The RTDE server (30004): recipes, input packages and the output stream, mixed into :class:`URSimulator`.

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
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

from hil.ur_sim.arm import (
    JOINT_MODE_RUNNING,
    ROBOT_MODE_RUNNING,
    ROBOT_STATUS_POWER_ON,
    ROBOT_STATUS_PROGRAM_RUNNING,
    RUNTIME_STATE_PLAYING,
    RUNTIME_STATE_STOPPED,
    _safety_mode,
)
from hil.ur_sim.wire import (
    _INPUT_PREFIXES,
    HEADER,
    RTDE_CONTROL_PACKAGE_PAUSE,
    RTDE_CONTROL_PACKAGE_SETUP_INPUTS,
    RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS,
    RTDE_CONTROL_PACKAGE_START,
    RTDE_DATA_PACKAGE,
    RTDE_GET_URCONTROL_VERSION,
    RTDE_REQUEST_PROTOCOL_VERSION,
    RTDE_TEXT_MESSAGE,
    TYPE_FORMATS,
    _width,
    _zero,
    rtde_type,
)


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


class RTDEServer:
    """The RTDE server of :class:`~hil.ur_sim.simulator.URSimulator`, which mixes it in (it serves the simulator's
    state and registers and hands input packages to its program)."""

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
