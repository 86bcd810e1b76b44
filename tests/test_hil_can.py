"""CANBackend against the simulated CiA 402 drives of ``hil.can_drives`` on python-can's virtual bus.

Each test gets its own virtual channel (no cross-talk). The drives run on the simulator's thread; the backend
waits up to 0.2 s for the TPDOs answering each SYNC (generous for a loaded machine: a normal answer takes
well under a millisecond), so the results do not depend on timing.
"""

from __future__ import annotations

import subprocess
import sys
import time
import uuid
from collections.abc import Iterator

import can  # noqa: F401  (python-can is a core dependency: without it this fails, it does not skip)
import numpy as np
import pytest

from hil.can_drives import DriveSim, parse_nodes, transition
from ippo_ctrl.control import Controller, JointCommand
from ippo_ctrl.hardware import (
    BackendError,
    CANBackend,
    ConnectionLostError,
    ControlLoop,
    LoopConfig,
    LoopCycle,
    SimulatedClock,
)
from ippo_ctrl.hardware import cia402 as c
from ippo_ctrl.scene.sampling import START_Q
from tests.hil_helpers import (
    LOOP_SEEDS,
    assert_commands_within_limits,
    clearance_margins,
    hybrid_controller,
    recording,
    scene_on,
)

NODES = (1, 2, 3, 4, 5, 6)
Q0 = np.array([0.1, -1.2, 1.0, 0.3, 0.2, -0.1])
RESOLUTION = 0.5 / c.DEFAULT_COUNTS_PER_RAD  # rounding to counts [rad]


def zero_command(q: np.ndarray) -> JointCommand:
    z = np.zeros(6)
    return JointCommand(np.asarray(q, dtype=float), z, z, "ok", None)


@pytest.fixture
def channel() -> str:
    return f"ippo-test-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def sim(channel: str) -> Iterator[DriveSim]:
    with DriveSim(channel=channel, node_ids=NODES, q0=Q0, heartbeat_period_s=0.02) as drives:
        yield drives


def make_backend(channel: str, **kwargs: object) -> CANBackend:
    options: dict[str, object] = {"tpdo_timeout_s": 0.2, "heartbeat_timeout_s": 0.15, "enable_timeout_s": 3.0}
    options.update(kwargs)
    return CANBackend(channel=channel, node_ids=NODES, **options)  # type: ignore[arg-type]


@pytest.fixture
def backend(sim: DriveSim, channel: str) -> Iterator[CANBackend]:
    b = make_backend(channel)
    b.connect()
    yield b
    b.close()


def read_until_error(backend: CANBackend, q: np.ndarray, within_s: float = 3.0) -> BackendError:
    """Cycle (send, read) until the backend raises; fail if it does not within ``within_s`` [s]."""
    end = time.monotonic() + within_s
    while time.monotonic() < end:
        try:
            backend.send(zero_command(q))
            backend.read_state()
        except BackendError as exc:
            return exc
        time.sleep(0.002)
    pytest.fail(f"no error within {within_s} s")


# -- the protocol -------------------------------------------------------------------------------------------


def test_statusword_decoding_and_the_power_state_machine() -> None:
    for state, word in c.STATUSWORD.items():
        assert c.state_of(word | c.SW_REMOTE | c.SW_VOLTAGE_ENABLED * (state != "fault")) == state
    assert c.state_of(0x0237) == "operation_enabled" and c.is_fault(0x0208) and not c.is_fault(0x0237)
    walk = ["switch_on_disabled"]
    for word in (c.CW_SHUTDOWN, c.CW_SWITCH_ON, c.CW_ENABLE_OPERATION):
        walk.append(transition(walk[-1], word, 0))
    assert walk == ["switch_on_disabled", "ready_to_switch_on", "switched_on", "operation_enabled"]
    assert transition("ready_to_switch_on", c.CW_ENABLE_OPERATION, c.CW_SHUTDOWN) == "operation_enabled"
    assert transition("operation_enabled", c.CW_QUICK_STOP, c.CW_ENABLE_OPERATION) == "quick_stop_active"
    assert transition("switched_on", c.CW_QUICK_STOP, c.CW_SWITCH_ON) == "switch_on_disabled"
    assert transition("quick_stop_active", c.CW_DISABLE_VOLTAGE, c.CW_QUICK_STOP) == "switch_on_disabled"
    assert transition("fault", c.CW_FAULT_RESET, c.CW_DISABLE_VOLTAGE) == "switch_on_disabled"
    assert transition("fault", c.CW_FAULT_RESET, c.CW_FAULT_RESET) == "fault"  # needs a rising edge
    assert transition("fault", c.CW_ENABLE_OPERATION, 0) == "fault"
    assert parse_nodes("1-3,7") == (1, 2, 3, 7)
    with pytest.raises(ValueError, match="1-127"):
        parse_nodes("0-2")


