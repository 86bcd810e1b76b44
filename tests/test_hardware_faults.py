"""ControlLoop-level faults over the real backends: CANBackend + ``hil.can_drives`` and URRTDEBackend + ``hil.ur_sim``.

Each scenario runs the hybrid controller on a scene from ``ippo_ctrl.sim.closed_loop.scene_for_seed`` (a seed
below 2**31), injects the fault from the ``until`` callback once the arm is moving (cycle :data:`FAULT_CYCLE`),
and checks what every fault must give: ``run`` returns (no exception escapes), the result names the fault,
``backend.stop()`` was called and reached the robot, and every command the backend accepted is within the
controller's limits (range, velocity, acceleration, and per-cycle steps of position, velocity and
acceleration, the last one the jerk limit).

The loop runs on a simulated clock (no deadline depends on the machine's speed). What would otherwise be a
race with the simulators' own threads is waited for in wall time inside the ``until`` callback, so the cycle
at which each fault surfaces is exact:

* drive fault: the fault is set only once the drives have answered the last SYNC, so the next TPDO carries it;
* lost heartbeat: the callback waits out the heartbeat timeout once, so the next read finds the node silent;
* emergency stop: the callback waits until the receive interface shows the e-stop bits; and each cycle waits
  (:class:`LockstepClock`) for a new RTDE package, so every state is fresh.

The UR scenario uses the unmodified ``rtde_receive`` against the simulator in a child process, and a fake
control interface (``control_factory``, as in ``tests/test_hil_ur.py``) whose ``servoJ`` moves the simulated
arm to the commanded position and velocity itself, so that the e-stop strikes at an exact cycle. The same
faults over the unmodified ``rtde_control`` and the simulator's emulated control script are in
``tests/test_hil_ur_control.py``.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import rtde_receive  # ur-rtde and python-can (hil.can_drives) are core dependencies: no skip without them

from hil.can_drives import DriveSim
from hil.ur_sim import SAFETY_EMERGENCY_STOP, URSimProcess
from ippo_ctrl.control import Controller, JointCommand, RobotState
from ippo_ctrl.hardware import (
    BackendError,
    CANBackend,
    ConnectionLostError,
    ControlLoop,
    EmergencyStopError,
    LoopConfig,
    LoopCycle,
    LoopResult,
    SimulatedClock,
    URRTDEBackend,
)
from ippo_ctrl.scene.sampling import START_Q, Scene
from tests.hil_helpers import (
    FAULT_CYCLE,
    assert_commands_within_limits,
    free_loopback_host,
    hybrid_controller,
    recording,
    scene_on,
    wait_for,
)

NODES = (1, 2, 3, 4, 5, 6)
#: Stop bits of UR's safety_status_bits (protective stop 2, emergency stops 5-7).
UR_STOP_BITS = (1 << 2) | (1 << 5) | (1 << 6) | (1 << 7)


@pytest.fixture(scope="module")
def controller() -> Controller:
    return hybrid_controller()


@pytest.fixture
def scene(controller: Controller) -> Scene:
    return scene_on(controller)


def assert_fault_handled(
    result: LoopResult, sent: list[JointCommand], controller: Controller, error: type[BaseException], reason: str
) -> None:
    """The common checks of every scenario (see the module docs)."""
    assert result.outcome == "backend_error" and not result.ok, result
    assert reason in result.reason, result.reason
    assert type(result.exception) is error, repr(result.exception)
    assert result.stop_sent and result.stop_error == "", result.stop_error
    assert result.health is not None and result.health.stops == 1
    assert result.stats.cycles == len(sent) and result.last_command is sent[-1]
    assert float(np.max(np.abs(sent[FAULT_CYCLE].qd))) > 0.2  # moving when the fault was injected
    assert_commands_within_limits(sent, controller.limits, controller.dt_s)


# -- CiA 402 drives over CAN ------------------------------------------------------------------------------------


RecordingCANBackend = recording(CANBackend)


@pytest.fixture
def drives() -> Iterator[Any]:
    channel = f"ippo-faults-{uuid.uuid4().hex[:8]}"
    with DriveSim(channel=channel, node_ids=NODES, q0=START_Q, heartbeat_period_s=0.02) as sim:
        yield sim


@pytest.fixture
def can_backend(drives: Any) -> Iterator[RecordingCANBackend]:
    backend = RecordingCANBackend(
        channel=drives.channel, node_ids=NODES, tpdo_timeout_s=0.2, heartbeat_timeout_s=0.15, enable_timeout_s=3.0
    )
    backend.connect()  # before the run, so the SYNC count is known (the loop does not connect it again)
    yield backend
    backend.close()


def can_loop(controller: Controller, backend: CANBackend) -> ControlLoop:
    return ControlLoop(controller, backend, rate_hz=500, config=LoopConfig(), clock=SimulatedClock())


def test_drive_fault_mid_motion_over_can(controller: Controller, scene, drives: Any, can_backend) -> None:
    syncs_at_connect = drives.syncs  # connect waited for the answers to all its SYNCs: exact

    def fault(cycle: LoopCycle) -> bool:
        if cycle.index == FAULT_CYCLE:
            # The drives have answered this cycle's SYNC (one per send) before the fault: the next TPDO has it.
            sends = cycle.index + 1
            wait_for(lambda: drives.syncs == syncs_at_connect + sends, what="the drives to apply the SYNC")
            drives.inject_fault(3)
        return False

    result = can_loop(controller, can_backend).run(duration_s=4.0, until=fault)

    assert_fault_handled(result, can_backend.sent, controller, BackendError, "read_state failed: BackendError: CAN")
    assert "node 3 (fault" in result.reason and "drive fault" in result.reason, result.reason
    assert "node 2" not in result.reason and "node 4" not in result.reason
    # Cycle FAULT_CYCLE + 1 read the last TPDO without the fault and sent; the next read found it.
    assert result.stats.cycles == FAULT_CYCLE + 2 and result.stats.stale_states == 0
    assert result.health is not None and "error" in result.health.faults and not result.health.connected
    # The quick stop reached the drives: the faulted one stays in fault, the others stop.
    wait_for(lambda: all(drives.state(n) == "quick_stop_active" for n in NODES if n != 3), what="quick stop")
    assert drives.state(3) == "fault"
    with pytest.raises(BackendError, match="not enabled"):
        can_backend.send(can_backend.sent[-1])  # nothing more moves the arm until connect()


def test_lost_heartbeat_mid_motion_over_can(controller: Controller, scene, drives: Any, can_backend) -> None:
    def lose(cycle: LoopCycle) -> bool:
        if cycle.index == FAULT_CYCLE:
            drives.lose_heartbeat(4)
            # Wall time for the heartbeat timeout (0.15 s) to run out; the loop's own time does not move.
            time.sleep(0.25)
        return False

    result = can_loop(controller, can_backend).run(duration_s=4.0, until=lose)

    assert_fault_handled(
        result, can_backend.sent, controller, ConnectionLostError, "read_state failed: ConnectionLostError: CAN"
    )
    assert "node 4: no heartbeat" in result.reason, result.reason
    assert "node 3" not in result.reason and "node 5" not in result.reason
    assert result.stats.cycles == FAULT_CYCLE + 1 and result.stats.stale_states == 0
    assert result.health is not None and "connection_lost" in result.health.faults and not result.health.connected
    # The node only stopped its heartbeats (it still hears the bus): the quick stop reached every drive.
    wait_for(lambda: all(drives.state(n) == "quick_stop_active" for n in NODES), what="quick stop")


# -- UR over RTDE -----------------------------------------------------------------------------------------------


class LockstepClock(SimulatedClock):
    """A simulated clock whose waits also wait (in wall time) for ``fresh()``: one RTDE package a cycle."""

    def __init__(self, fresh: Callable[[], bool]) -> None:
        super().__init__()
        self.fresh = fresh

    def sleep_until(self, deadline_s: float) -> None:
        super().sleep_until(deadline_s)
        wait_for(self.fresh, timeout_s=2.0, what="a new RTDE package")


class SimControl:
    """A stand-in for ``RTDEControlInterface``: ``servoJ`` puts the simulated arm at the target, moving at the
    finite-difference velocity; it refuses (``False``, as ur-rtde does) while the robot reports a stop."""

    def __init__(self, sim: Any, rx: Any, dt_s: float) -> None:
        self.sim, self.rx, self.dt_s = sim, rx, dt_s
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.connected = True
        self._last_q: np.ndarray | None = None

    def isConnected(self) -> bool:  # noqa: N802 (ur-rtde's names)
        return self.connected

    def servoJ(self, q: list[float], *args: Any) -> bool:  # noqa: N802
        self.calls.append(("servoJ", (q, *args)))
        if int(self.rx.getSafetyStatusBits()) & UR_STOP_BITS:
            return False
        target = np.array(q, dtype=float)
        qd = np.zeros(6) if self._last_q is None else (target - self._last_q) / self.dt_s
        self._last_q = target
        self.sim.set_state(target.tolist(), qd.tolist())
        return True

    def servoStop(self, a: float) -> bool:  # noqa: N802
        self.calls.append(("servoStop", (a,)))
        return True

    def stopJ(self, a: float) -> None:  # noqa: N802
        self.calls.append(("stopJ", (a,)))

    def disconnect(self) -> None:
        self.connected = False


def test_emergency_stop_mid_motion_over_rtde(controller: Controller, scene) -> None:
    made: dict[str, Any] = {}
    sent: list[JointCommand] = []

    last_read = {"t": -1.0}

    class RecordingURBackend(URRTDEBackend):
        def send(self, command: JointCommand) -> None:
            super().send(command)
            sent.append(command)

        def read_state(self) -> RobotState:
            state = super().read_state()
            last_read["t"] = state.t
            return state

    def make_rx(host: str, frequency: float) -> Any:
        made["rx"] = rtde_receive.RTDEReceiveInterface(host, frequency)
        return made["rx"]

    def make_control(host: str, frequency: float) -> SimControl:
        made["control"] = SimControl(sim, made["rx"], controller.dt_s)
        return made["control"]

    def fresh() -> bool:  # a package newer than the one the loop read last (not merely than the last check)
        return float(made["rx"].getTimestamp()) > last_read["t"]

    with URSimProcess(host=free_loopback_host(), rtde_port=30004, dashboard_port=0, q0=tuple(START_Q)) as sim:
        backend = RecordingURBackend(sim.host, receive_factory=make_rx, control_factory=make_control)
        backend.connect()
        wait_for(lambda: made["rx"].getTimestamp() > 0, what="the first RTDE package")
        try:
            np.testing.assert_allclose(backend.read_state().q, START_Q, atol=1e-9, rtol=0)
            control: SimControl = made["control"]

            def estop(cycle: LoopCycle) -> bool:
                if cycle.index == FAULT_CYCLE:
                    sim.emergency_stop()
                    wait_for(lambda: made["rx"].getSafetyStatusBits() == SAFETY_EMERGENCY_STOP, what="the e-stop")
                return False

            loop = ControlLoop(controller, backend, rate_hz=500, config=LoopConfig(), clock=LockstepClock(fresh))
            result = loop.run(duration_s=4.0, until=estop)
        finally:
            backend.close()

    assert_fault_handled(result, sent, controller, EmergencyStopError, "read_state failed: EmergencyStopError: UR")
    assert "emergency stop (safety status bits" in result.reason, result.reason
    assert result.stats.cycles == FAULT_CYCLE + 1 and result.stats.stale_states == 0
    assert result.health is not None and "protective_stop" in result.health.faults
    # What reached the robot: exactly the accepted commands' positions, then one servoStop (the stop of the run).
    names = [name for name, _ in control.calls]
    assert names == ["servoJ"] * len(sent) + ["servoStop"], names[-5:]
    servo_q = np.array([args[0] for name, args in control.calls if name == "servoJ"])
    np.testing.assert_array_equal(servo_q, np.array([c.q for c in sent]))
