"""Simulated CiA 402 drives (one per joint) on a python-can bus, for :class:`ippo_ctrl.hardware.CANBackend`.

Each node (id 1-127) behaves like a servo drive in cyclic synchronous position mode (0x6060 = 8):

* **NMT** (COB 0x000, ``[command, id]``, id 0 = all): start -> operational, stop -> stopped, enter
  pre-operational, reset node (power state back to "switch on disabled", injected faults cleared) and reset
  communication; both resets send the boot-up message (``0x700 + id``, ``[0x00]``) and enter pre-operational.
  Leaving "operational" while "operation enabled" makes the drive quick-stop (the abort-connection option).
* **Heartbeat** producer: ``0x700 + id``, ``[NMT state]`` every ``heartbeat_period_s`` [s].
* **RPDO1** (``0x200 + id``, operational only): controlword ``uint16`` + target position ``int32`` [counts];
  kept until the next SYNC (synchronous RPDO).
* **SYNC** consumer (0x080, operational only): applies the last RPDO1 (the controlword to the power state
  machine, the target to the position loop), advances the position by one ``sync_period_s``, then sends
  **TPDO1** (``0x180 + id``): statusword ``uint16`` + position actual value ``int32`` [counts].
* **Power state machine** (CiA 402): switch on disabled -> (shutdown 0x06) ready to switch on -> (switch on
  0x07) switched on -> (enable operation 0x0F) operation enabled; 0x0F from ready to switch on goes straight
  through; quick stop (0x02) from operation enabled -> quick stop active (the drive holds its actual
  position: an ideal stop), from the others -> switch on disabled; disable voltage (bit 1 = 0) -> switch on
  disabled; a fault -> fault (fault bit 3 set); fault reset (rising edge of bit 7) -> switch on disabled.
  The statusword is the state's bits (:data:`ippo_ctrl.hardware.cia402.STATUSWORD`) plus voltage enabled
  (bit 4, when powered), remote (bit 9) and, in operation enabled, "following the command value" (bit 12).
* **Position loop** in operation enabled: the actual position follows the target ideally
  (``time_constant_s = 0``) or as a first-order lag, ``p += (target - p) (1 - exp(-sync_period_s / tau))``.
  Outside operation enabled the target is ignored and the position held.

Fault injection (thread-safe, from any thread): :meth:`DriveSim.inject_fault` (drive fault),
:meth:`DriveSim.lose_heartbeat` (no more heartbeats; ``silent=True``: the node answers nothing at all, as
if unplugged), :meth:`DriveSim.stall_tpdo` (SYNCs still applied, no TPDO sent), :meth:`DriveSim.restore`.

Not simulated: SDO (object dictionary access; the PDO mapping is fixed as above), EMCY messages, the
quick-stop deceleration ramp (the stop is immediate), following-error limits, modes other than CSP.

Threading: one daemon thread per :class:`DriveSim` owns the bus (a ``recv`` loop with a timeout that also
paces the heartbeats); state is guarded by a lock. ``interface="virtual"`` connects buses in one process only;
across processes use ``--interface udp_multicast`` (channel e.g. ``239.74.163.2``) or SocketCAN ``vcan0``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from ippo_ctrl.hardware import cia402 as c

log = logging.getLogger("hil.can_drives")


@dataclass
class DriveNode:
    """One simulated drive's state (read it through :meth:`DriveSim.node`; a snapshot copy).

    Attributes:
        node_id: CANopen node id (1-127).
        nmt: NMT state (``cia402.NMT_*``).
        power: CiA 402 state (one of ``cia402.STATES``).
        position_counts: Actual position [counts] (float inside; the TPDO sends it rounded).
        target_counts: The target position [counts] of the last applied RPDO.
        controlword: The last controlword applied (at a SYNC).
        rpdo: The last received RPDO (controlword, target [counts]), applied at the next SYNC.
        heartbeat: Whether heartbeats are produced.
        silent: Whether the node answers nothing (unplugged).
        tpdo_stalled: Whether TPDOs are withheld.
        syncs: SYNCs applied.
        tpdos: TPDOs sent.
    """

    node_id: int
    nmt: int = c.NMT_PRE_OPERATIONAL_STATE
    power: str = "switch_on_disabled"
    position_counts: float = 0.0
    target_counts: int = 0
    controlword: int = 0
    rpdo: tuple[int, int] | None = None
    heartbeat: bool = True
    silent: bool = False
    tpdo_stalled: bool = False
    syncs: int = 0
    tpdos: int = 0

    @property
    def statusword(self) -> int:
        """The statusword this drive reports now."""
        word = c.STATUSWORD[self.power] | c.SW_REMOTE
        if self.power in ("ready_to_switch_on", "switched_on", "operation_enabled", "quick_stop_active"):
            word |= c.SW_VOLTAGE_ENABLED
        if self.power == "operation_enabled":
            word |= c.SW_FOLLOWING
        return word


def transition(state: str, controlword: int, previous: int) -> str:
    """The CiA 402 power state after applying ``controlword`` in ``state`` (``previous``: the last one applied,
    for the rising edge of fault reset)."""
    if state in ("fault", "fault_reaction_active"):
        if controlword & c.CW_FAULT_RESET and not previous & c.CW_FAULT_RESET:
            return "switch_on_disabled"
        return "fault"
    if controlword & c.CW_FAULT_RESET:
        return state  # fault reset outside a fault: no command
    disable_voltage = not controlword & 0x02
    quick_stop = controlword & 0x06 == 0x02
    shutdown = controlword & 0x07 == 0x06
    switch_on = controlword & 0x0F == 0x07
    enable = controlword & 0x0F == 0x0F
    if state == "not_ready_to_switch_on":
        return "switch_on_disabled"
    if state == "switch_on_disabled":
        return "ready_to_switch_on" if shutdown else state
    if disable_voltage:
        return "switch_on_disabled"
    if state == "ready_to_switch_on":
        if quick_stop:
            return "switch_on_disabled"
        return "switched_on" if switch_on else "operation_enabled" if enable else state
    if state == "switched_on":
        if quick_stop:
            return "switch_on_disabled"
        return "operation_enabled" if enable else "ready_to_switch_on" if shutdown else state
    if state == "operation_enabled":
        if quick_stop:
            return "quick_stop_active"
        return "switched_on" if switch_on else "ready_to_switch_on" if shutdown else state
    if state == "quick_stop_active":
        return "operation_enabled" if enable else state
    return state


def parse_nodes(text: str) -> tuple[int, ...]:
    """Node ids from ``"1-6"``, ``"1,3,5"`` or ``"1-3,7"``; each in 1-127."""
    ids: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        first, last = int(lo), int(hi or lo)
        ids.extend(range(first, last + 1))
    if not ids or any(not 1 <= i <= 127 for i in ids) or len(set(ids)) != len(ids):
        raise ValueError(f"node ids must be distinct, in 1-127. Got: {text!r}")
    return tuple(ids)


class DriveSim:
    """Simulated CiA 402 drives on one python-can bus; see the module docs.

    Args:
        interface: python-can interface (``"virtual"``: in-process).
        channel: Bus channel (any name for ``virtual``).
        node_ids: The nodes simulated.
        counts_per_rad: Encoder counts per radian [counts/rad] (used by :meth:`set_position` and
            :meth:`position_rad`; the bus carries counts).
        q0: Initial positions [rad], one per node (default 0).
        heartbeat_period_s: Heartbeat producer time [s] (> 0).
        sync_period_s: The SYNC period [s] the position loop assumes (for the first-order lag).
        time_constant_s: Position loop lag [s] (0: the actual position is the target at each SYNC).
        bus: An open bus to use instead of making one (then it is not shut down on :meth:`close`).
        bus_kwargs: Extra arguments for ``can.Bus``.
    """

    def __init__(
        self,
        interface: str = "virtual",
        channel: str = "ippo",
        node_ids: Iterable[int] = (1, 2, 3, 4, 5, 6),
        counts_per_rad: float = c.DEFAULT_COUNTS_PER_RAD,
        q0: Sequence[float] | None = None,
        heartbeat_period_s: float = 0.05,
        sync_period_s: float = 0.002,
        time_constant_s: float = 0.0,
        bus: Any = None,
        bus_kwargs: dict[str, Any] | None = None,
    ) -> None:
        ids = tuple(int(i) for i in node_ids)
        if not ids or any(not 1 <= i <= 127 for i in ids) or len(set(ids)) != len(ids):
            raise ValueError(f"node_ids must be distinct, in 1-127. Got: {ids}")
        if not (math.isfinite(counts_per_rad) and counts_per_rad > 0):
            raise ValueError(f"counts_per_rad must be a finite number > 0. Got: {counts_per_rad!r}")
        for name, value in (("heartbeat_period_s", heartbeat_period_s), ("sync_period_s", sync_period_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0 [s]. Got: {value!r}")
        if not (math.isfinite(time_constant_s) and time_constant_s >= 0):
            raise ValueError(f"time_constant_s must be a finite number >= 0 [s]. Got: {time_constant_s!r}")
        q0 = [0.0] * len(ids) if q0 is None else [float(x) for x in q0]
        if len(q0) != len(ids):
            raise ValueError(f"q0 must have one value per node ({len(ids)}). Got: {len(q0)}")
        self.interface, self.channel = interface, channel
        self.counts_per_rad = float(counts_per_rad)
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.sync_period_s = float(sync_period_s)
        self.time_constant_s = float(time_constant_s)
        self._alpha = 1.0 if time_constant_s == 0 else 1.0 - math.exp(-sync_period_s / time_constant_s)
        self._nodes = {i: DriveNode(i, position_counts=q * self.counts_per_rad) for i, q in zip(ids, q0, strict=True)}
        self._q0 = dict(zip(ids, q0, strict=True))
        self._bus = bus
        self._own_bus = bus is None
        self._bus_kwargs = dict(bus_kwargs or {})
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_heartbeat = 0.0
        self._outbox: list[tuple[int, bytes]] = []
        self.syncs = 0

    # -- life cycle -------------------------------------------------------------------------------------------

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(self._nodes)

    def start(self) -> DriveSim:
        """Open the bus, send every node's boot-up message and start the thread (idempotent)."""
        if self._thread is not None:
            return self
        if self._bus is None:
            import can

            self._bus = can.Bus(interface=self.interface, channel=self.channel, **self._bus_kwargs)
        self._stop.clear()
        with self._lock:
            for node in self._nodes.values():
                self._outbox.append((c.COB_HEARTBEAT + node.node_id, bytes([c.NMT_BOOT_UP])))
        self._next_heartbeat = time.monotonic() + self.heartbeat_period_s
        self._thread = threading.Thread(target=self._run, name="hil.can_drives", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and shut the bus down (if made here). Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._own_bus and self._bus is not None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> DriveSim:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- fault injection and inspection ------------------------------------------------------------------------

    def _node(self, node_id: int) -> DriveNode:
        try:
            return self._nodes[node_id]
        except KeyError:
            raise ValueError(f"no node {node_id}; simulated: {self.node_ids}") from None

    def inject_fault(self, node_id: int) -> None:
        """The drive faults: state "fault", statusword bit 3; the position is held until a fault reset."""
        with self._lock:
            self._node(node_id).power = "fault"

    def lose_heartbeat(self, node_id: int, silent: bool = False) -> None:
        """Stop the node's heartbeats; ``silent``: it also ignores and sends everything else (unplugged)."""
        with self._lock:
            node = self._node(node_id)
            node.heartbeat = False
            node.silent = node.silent or silent

    def stall_tpdo(self, node_id: int, stalled: bool = True) -> None:
        """Withhold (or resume) the node's TPDOs; SYNCs are still applied."""
        with self._lock:
            self._node(node_id).tpdo_stalled = stalled

    def restore(self, node_id: int) -> None:
        """Undo :meth:`lose_heartbeat` and :meth:`stall_tpdo` (a fault needs a fault reset or NMT reset)."""
        with self._lock:
            node = self._node(node_id)
            node.heartbeat, node.silent, node.tpdo_stalled = True, False, False

    def set_position(self, node_id: int, q_rad: float) -> None:
        """Move the node's actual position to ``q_rad`` [rad] (as if pushed)."""
        with self._lock:
            self._node(node_id).position_counts = float(q_rad) * self.counts_per_rad

    def node(self, node_id: int) -> DriveNode:
        """A snapshot of one node's state."""
        with self._lock:
            n = self._node(node_id)
            return DriveNode(**{k: getattr(n, k) for k in n.__dataclass_fields__})

    def state(self, node_id: int) -> str:
        """The node's CiA 402 state."""
        return self.node(node_id).power

    def position_rad(self, node_id: int) -> float:
        """The node's actual position [rad]."""
        return self.node(node_id).position_counts / self.counts_per_rad

    # -- the bus thread ---------------------------------------------------------------------------------------

    def _run(self) -> None:
        import can

        bus = self._bus
        while not self._stop.is_set():
            timeout = min(max(self._next_heartbeat - time.monotonic(), 0.0), 0.01)
            try:
                msg = bus.recv(timeout=timeout)
            except can.CanError as exc:  # the bus went away: end quietly, the backend sees silence
                log.warning("recv failed: %s", exc)
                return
            with self._lock:
                if msg is not None and not msg.is_extended_id and not msg.is_remote_frame:
                    self._handle(msg.arbitration_id, bytes(msg.data))
                now = time.monotonic()
                if now >= self._next_heartbeat:
                    self._next_heartbeat = max(self._next_heartbeat + self.heartbeat_period_s, now)
                    for node in self._nodes.values():
                        if node.heartbeat and not node.silent:
                            self._outbox.append((c.COB_HEARTBEAT + node.node_id, bytes([node.nmt])))
                out, self._outbox = self._outbox, []
            for cob, data in out:
                try:
                    bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
                except can.CanError as exc:
                    log.warning("send %#x failed: %s", cob, exc)

    def _handle(self, cob: int, data: bytes) -> None:
        """One received frame (the lock held); replies go to the outbox."""
        if cob == c.COB_NMT and len(data) >= 2:
            for node in self._nodes.values():
                if data[1] in (0, node.node_id) and not node.silent:
                    self._nmt(node, data[0])
        elif cob == c.COB_SYNC:
            self.syncs += 1
            for node in self._nodes.values():
                if node.nmt == c.NMT_OPERATIONAL and not node.silent:
                    self._sync(node)
        elif c.COB_RPDO1 < cob <= c.COB_RPDO1 + 127:
            node = self._nodes.get(cob - c.COB_RPDO1)
            if node and node.nmt == c.NMT_OPERATIONAL and not node.silent and len(data) == c.PDO1.size:
                node.rpdo = c.PDO1.unpack(data)

    def _nmt(self, node: DriveNode, command: int) -> None:
        log.debug("node %d: NMT %#x", node.node_id, command)
        if command == c.NMT_START:
            node.nmt = c.NMT_OPERATIONAL
            return
        if command in (c.NMT_STOP, c.NMT_PRE_OPERATIONAL):
            node.nmt = c.NMT_STOPPED if command == c.NMT_STOP else c.NMT_PRE_OPERATIONAL_STATE
        elif command in (c.NMT_RESET_NODE, c.NMT_RESET_COMMUNICATION):
            if command == c.NMT_RESET_NODE:
                node.power, node.controlword = "switch_on_disabled", 0
            node.rpdo = None
            node.nmt = c.NMT_PRE_OPERATIONAL_STATE
            self._outbox.append((c.COB_HEARTBEAT + node.node_id, bytes([c.NMT_BOOT_UP])))
        else:
            return
        if node.power == "operation_enabled":  # communication lost while enabled: the abort-connection quick stop
            node.power = "quick_stop_active"

    def _sync(self, node: DriveNode) -> None:
        node.syncs += 1
        if node.rpdo is not None:
            controlword, target = node.rpdo
            node.power = transition(node.power, controlword, node.controlword)
            node.controlword = controlword
            if node.power == "operation_enabled":
                node.target_counts = target
        if node.power == "operation_enabled":
            node.position_counts += (node.target_counts - node.position_counts) * self._alpha
        if not node.tpdo_stalled:
            counts = max(c.INT32_MIN, min(c.INT32_MAX, round(node.position_counts)))
            self._outbox.append((c.COB_TPDO1 + node.node_id, c.PDO1.pack(node.statusword, counts)))
            node.tpdos += 1


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.can_drives``: simulated drives on a python-can bus until Ctrl-C."""
    parser = argparse.ArgumentParser(
        prog="python -m hil.can_drives",
        description="Simulated CiA 402 drives (CSP, NMT, SYNC, PDO1, heartbeat) on a python-can bus.",
    )
    parser.add_argument("--interface", default="virtual", help="python-can interface (virtual, udp_multicast, ...)")
    parser.add_argument("--channel", default="ippo", help="bus channel (default ippo; vcan0 for socketcan)")
    parser.add_argument("--nodes", default="1-6", type=parse_nodes, help="node ids, e.g. 1-6 or 1,3,5 (default 1-6)")
    parser.add_argument("--counts-per-rad", type=float, default=c.DEFAULT_COUNTS_PER_RAD, help="encoder [counts/rad]")
    parser.add_argument("--q0", type=float, nargs="+", metavar="Q", help="start positions [rad], one per node")
    parser.add_argument("--heartbeat-period", type=float, default=0.05, help="heartbeat producer time [s] (0.05)")
    parser.add_argument("--sync-period", type=float, default=0.002, help="SYNC period assumed [s] (0.002)")
    parser.add_argument("--time-constant", type=float, default=0.0, help="position lag [s] (0: ideal)")
    parser.add_argument("--verbose", action="store_true", help="log NMT commands")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(name)s: %(message)s")
    sim = DriveSim(
        interface=args.interface,
        channel=args.channel,
        node_ids=args.nodes,
        counts_per_rad=args.counts_per_rad,
        q0=args.q0,
        heartbeat_period_s=args.heartbeat_period,
        sync_period_s=args.sync_period,
        time_constant_s=args.time_constant,
    )
    with sim:
        log.info("nodes %s on %s:%s; Ctrl-C to stop", list(sim.node_ids), args.interface, args.channel)
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            log.info("stopped after %d SYNCs", sim.syncs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