def test_the_hardware_layer_imports_python_can_only_on_connect() -> None:
    code = "import sys\nimport ippo_ctrl.hardware\nassert 'can' not in sys.modules\nprint('ok')\n"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_cli_help_lists_the_options() -> None:
    result = subprocess.run([sys.executable, "-m", "hil.can_drives", "--help"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    for option in ("--interface", "--channel", "--nodes", "--counts-per-rad", "--heartbeat-period"):
        assert option in result.stdout


# -- bring-up, round trip, stop -----------------------------------------------------------------------------


def test_connect_brings_six_nodes_to_operation_enabled(sim: DriveSim, backend: CANBackend) -> None:
    assert backend.states == ("operation_enabled",) * 6
    assert all(sim.state(n) == "operation_enabled" for n in NODES)
    assert all(sim.node(n).nmt == c.NMT_OPERATIONAL for n in NODES)
    assert all(sw & 0x6F == 0x27 for sw in backend.statuswords)
    health = backend.health()
    assert health.connected and health.faults == ()
    state = backend.read_state()
    np.testing.assert_allclose(state.q, Q0, atol=RESOLUTION)  # enabling did not move the drives
    np.testing.assert_array_equal(state.qd, np.zeros(6))
    backend.connect()  # idempotent while enabled
    assert backend.health().errors == 0


def test_command_round_trip_to_the_count_resolution(sim: DriveSim, backend: CANBackend) -> None:
    first = backend.read_state()
    q = Q0 + np.array([0.01, -0.02, 0.03, -0.04, 0.005, 0.0])
    backend.send(zero_command(q))
    state = backend.read_state()
    np.testing.assert_allclose(state.q, q, atol=RESOLUTION + 1e-12)
    assert state.t == pytest.approx(first.t + backend.sync_period_s)
    np.testing.assert_allclose(state.qd, (state.q - first.q) / backend.sync_period_s)
    for k, node in enumerate(NODES):
        assert sim.position_rad(node) == pytest.approx(q[k], abs=RESOLUTION)
    again = backend.read_state()  # no SYNC since: the same state, not a new one
    assert again.t == state.t
    assert backend.health().sends == 1 and backend.health().stale_reads == 0


def test_first_command_far_from_the_measured_q_is_refused(backend: CANBackend) -> None:
    with pytest.raises(BackendError, match="re-seed"):
        backend.send(zero_command(Q0 + 0.2))


def test_stop_puts_every_drive_into_quick_stop(sim: DriveSim, backend: CANBackend) -> None:
    backend.send(zero_command(Q0 + 0.01))
    backend.read_state()
    backend.stop()
    assert backend.states == ("quick_stop_active",) * 6
    assert all(sim.state(n) == "quick_stop_active" for n in NODES)
    assert not backend.health().connected and backend.health().stops == 1
    backend.stop()  # idempotent
    with pytest.raises(BackendError, match="not enabled"):
        backend.send(zero_command(Q0 + 0.01))
    held = backend.read_state()  # reading still works after a stop
    np.testing.assert_allclose(held.q, Q0 + 0.01, atol=RESOLUTION)
    backend.connect()  # the reconnect policy: the whole walk again, seeded from the measured q
    assert backend.states == ("operation_enabled",) * 6 and backend.health().connected


def test_close_sends_nmt_stop(sim: DriveSim, channel: str) -> None:
    b = make_backend(channel)
    b.connect()
    b.send(zero_command(Q0))
    b.close()
    end = time.monotonic() + 2.0
    while time.monotonic() < end and any(sim.node(n).nmt != c.NMT_STOPPED for n in NODES):
        time.sleep(0.005)
    assert all(sim.node(n).nmt == c.NMT_STOPPED for n in NODES)
    assert all(sim.state(n) == "quick_stop_active" for n in NODES)
    b.close()  # idempotent


# -- faults -------------------------------------------------------------------------------------------------


def test_drive_fault_names_the_node(sim: DriveSim, backend: CANBackend, channel: str) -> None:
    backend.read_state()
    sim.inject_fault(3)
    exc = read_until_error(backend, Q0)
    assert type(exc) is BackendError
    assert "node 3" in str(exc) and "drive fault" in str(exc) and "node 2" not in str(exc)
    assert "error" in backend.health().faults
    backend.stop()
    with pytest.raises(BackendError, match=r"node 3 .*reset_faults=True"):
        backend.connect()
    recovered = make_backend(channel, reset_faults=True)
    recovered.connect()
    assert recovered.states == ("operation_enabled",) * 6
    recovered.close()


def test_lost_heartbeat_raises_connection_lost(sim: DriveSim, backend: CANBackend) -> None:
    backend.read_state()
    sim.lose_heartbeat(4)
    exc = read_until_error(backend, Q0)
    assert isinstance(exc, ConnectionLostError)
    assert "node 4" in str(exc) and "heartbeat" in str(exc)
    assert "connection_lost" in backend.health().faults and not backend.health().connected


def test_silent_node_gives_stale_states_then_connection_lost(sim: DriveSim, channel: str) -> None:
    backend = make_backend(channel, tpdo_timeout_s=0.01)
    backend.connect()
    t0 = backend.read_state().t
    sim.lose_heartbeat(5, silent=True)
    backend.send(zero_command(Q0))
    assert backend.read_state().t == t0  # node 5 did not answer the SYNC: stale
    assert "stalled" in backend.health().faults
    exc = read_until_error(backend, Q0)
    assert isinstance(exc, ConnectionLostError) and "node 5" in str(exc)
    backend.close()


def test_stalled_tpdo_gives_stale_states(sim: DriveSim, channel: str) -> None:
    b = make_backend(channel, tpdo_timeout_s=0.01)
    b.connect()
    t0 = b.read_state().t
    sim.stall_tpdo(2)
    for _ in range(3):
        b.send(zero_command(Q0))
        assert b.read_state().t == t0
    assert b.health().stale_reads == 3 and "stalled" in b.health().faults
    sim.restore(2)
    b.send(zero_command(Q0))
    assert b.read_state().t > t0 and "stalled" not in b.health().faults
    b.close()


def test_connect_without_drives_fails_with_a_clear_error(channel: str) -> None:
    b = make_backend(channel, enable_timeout_s=0.1)
    with pytest.raises(ConnectionLostError, match=r"no operational heartbeat"):
        b.connect()
    b.close()


# -- closed loop --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def controller() -> Controller:
    return hybrid_controller()


@pytest.mark.parametrize("seed", LOOP_SEEDS)
def test_closed_loop_reaches_the_target_around_obstacles_over_can(
    controller: Controller, channel: str, seed: int
) -> None:
    scene = scene_on(controller, seed)
    measured: list[np.ndarray] = []

    def watch(cycle: LoopCycle) -> bool:
        measured.append(np.array(cycle.state.q, dtype=float))  # the drives' measured positions
        return False

    with DriveSim(channel=channel, node_ids=NODES, q0=START_Q, heartbeat_period_s=0.02) as drives:
        backend = recording(CANBackend)(
            channel=channel, node_ids=NODES, tpdo_timeout_s=0.2, heartbeat_timeout_s=1.0, enable_timeout_s=3.0
        )
        loop = ControlLoop(controller, backend, rate_hz=500, config=LoopConfig(), clock=SimulatedClock())
        result = loop.run(duration_s=4.0, until=watch)
        q = np.array([drives.position_rad(n) for n in NODES])
        states = [drives.state(n) for n in NODES]
        backend.close()
    assert result.outcome == "completed" and result.exception is None, result.reason
    assert result.stats.cycles == 2000 and result.stats.stale_states == 0
    assert result.stop_sent and states == ["quick_stop_active"] * 6
    error = float(np.linalg.norm(controller.robot.tcp_position(q) - scene.target))
    assert error < 2e-3
    # Around the obstacles, never through them: every kind of clearance at the measured positions (which are
    # the commands to the count resolution).
    assert len(measured) == 2000
    margins = clearance_margins(controller.robot, measured, scene.obstacles, controller.config.safety)
    assert min(margins.values()) >= -1e-5, margins
    if LOOP_SEEDS[seed]:
        assert result.stats.statuses.get("limited", 0) > 100  # the safety filter was at work
    assert_commands_within_limits(backend.sent, controller.limits, controller.dt_s)
