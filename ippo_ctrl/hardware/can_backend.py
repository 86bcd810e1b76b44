"""CiA 402 servo drives (one per joint) in cyclic synchronous position mode over CANopen, through ``python-can``.

``python-can`` is imported in :meth:`CANBackend.connect`. The wire protocol (:mod:`ippo_ctrl.hardware.cia402`,
REFERENCE §5): NMT, SYNC, RPDO1 = controlword + target position [counts], TPDO1 = statusword + actual
position [counts], heartbeats. The drives must be configured (by their own tools or SDO, not done here) for
mode 8 (CSP), synchronous PDO1 with that mapping, and a heartbeat producer time below ``heartbeat_timeout_s``.

**Connect**: NMT start to each node; wait (``enable_timeout_s`` [s]) for every node's heartbeat to say
operational; one SYNC to read every actual position; then walk each drive through the power state machine
(shutdown 0x06 -> switch on 0x07 -> enable operation 0x0F), one SYNC per step, with the target position set
to the drive's own actual position so enabling never moves it. A node in fault raises
:class:`~ippo_ctrl.hardware.BackendError` naming it, unless ``reset_faults=True`` (then a fault reset, 0x80,
is sent: only do that once the cause is known). A node missing or not enabled within the timeout raises too.

**Cycle** (the :class:`~ippo_ctrl.hardware.ControlLoop` order): :meth:`~CANBackend.read_state` waits at most
``tpdo_timeout_s`` [s] for the TPDO1 of every node answering the last SYNC; when all came it returns a fresh
:class:`~ippo_ctrl.control.controller.RobotState`: ``q`` = counts / ``counts_per_rad`` [rad], ``qd`` the finite
difference of the last two fresh states [rad/s] (0 on the first), ``t`` = SYNC number x ``sync_period_s`` [s]
(the bus's own time base); otherwise the previous state again (same ``t``: stale). :meth:`~CANBackend.send`
writes RPDO1 (0x0F + ``round(q * counts_per_rad)``) to every node, then one SYNC: the drives apply the targets
together and answer with their TPDOs.

**Errors**, raised by ``read_state`` and ``send``: a node without a heartbeat for ``heartbeat_timeout_s`` [s]
(wall time, measured when frames are read: each call reads the bus) -> :class:`ConnectionLostError` naming
it; a statusword fault bit -> :class:`BackendError` ``"CAN node N: drive fault (statusword 0x...)"``; a node
that leaves operation enabled, leaves NMT operational or reboots (boot-up message) -> :class:`BackendError`
naming it; a bus error (``can.CanError``) -> :class:`ConnectionLostError`.

**Stop**: :meth:`~CANBackend.stop` sends quick stop (0x02) to every node and a SYNC (the drives stop on their
own, with their quick-stop deceleration, and stay in "quick stop active"). After it, :meth:`~CANBackend.send`
refuses and ``health().connected`` is False until :meth:`~CANBackend.connect`. :meth:`~CANBackend.close`
stops if streaming, sends NMT stop to each node and shuts the bus down.

**Reconnect policy**: the backend never retries or re-enables on its own. Every failure is raised; the
caller (the ``ControlLoop``: it ends the run and calls ``stop``) decides. :meth:`~CANBackend.connect` after a
stop, a fault or a lost node runs the whole bring-up again (a fresh bus if the old one was shut down, NMT
start, the walk, the targets seeded from the measured positions), and the first :meth:`~CANBackend.send`
after it must lie within ``reseed_tolerance_rad`` [rad] of the measured ``q`` on every joint, so a
controller that kept integrating an old command cannot make the arm jump. Faults are not reset unless asked.

Use one backend from one thread (no lock; the bus is read on the caller's thread, no Notifier thread).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from ippo_ctrl.control import JointCommand, RobotState
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.hardware import cia402 as c
from ippo_ctrl.hardware.backend import Backend, BackendHealth
from ippo_ctrl.hardware.errors import BackendError, ConnectionLostError


def _finite(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _import_can() -> Any:
    try:
        import can
    except ImportError as exc:
        raise BackendError(f"python-can is not installed (pip install python-can): {exc}") from exc
    return can


class CANBackend(Backend):
    """CiA 402 drives over CANopen (python-can); see the module docs (reconnect policy included).

    Args:
        interface: python-can interface (``"virtual"``, ``"socketcan"``, ``"udp_multicast"``, ...).
        channel: Bus channel (``"vcan0"``, ``"can0"``, a virtual bus name).
        node_ids: The drives' node ids, in joint order (1-127, distinct).
        counts_per_rad: Position encoder resolution [counts/rad] (default 2**20 / (2 pi)).
        sync_period_s: The SYNC period [s]: the time base of the returned states (the control period).
        heartbeat_timeout_s: A node silent this long [s] is lost (> the drives' heartbeat producer time).
        tpdo_timeout_s: How long [s] ``read_state`` waits for the TPDOs answering a SYNC (default half a
            period) before returning the previous state as stale.
        enable_timeout_s: Time [s] ``connect`` allows for the heartbeats and the walk to operation enabled.
        reset_faults: Let ``connect`` send a fault reset to drives in fault (else it raises).
        reseed_tolerance_rad: Largest distance [rad] per joint of the first command after ``connect`` from
            the measured ``q``.
        bus_kwargs: Extra keyword arguments for ``can.Bus``.
        bus_factory: Builds the bus instead of ``can.Bus(interface=..., channel=..., **bus_kwargs)`` (tests).
        clock: Wall clock [s] for the timeouts (``time.monotonic``).
    """

    def __init__(
        self,
        interface: str = "virtual",
        channel: str = "ippo",
        node_ids: Iterable[int] = (1, 2, 3, 4, 5, 6),
        counts_per_rad: float = c.DEFAULT_COUNTS_PER_RAD,
        sync_period_s: float = 0.002,
        heartbeat_timeout_s: float = 0.25,
        tpdo_timeout_s: float | None = None,
        enable_timeout_s: float = 2.0,
        reset_faults: bool = False,
        reseed_tolerance_rad: float = 0.05,
        bus_kwargs: Mapping[str, Any] | None = None,
        bus_factory: Callable[[], Any] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        ids = tuple(node_ids)
        if not ids or not all(isinstance(i, int) and 1 <= i <= 127 for i in ids) or len(set(ids)) != len(ids):
            raise ConfigurationError(f"node_ids must be distinct ints in 1-127. Got: {ids!r}")
        tpdo_timeout_s = 0.5 * sync_period_s if tpdo_timeout_s is None else tpdo_timeout_s
        for name, value in (
            ("counts_per_rad", counts_per_rad),
            ("sync_period_s", sync_period_s),
            ("heartbeat_timeout_s", heartbeat_timeout_s),
            ("tpdo_timeout_s", tpdo_timeout_s),
            ("enable_timeout_s", enable_timeout_s),
            ("reseed_tolerance_rad", reseed_tolerance_rad),
        ):
            if not (_finite(value) and value > 0):
                raise ConfigurationError(f"{name} must be a finite number > 0. Got: {value!r}")
        self.interface, self.channel = interface, channel
        self.node_ids = ids
        self.counts_per_rad = float(counts_per_rad)
        self.sync_period_s = float(sync_period_s)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.tpdo_timeout_s = float(tpdo_timeout_s)
        self.enable_timeout_s = float(enable_timeout_s)
        self.reset_faults = bool(reset_faults)
        self.reseed_tolerance_rad = float(reseed_tolerance_rad)
        self._bus_kwargs = dict(bus_kwargs or {})
        self._bus_factory = bus_factory
        self._clock = clock
        self._can: Any = None
        self._bus: Any = None
        n = len(ids)
        self._index = {node: k for k, node in enumerate(ids)}
        self._statusword = np.zeros(n, dtype=np.int64)
        self._counts = np.zeros(n, dtype=np.int64)
        self._seen = np.zeros(n, dtype=bool)  # a TPDO came from this node since connect
        self._heartbeat_s = np.zeros(n)  # when each node's last heartbeat was read [s, clock]
        self._nmt = np.full(n, -1, dtype=np.int64)
        self._answered: set[int] = set()
        self._awaiting = False  # a SYNC is out whose TPDOs have not all come
        self._rebooted: set[int] = set()
        self._syncs = 0
        self._enabled = False  # drives in operation enabled, accepting commands
        self._streaming = False
        self._lost = False
        self._drive_fault = False
        self._stalled = False
        self._seed_q: np.ndarray | None = None
        self._state: RobotState | None = None
        self._reset_counters()

    # -- bus I/O ---------------------------------------------------------------------------------------------

    def _fail(self, exc: Exception) -> Exception:
        if isinstance(exc, ConnectionLostError):
            self._lost = True
            self._enabled = False
        return super()._fail(exc)

    def _send_frame(self, cob: int, data: bytes) -> None:
        try:
            self._bus.send(self._can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        except self._can.CanError as exc:
            raise self._fail(ConnectionLostError(f"CAN {self.channel}: send {cob:#05x} failed: {exc}")) from exc

    def _on_frame(self, msg: Any) -> None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return
        cob, data = msg.arbitration_id, bytes(msg.data)
        base, node = cob & 0x780, cob & 0x7F
        k = self._index.get(node)
        if k is None:
            return
        if base == c.COB_TPDO1 and len(data) == c.PDO1.size:
            self._statusword[k], self._counts[k] = c.PDO1.unpack(data)
            self._seen[k] = True
            if self._awaiting:
                self._answered.add(node)
        elif base == c.COB_HEARTBEAT and len(data) >= 1:
            self._heartbeat_s[k] = self._clock()
            self._nmt[k] = data[0] & 0x7F
            if data[0] == c.NMT_BOOT_UP:
                self._rebooted.add(node)

    def _pump(self, wait_s: float = 0.0) -> bool:
        """Read every frame waiting; with ``wait_s`` > 0, keep reading until all nodes answered the last SYNC
        or ``wait_s`` [s] passed. Returns whether they all answered."""
        deadline = self._clock() + wait_s
        while True:
            done = self._awaiting and len(self._answered) == len(self.node_ids)
            timeout = max(deadline - self._clock(), 0.0) if (self._awaiting and not done) else 0.0
            try:
                msg = self._bus.recv(timeout=timeout)
            except self._can.CanError as exc:
                raise self._fail(ConnectionLostError(f"CAN {self.channel}: recv failed: {exc}")) from exc
            if msg is None:
                break
            self._on_frame(msg)
        if self._awaiting and len(self._answered) == len(self.node_ids):
            self._awaiting = False
            return True
        return False

    def _sync(self, controlwords: Iterable[int] | None, targets: Iterable[int] | None) -> None:
        """RPDO1 to every node (unless ``controlwords`` is None), then a SYNC."""
        self._pump()
        if controlwords is not None and targets is not None:
            for node, word, target in zip(self.node_ids, controlwords, targets, strict=True):
                self._send_frame(c.COB_RPDO1 + node, c.PDO1.pack(int(word), int(target)))
        self._answered = set()
        self._awaiting = True
        self._send_frame(c.COB_SYNC, b"")
        self._syncs += 1

    def _names(self, ks: Iterable[int]) -> str:
        return ", ".join(
            f"node {self.node_ids[k]} ({c.state_of(int(self._statusword[k]))}, statusword {self._statusword[k]:#06x})"
            for k in ks
        )

    def _check(self, require_enabled: bool) -> None:
        """Heartbeats, reboots and statuswords; raises the first problem, naming the node."""
        now = self._clock()
        timeout = self.heartbeat_timeout_s
        silent = [n for k, n in enumerate(self.node_ids) if now - self._heartbeat_s[k] > timeout]
        if silent:
            age = max(now - self._heartbeat_s[self._index[n]] for n in silent)
            names = ", ".join(f"node {n}" for n in silent)
            raise self._fail(
                ConnectionLostError(f"CAN {names}: no heartbeat for {age:.3f} s (> {self.heartbeat_timeout_s} s)")
            )
        if self._rebooted:
            names = ", ".join(f"node {n}" for n in sorted(self._rebooted))
            self._enabled = False
            raise self._fail(BackendError(f"CAN {names}: rebooted (boot-up message); call connect()"))
        not_operational = [n for k, n in enumerate(self.node_ids) if self._nmt[k] != c.NMT_OPERATIONAL]
        if not_operational:
            k = self._index[not_operational[0]]
            nmt = c.NMT_STATE_NAMES.get(int(self._nmt[k]), f"{self._nmt[k]:#x}")
            self._enabled = False
            raise self._fail(BackendError(f"CAN node {not_operational[0]}: left NMT operational ({nmt})"))
        faulted = [k for k in range(len(self.node_ids)) if self._seen[k] and c.is_fault(int(self._statusword[k]))]
        if faulted:
            self._drive_fault, self._enabled = True, False
            raise self._fail(BackendError(f"CAN {self._names(faulted)}: drive fault"))
        if require_enabled:
            off = [k for k in range(len(self.node_ids)) if c.state_of(int(self._statusword[k])) != "operation_enabled"]
            if off:
                self._enabled = False
                raise self._fail(BackendError(f"CAN {self._names(off)}: not in operation enabled"))

    # -- Backend ---------------------------------------------------------------------------------------------

    @property
    def statuswords(self) -> tuple[int, ...]:
        """The last statusword read from each node, in joint order."""
        return tuple(int(s) for s in self._statusword)

    @property
    def states(self) -> tuple[str, ...]:
        """The CiA 402 state of each node from its last statusword, in joint order."""
        return tuple(c.state_of(int(s)) for s in self._statusword)

    def connect(self) -> None:
        """NMT start, then walk every drive to operation enabled (see the module docs); idempotent while the
        drives are enabled."""
        if self._enabled and not self._lost:
            return
        self._can = _import_can()
        if self._bus is None:
            try:
                make = self._bus_factory or (
                    lambda: self._can.Bus(interface=self.interface, channel=self.channel, **self._bus_kwargs)
                )
                self._bus = make()
            except (self._can.CanError, OSError, ValueError) as exc:
                raise self._fail(ConnectionLostError(f"CAN {self.interface}:{self.channel}: {exc}")) from exc
        self._lost = self._drive_fault = self._stalled = self._streaming = self._enabled = False
        self._rebooted.clear()
        self._seen[:] = False
        self._nmt[:] = -1
        self._awaiting = False
        start = self._clock()
        deadline = start + self.enable_timeout_s
        self._heartbeat_s[:] = start
        self._pump()
        self._rebooted.clear()  # boot-ups before our NMT start are expected
        for node in self.node_ids:
            self._send_frame(c.COB_NMT, bytes([c.NMT_START, node]))
        while not np.all(self._nmt == c.NMT_OPERATIONAL):
            if self._clock() > deadline:
                missing = [n for k, n in enumerate(self.node_ids) if self._nmt[k] != c.NMT_OPERATIONAL]
                msg = f"CAN nodes {missing}: no operational heartbeat within {self.enable_timeout_s} s of NMT start"
                raise self._fail(ConnectionLostError(msg))
            time.sleep(0.002)
            self._pump()
        self._rebooted.clear()
        self._walk(deadline)
        self._enabled = True
        self._state = None
        self._state = self._make_state()
        self._seed_q = self._state.q.copy()

    def _walk(self, deadline: float) -> None:
        """SYNCs until every drive reports operation enabled (the targets held at the actual positions)."""
        self._sync(None, None)  # read the actual positions and states first
        last_word = np.full(len(self.node_ids), -1)
        while True:
            if not self._pump(max(deadline - self._clock(), 0.0)):
                missing = [n for k, n in enumerate(self.node_ids) if n not in self._answered]
                raise self._fail(ConnectionLostError(f"CAN nodes {missing}: no TPDO1 answered the SYNC"))
            states = self.states
            if all(s == "operation_enabled" for s in states):
                return
            if self._clock() > deadline:
                off = [k for k, s in enumerate(states) if s != "operation_enabled"]
                msg = f"CAN {self._names(off)}: not in operation enabled within {self.enable_timeout_s} s"
                raise self._fail(BackendError(msg))
            words = []
            for k, state in enumerate(states):
                word = c.TOWARD_ENABLED[state]
                if state == "fault":
                    if not self.reset_faults:
                        msg = (
                            f"CAN {self._names([k])}: drive fault; fix the cause, then connect with "
                            "reset_faults=True to send a fault reset"
                        )
                        self._drive_fault = True
                        raise self._fail(BackendError(msg))
                    word = c.CW_FAULT_RESET if last_word[k] == c.CW_DISABLE_VOLTAGE else c.CW_DISABLE_VOLTAGE
                words.append(word)
                last_word[k] = word
            self._sync(words, self._counts.copy())

    def _make_state(self) -> RobotState:
        q = self._counts / self.counts_per_rad
        t = self._syncs * self.sync_period_s
        prev = self._state
        qd = np.zeros_like(q) if prev is None or t <= prev.t else (q - prev.q) / (t - prev.t)
        return RobotState(q, qd, t)

    def read_state(self) -> RobotState:
        """The positions [rad] answering the last SYNC, their finite-difference velocity [rad/s] and the SYNC
        time [s]; the previous state (stale) if not every TPDO came within ``tpdo_timeout_s``."""
        if self._bus is None or self._state is None:
            raise self._fail(ConnectionLostError(f"CAN {self.channel}: not connected (call connect() first)"))
        fresh = self._pump(self.tpdo_timeout_s) if self._awaiting else False
        self._check(require_enabled=self._enabled and self._streaming)
        if fresh:
            self._state = self._make_state()
            self._stalled = False
        elif self._awaiting:
            self._stalled = True
            self._stale_reads += 1
        self._reads += 1
        return self._state

    def send(self, command: JointCommand) -> None:
        """RPDO1 (enable operation + ``round(command.q * counts_per_rad)`` [counts]) to every node, then SYNC."""
        if self._bus is None or self._lost:
            raise self._fail(ConnectionLostError(f"CAN {self.channel}: not connected (call connect() first)"))
        if not self._enabled:
            raise self._fail(BackendError(f"CAN {self.channel}: drives not enabled (stopped or faulted); connect()"))
        try:
            q = np.asarray(command.q, dtype=float)
        except (AttributeError, TypeError, ValueError) as exc:
            raise self._fail(BackendError(f"CAN {self.channel}: malformed command: {exc}")) from exc
        n = len(self.node_ids)
        if q.shape != (n,) or not np.all(np.isfinite(q)):
            raise self._fail(BackendError(f"CAN {self.channel}: command must be {n} finite values [rad]. Got: {q}"))
        counts = np.round(q * self.counts_per_rad)
        if np.any(counts < c.INT32_MIN) or np.any(counts > c.INT32_MAX):
            raise self._fail(BackendError(f"CAN {self.channel}: command {q.tolist()} rad overflows int32 counts"))
        self._check_reseed(q, self._seed_q, self.reseed_tolerance_rad, f"CAN {self.channel}")
        self._pump()
        self._check(require_enabled=self._streaming)
        self._sync([c.CW_ENABLE_OPERATION] * n, counts.astype(np.int64))
        self._seed_q = None
        self._streaming = True
        self._sends += 1

    def stop(self) -> None:
        """Quick stop (0x02) to every node, then a SYNC; waits up to ``tpdo_timeout_s`` for the answers.
        Raises when the bus cannot carry it (the drives' own heartbeat consumers must then stop them)."""
        self._stops += 1
        if self._bus is None:
            raise self._fail(BackendError(f"CAN {self.channel}: not connected: stop cannot reach the drives"))
        self._enabled = self._streaming = False
        self._sync([c.CW_QUICK_STOP] * len(self.node_ids), self._counts.copy())
        if self._pump(self.tpdo_timeout_s):
            self._state = self._make_state()

    def close(self) -> None:
        """Quick stop if streaming (an error there is recorded, not raised), NMT stop, shut the bus down."""
        if self._bus is None:
            return
        with contextlib.suppress(BackendError):
            if self._streaming or self._enabled:
                self.stop()
            for node in self.node_ids:
                self._send_frame(c.COB_NMT, bytes([c.NMT_STOP, node]))
        with contextlib.suppress(Exception):
            self._bus.shutdown()
        self._bus = None
        self._enabled = self._streaming = False

    def health(self) -> BackendHealth:
        """``connected``: the drives are enabled and accept commands; faults and counters."""
        faults = []
        if self._lost:
            faults.append("connection_lost")
        if self._stalled:
            faults.append("stalled")
        if self._drive_fault:
            faults.append("error")
        return self._health(self._enabled and not self._lost, tuple(faults))
