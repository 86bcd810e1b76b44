"""HIL over loopback: the unmodified ``ur-rtde`` receive interface and URRTDEBackend against ``hil.ur_sim``.

The simulator runs in a child process (:class:`hil.ur_sim.URSimProcess`): ``ur-rtde``'s blocking calls hold
the GIL, so a simulator thread in the test process would never answer. ``RTDEReceiveInterface`` (1.6.5)
always dials port 30004, so each run picks a free *loopback address* (127.x.y.z) where 30004 is free. Tests
that need ``rtde_receive`` import it as any dependency (ur-rtde is a core one: without it they fail, they do
not skip); the control-path tests use a fake control interface.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import rtde_receive

from hil.ur_sim import SAFETY_EMERGENCY_STOP, URSimProcess, rtde_type
from ippo_ctrl.control import JointCommand
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.hardware import (
    BackendError,
    ConnectionLostError,
    EmergencyStopError,
    ProtectiveStopError,
    ServoConfig,
    URRTDEBackend,
)
from tests.hil_helpers import free_loopback_host

Q0 = (0.1, -1.2, 1.3, -1.4, -1.5, 0.6)
Q1 = (0.25, -1.0, 1.1, -1.6, -1.45, 0.7)


def _wait_for(predicate: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


@pytest.fixture(scope="module")
def sim_process() -> Iterator[URSimProcess]:
    with URSimProcess(host=free_loopback_host(), rtde_port=30004, dashboard_port=0, q0=Q0) as sim:
        yield sim


@pytest.fixture
def sim(sim_process: URSimProcess) -> Iterator[URSimProcess]:
    """The shared simulator, reset: at rest at Q0, normal safety, streaming, accepting connections."""
    sim_process.accept_connections()
    sim_process.stall(False)
    sim_process.clear_faults()
    sim_process.set_state(list(Q0))
    yield sim_process
    sim_process.drop_connections()
    sim_process.accept_connections()


@pytest.fixture
def receiver(sim: URSimProcess) -> Iterator[Any]:
    rx = rtde_receive.RTDEReceiveInterface(sim.host, 500.0)
    assert _wait_for(lambda: rx.getTimestamp() > 0)
    yield rx
    rx.disconnect()


# -- the unmodified receive interface ---------------------------------------------------------------------------


def test_receive_interface_connects_and_reads_the_simulated_q(sim: URSimProcess, receiver: Any) -> None:
    assert receiver.isConnected()
    np.testing.assert_allclose(receiver.getActualQ(), Q0, atol=1e-9, rtol=0)
    np.testing.assert_allclose(receiver.getActualQd(), np.zeros(6), atol=1e-12)
    assert receiver.getRobotMode() == 7
    assert receiver.getSafetyStatusBits() == 1
    assert not receiver.isProtectiveStopped() and not receiver.isEmergencyStopped()
    # Every field ur-rtde asked for has a real RTDE type (NOT_FOUND crashes it).
    requested = sim.output_requests()[-1]
    assert {"timestamp", "actual_q", "actual_qd", "safety_status_bits", "robot_mode"} <= set(requested)
    assert all(rtde_type(name) for name in requested), [n for n in requested if rtde_type(n) is None]


def test_outputs_stream_at_the_requested_rate(sim: URSimProcess, receiver: Any) -> None:
    t0 = receiver.getTimestamp()
    n0 = sim.packages_sent()
    time.sleep(0.5)
    rate_hz = (sim.packages_sent() - n0) / 0.5
    assert 300 <= rate_hz <= 520, rate_hz  # 500 Hz asked; a loaded CI box may lag a little
    assert receiver.getTimestamp() > t0


def test_q_follows_the_simulator_state(sim: URSimProcess, receiver: Any) -> None:
    sim.set_state(list(Q1))
    assert _wait_for(lambda: np.allclose(receiver.getActualQ(), Q1, atol=1e-9, rtol=0))
    np.testing.assert_allclose(receiver.getActualQ(), Q1, atol=1e-9, rtol=0)
    qd = [0.1, 0.0, 0.0, 0.0, 0.0, -0.2]
    sim.set_state(list(Q1), qd)
    assert _wait_for(lambda: np.allclose(receiver.getActualQd(), qd, atol=1e-12))
    assert _wait_for(lambda: receiver.getActualQ()[0] > Q1[0] + 0.001)


def test_receive_interface_sees_protective_and_emergency_stops(sim: URSimProcess, receiver: Any) -> None:
    sim.protective_stop()
    assert _wait_for(receiver.isProtectiveStopped)
    assert not receiver.isEmergencyStopped()
    assert receiver.getSafetyMode() == 3
    sim.emergency_stop()
    assert _wait_for(receiver.isEmergencyStopped)
    assert not receiver.isProtectiveStopped()
    assert receiver.getSafetyStatusBits() == SAFETY_EMERGENCY_STOP
    sim.clear_faults()
    assert _wait_for(lambda: receiver.getSafetyStatusBits() == 1)


# -- URRTDEBackend against the simulator ------------------------------------------------------------------------


def test_backend_connects_reads_and_reports_health(sim: URSimProcess) -> None:
    backend = URRTDEBackend(sim.host, control=False)
    with backend:
        state = backend.read_state()
        np.testing.assert_allclose(state.q, Q0, atol=1e-9, rtol=0)
        np.testing.assert_allclose(state.qd, np.zeros(6), atol=1e-12)
        assert state.t > 0
        assert _wait_for(lambda: backend.read_state().t > state.t)
        health = backend.health()
        assert health.connected and health.faults == () and health.reads >= 2
        assert not backend.control_connected
        with pytest.raises(BackendError, match="control interface not connected"):
            backend.send(JointCommand(np.array(Q0), np.zeros(6), np.zeros(6), "ok", None))  # type: ignore[arg-type]
        with pytest.raises(BackendError, match="control interface not connected"):
            backend.stop()
    assert not backend.health().connected


def test_backend_raises_on_protective_and_emergency_stop(sim: URSimProcess) -> None:
    with URRTDEBackend(sim.host, control=False) as backend:
        sim.protective_stop()
        with pytest.raises(ProtectiveStopError, match="protective stop") as info:
            _wait_for(lambda: backend.read_state() is None)
        assert not isinstance(info.value, EmergencyStopError)
        assert "protective_stop" in backend.health().faults
        sim.emergency_stop()
        with pytest.raises(EmergencyStopError, match="emergency stop"):
            _wait_for(lambda: _reads_past_protective_stop(backend))
        sim.clear_faults()
        assert _wait_for(lambda: _reads_ok(backend))
        assert backend.health().faults == ()


def _reads_past_protective_stop(backend: URRTDEBackend) -> bool:
    """Read; a plain protective stop (the packages before the e-stop) counts as 'not yet'."""
    try:
        backend.read_state()
    except ProtectiveStopError as exc:
        if isinstance(exc, EmergencyStopError):
            raise
    return False


def _reads_ok(backend: URRTDEBackend) -> bool:
    try:
        backend.read_state()
    except ProtectiveStopError:
        return False
    return True


def test_dropped_connection_is_a_connection_lost_error_then_connect_reseeds(sim: URSimProcess) -> None:
    backend = URRTDEBackend(sim.host, control=False)
    backend.connect()
    backend.read_state()
    sim.drop_connections(True)
    start = time.monotonic()
    with pytest.raises(ConnectionLostError):
        _wait_for(lambda: backend.read_state() is None, timeout_s=3.0)
    assert time.monotonic() - start < 2.0
    assert backend.health().faults[:1] == ("connection_lost",) and not backend.health().connected
    with pytest.raises(ConnectionLostError):
        backend.read_state()  # stays lost: no blind retry
    with pytest.raises(ConnectionLostError):
        backend.connect()  # the robot refuses: the error surfaces
    sim.accept_connections()
    sim.set_state(list(Q1))
    backend.connect()
    np.testing.assert_allclose(backend.read_state().q, Q1, atol=1e-9, rtol=0)
    assert backend.health().connected
    backend.close()


def test_stalled_outputs_become_stale_then_lost(sim: URSimProcess) -> None:
    with URRTDEBackend(sim.host, control=False, stalled_after_s=0.05, lost_after_s=0.4) as backend:
        backend.read_state()
        sim.stall(True)
        time.sleep(0.1)
        first = backend.read_state()
        assert backend.read_state().t == first.t
        assert "stalled" in backend.health().faults and backend.health().stale_reads >= 1
        with pytest.raises(ConnectionLostError, match="no new state"):
            _wait_for(lambda: backend.read_state() is None, timeout_s=2.0)


def test_cli_help_lists_the_ports() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "hil.ur_sim", "--help"], capture_output=True, text=True, timeout=30, check=False
    )
    assert result.returncode == 0, result.stderr
    assert "--rtde-port" in result.stdout and "30004" in result.stdout and "29999" in result.stdout


# -- the control path, with a fake control interface (no simulator, no ur-rtde) ---------------------------------


class FakeReceive:
    def __init__(self, host: str, frequency: float) -> None:
        self.q, self.bits, self.t, self.connected = list(Q0), 1, 1.0, True

    def isConnected(self) -> bool:  # noqa: N802 (ur-rtde's names)
        return self.connected

    def getSafetyStatusBits(self) -> int:  # noqa: N802
        return self.bits

    def getTimestamp(self) -> float:  # noqa: N802
        self.t += 0.002
        return self.t

    def getActualQ(self) -> list[float]:  # noqa: N802
        return self.q

    def getActualQd(self) -> list[float]:  # noqa: N802
        return [0.0] * 6

    def disconnect(self) -> None:
        self.connected = False


class FakeControl:
    def __init__(self, host: str, frequency: float) -> None:
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.servo_ok = self.stop_ok = self.connected = True

    def isConnected(self) -> bool:  # noqa: N802
        return self.connected

    def servoJ(self, *args: Any) -> bool:  # noqa: N802
        self.calls.append(("servoJ", args))
        return self.servo_ok

    def servoStop(self, a: float) -> bool:  # noqa: N802
        self.calls.append(("servoStop", (a,)))
        return self.stop_ok

    def stopJ(self, a: float) -> None:  # noqa: N802
        self.calls.append(("stopJ", (a,)))

    def disconnect(self) -> None:
        self.connected = False


def _fake_backend(**kwargs: Any) -> tuple[URRTDEBackend, FakeReceive, FakeControl]:
    made: dict[str, Any] = {}

    def rx(host: str, f: float) -> FakeReceive:
        made["rx"] = FakeReceive(host, f)
        return made["rx"]

    def ctrl(host: str, f: float) -> FakeControl:
        made["ctrl"] = FakeControl(host, f)
        return made["ctrl"]

    backend = URRTDEBackend("robot", receive_factory=rx, control_factory=ctrl, **kwargs)
    backend.connect()
    return backend, made["rx"], made["ctrl"]


def _command(q: Any) -> JointCommand:
    return JointCommand(np.array(q, dtype=float), np.zeros(6), np.zeros(6), "ok", None)  # type: ignore[arg-type]


def test_send_calls_servoj_with_the_validated_parameters_and_checks_false() -> None:
    backend, rx, ctrl = _fake_backend(servo=ServoConfig(time_s=0.002, lookahead_time_s=0.05, gain=500))
    backend.send(_command(Q0))
    name, args = ctrl.calls[-1]
    assert name == "servoJ" and args[0] == list(Q0) and args[3:] == (0.002, 0.05, 500)
    ctrl.servo_ok = False
    with pytest.raises(BackendError, match="servoJ returned False"):
        backend.send(_command(Q0))
    rx.bits = 1 << 2
    with pytest.raises(ProtectiveStopError, match="servoJ returned False"):
        backend.send(_command(Q0))
    rx.bits, ctrl.connected = 1, False
    calls = len(ctrl.calls)
    with pytest.raises(ConnectionLostError, match="the RTDE control connection is lost"):
        backend.send(_command(Q0))
    assert len(ctrl.calls) == calls  # no servoJ on a link that ur-rtde reports lost

    backend, rx, ctrl = _fake_backend()

    def lost_during_the_call(*args: Any) -> bool:
        ctrl.connected = False
        return False

    ctrl.servoJ = lost_during_the_call  # type: ignore[method-assign]
    with pytest.raises(ConnectionLostError, match="control link lost"):
        backend.send(_command(Q0))


def test_first_command_after_connect_must_start_at_the_measured_q() -> None:
    backend, _, ctrl = _fake_backend(reseed_tolerance_rad=0.01)
    far = np.array(Q0) + np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
    with pytest.raises(BackendError, match="re-seed"):
        backend.send(_command(far))
    assert not ctrl.calls
    backend.send(_command(Q0))
    backend.send(_command(np.array(Q0) + 0.02))  # later commands are the continuity guard's business


def test_stop_uses_servostop_then_stopj_and_close_stops_a_streaming_arm() -> None:
    backend, _, ctrl = _fake_backend()
    backend.send(_command(Q0))
    ctrl.stop_ok = False
    backend.close()
    assert [c[0] for c in ctrl.calls] == ["servoJ", "servoStop", "stopJ"]
    assert not backend.health().connected


@pytest.mark.parametrize(
    ("field", "value"),
    [("time_s", 0.001), ("lookahead_time_s", 0.02), ("lookahead_time_s", 0.25), ("gain", 99), ("gain", 2001)],
)
def test_servo_parameters_outside_ur_ranges_are_refused(field: str, value: float) -> None:
    with pytest.raises(ConfigurationError, match=f"ServoConfig.{field} must be in"):
        ServoConfig(**{field: value})
