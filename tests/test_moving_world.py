"""A moving world: obstacles that move (their velocities given or estimated), pauses that end by themselves,
faults that latch, moving and invalid targets, implausible states."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ippo_ctrl import Controller, ControllerConfig, RobotState, Sphere
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.tracking import VelocityTracker
from tests.clearance_oracle import ClearanceOracle
from tests.policy_helpers import ScriptedPolicy

Q0 = np.array(START_Q)
DT = 0.002
ORACLE = ClearanceOracle("ur5e")


@pytest.fixture
def scripted(tmp_path: Path) -> ScriptedPolicy:
    return ScriptedPolicy.make(tmp_path / "p", observation_size=19)


def forearm_middle(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The forearm capsule's middle [m] and its unit axis at ``q``, from the oracle's own model."""
    a, b = ORACLE.segments(q)
    i = ORACLE.names.index("forearm_tube")
    axis = b[i] - a[i]
    return 0.5 * (a[i] + b[i]), axis / np.linalg.norm(axis)


# -- velocity estimates ----------------------------------------------------------------------------------------


def test_the_tracker_follows_a_constant_velocity_without_a_steady_error() -> None:
    tracker = VelocityTracker(time_constant_s=0.02)
    v = np.array([[0.3, -0.2, 0.1], [0.0, 0.0, -1.6]])
    start = np.array([[0.5, 0.0, 0.3], [0.2, 0.4, 0.9]])
    rng = np.random.default_rng(0)
    estimates = [tracker.update(start + v * k * DT + rng.normal(0, 1e-5, (2, 3)), k * DT) for k in range(200)]
    assert np.all(estimates[0] == 0.0)  # the first sample has nothing to difference
    settled = np.array(estimates[100:])  # 0.2 s in: ten time constants
    np.testing.assert_allclose(settled.mean(axis=0), v, atol=2e-3)
    assert float(np.abs(settled - v).max()) < 0.02
    # 6.5 time constants settle a step to 1 %: not before
    early = np.abs(estimates[20] - v).max()
    assert early > 0.01 * 1.6


def test_the_tracker_rejects_time_running_backwards_and_restarts_on_a_new_count() -> None:
    tracker = VelocityTracker()
    tracker.update(np.zeros((1, 3)), 1.0)
    tracker.update(np.full((1, 3), 0.01), 1.002)
    with pytest.raises(InvalidInputError, match="timestamps must increase"):
        tracker.update(np.zeros((1, 3)), 0.5)
    assert np.all(tracker.update(np.zeros((2, 3)), 1.004) == 0.0)  # two points now: a fresh start


def test_set_obstacles_with_timestamps_estimates_missing_velocities(scripted: ScriptedPolicy) -> None:
    c = Controller(scripted)
    moving = np.array([0.0, 0.5, 0.0])
    given = np.array([0.2, 0.0, 0.0])
    for k in range(100):
        t = k * DT
        c.set_obstacles([Sphere([0.6, -0.4 + 0.5 * t, 0.6], 0.03), Sphere([0.0, 0.6, 0.8], 0.03, given)], t=t)
    v = c.collision.obstacle_velocities
    np.testing.assert_allclose(v[0], moving, atol=1e-3)  # estimated from the centres
    np.testing.assert_array_equal(v[1], given)  # its own velocity is kept
    c.set_obstacles([Sphere([0.6, -0.4, 0.6], 0.03)])  # no timestamp: as given (static)
    assert not c.collision.obstacles_moving


# -- moving obstacles: evade, pause and resume -----------------------------------------------------------------


def run_past(c: Controller, start: np.ndarray, velocity: np.ndarray, seconds: float, radius: float = 0.05) -> dict:
    """Step ``c`` (hybrid, holding its target) while a sphere moves from ``start`` at ``velocity`` [m/s]:
    the statuses, status changes, and the oracle's smallest obstacle clearance overall and while the
    command moves (the sphere where it is when the command takes effect)."""
    q, qd = Q0.copy(), np.zeros(6)
    out = {"statuses": [], "clearance": np.inf, "moving_clearance": np.inf, "q": Q0}
    for k in range(round(seconds / DT)):
        t = k * DT
        c.set_obstacles([Sphere(start + velocity * t, radius, velocity)])
        cmd = c.step(RobotState(q, qd, t))
        q, qd = cmd.q, cmd.qd
        out["statuses"].append(cmd.status)
        clearance = ORACLE.clearances(q, [Sphere(start + velocity * (t + DT), radius)]).obstacle
        out["clearance"] = min(out["clearance"], clearance)
        if np.any(np.abs(qd) > 1e-6):
            out["moving_clearance"] = min(out["moving_clearance"], clearance)
    out["q"] = q
    return out


def holding(scripted: ScriptedPolicy, **settings: object) -> Controller:
    c = Controller(scripted, config=ControllerConfig(mode="hybrid", **settings))  # type: ignore[arg-type]
    c.set_target(c.robot.tcp_position(Q0))
    return c


def test_an_obstacle_coming_straight_at_the_forearm_is_evaded(scripted: ScriptedPolicy) -> None:
    """At 0.1 m/s from the side, the forearm gives way: the clearance holds (oracle) with no pause."""
    middle, axis = forearm_middle(Q0)
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    run = run_past(holding(scripted), middle - 0.4 * side, 0.1 * side, 3.0)
    assert "limited" in run["statuses"]  # the filter moved the arm
    assert "paused" not in run["statuses"][:1500]  # evaded while the sphere closed in
    assert run["clearance"] > 0.02 - 1e-3  # the obstacle clearance, less the rows' first-order slack
    assert run["moving_clearance"] > 0.02 - 1e-3


@pytest.mark.parametrize("speed", [0.3, 0.5, 1.0])
def test_a_cornered_arm_is_at_rest_before_contact_and_goes_on_when_the_obstacle_has_passed(
    scripted: ScriptedPolicy, speed: float
) -> None:
    """From above, straight at the forearm, the sphere would pin the arm to the table: the arm evades while
    it can, pauses at rest before the sphere reaches it (no contact while the command moves), and carries
    on by itself once the sphere has gone by."""
    middle, _ = forearm_middle(Q0)
    down = np.array([0.0, 0.0, -1.0])
    run = run_past(holding(scripted), middle - 0.5 * down, speed * down, 1.6 / speed + 2.0)
    statuses = run["statuses"]
    assert "paused" in statuses
    assert run["moving_clearance"] > 0.0  # no contact while the command moves
    first_pause = statuses.index("paused")
    assert statuses[-1] in ("ok", "limited") and "ok" in statuses[first_pause:]  # resumed by itself


def test_a_world_stop_latches_when_auto_resume_is_off(scripted: ScriptedPolicy) -> None:
    middle, _ = forearm_middle(Q0)
    down = np.array([0.0, 0.0, -1.0])
    run = run_past(holding(scripted, auto_resume=False), middle - 0.5 * down, 1.0 * down, 3.0)
    statuses = run["statuses"]
    stop = next(k for k, s in enumerate(statuses) if s not in ("ok", "limited"))
    assert set(statuses[stop:]) <= {"stopping", "stopped"} and statuses[-1] == "stopped"


def test_a_fault_latches_until_resume(scripted: ScriptedPolicy) -> None:
    c = holding(scripted)
    c.set_target(c.robot.tcp_position(Q0) + np.array([0.03, 0.0, 0.0]))  # within hybrid_radius_m: the task leads
    q, qd = Q0.copy(), np.zeros(6)
    for k in range(20):
        cmd = c.step(RobotState(q, qd, k * DT))
        q, qd = cmd.q, cmd.qd
    assert np.any(np.abs(qd) > 1e-3)
    cmd = c.step(RobotState(q + 0.2, qd, 20 * DT))  # the arm is not where it was sent: a fault
    assert cmd.status == "stopping" and "from the last command" in cmd.diagnostics.reason
    for k in range(21, 600):  # the world is clear, the state good again: still stopped
        cmd = c.step(RobotState(cmd.q, cmd.qd, k * DT))
    assert cmd.status == "stopped"
    c.resume()
    cmd = c.step(RobotState(cmd.q, cmd.qd, 600 * DT))
    assert cmd.status in ("ok", "limited")


# -- targets -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("given", ["velocity", "timestamps"])
def test_a_target_moving_on_a_circle_is_tracked_within_a_millimetre(scripted: ScriptedPolicy, given: str) -> None:
    """A 5 cm circle at 5 cm/s: the task term feeds the target's velocity forward (given, or estimated from
    the timestamps), so the steady lag stays under 1 mm; without it the lag is about 1 cm."""
    c = holding(scripted)
    tcp0 = c.robot.tcp_position(Q0)
    radius, rate = 0.05, 1.0  # [m], [rad/s]: 5 cm/s
    center = tcp0 - np.array([radius, 0.0, 0.0])

    def target(t: float) -> np.ndarray:
        return center + radius * np.array([np.cos(rate * t), np.sin(rate * t), 0.0])

    q, qd, lag = Q0.copy(), np.zeros(6), []
    for k in range(4000):
        t = k * DT
        if given == "velocity":
            c.set_target(target(t), velocity=radius * rate * np.array([-np.sin(rate * t), np.cos(rate * t), 0.0]))
        else:
            c.set_target(target(t), t=t)
        cmd = c.step(RobotState(q, qd, t))
        assert cmd.status == "ok"
        q, qd = cmd.q, cmd.qd
        lag.append(float(np.linalg.norm(ORACLE.robot.tcp_position(q) - target(t + DT))))
    assert max(lag[2000:]) < 1e-3


@pytest.mark.parametrize(
    ("target", "reason"),
    [
        (np.array([5.0, 5.0, 5.0]), "out of reach"),
        (np.array([0.4, -0.3, -0.05]), "under the table"),
        (None, "from obstacle 0's surface"),
    ],
)
def test_an_invalid_target_pauses_with_its_reason_until_it_is_valid(
    scripted: ScriptedPolicy, target: np.ndarray | None, reason: str
) -> None:
    c = holding(scripted)
    tcp0 = c.robot.tcp_position(Q0)
    good = tcp0 + np.array([0.03, 0.0, 0.0])  # within hybrid_radius_m: the task term reaches it
    if target is None:  # a target inside an obstacle's clearance
        target = good
        c.set_obstacles([Sphere(good + np.array([0.0, 0.0, 0.03]), 0.02)])
    c.set_target(target)
    q, qd = Q0.copy(), np.zeros(6)
    for k in range(50):
        cmd = c.step(RobotState(q, qd, k * DT))
        q, qd = cmd.q, cmd.qd
        assert cmd.status == "paused" and reason in cmd.diagnostics.reason
    c.set_obstacles([])
    c.set_target(good)
    for k in range(50, 800):
        cmd = c.step(RobotState(q, qd, k * DT))
        q, qd = cmd.q, cmd.qd
    assert cmd.status == "ok" and float(np.linalg.norm(ORACLE.robot.tcp_position(q) - good)) < 2e-3


def test_reach_gap_is_conservative_and_catches_far_points() -> None:
    robot = ORACLE.robot
    rng = np.random.default_rng(1)
    reached = [robot.tcp_position(rng.uniform(robot.limits.lower, robot.limits.upper)) for _ in range(2000)]
    assert max(robot.reach_gap(p) for p in reached) < 0.0  # every reachable point passes
    assert robot.reach_gap([1.2, 0.0, 0.2]) > 0.0 and robot.reach_gap([0.0, 0.0, 1.3]) > 0.0


# -- implausible states --------------------------------------------------------------------------------------


@pytest.mark.parametrize("first", [True, False])
def test_a_50_rad_s_state_is_a_sensor_fault_and_the_command_stays_within_the_limits(
    scripted: ScriptedPolicy, first: bool
) -> None:
    c = holding(scripted)
    c.set_target(c.robot.tcp_position(Q0) + np.array([0.03, 0.0, 0.0]))
    q, qd, k = Q0.copy(), np.zeros(6), 0
    if not first:
        for k in range(30):
            cmd = c.step(RobotState(q, qd, k * DT))
            q, qd = cmd.q, cmd.qd
    wild = qd.copy()
    wild[2] = 50.0
    cmds = [c.step(RobotState(q, wild, (k + 1) * DT))]
    assert cmds[0].status in ("stopping", "stopped") and "implausible state" in cmds[0].diagnostics.reason
    for j in range(600):  # from 3.14 rad/s (the limit), steering off the table: about 1 s to rest
        cmds.append(c.step(RobotState(cmds[-1].q, cmds[-1].qd, (k + 2 + j) * DT)))
    assert cmds[-1].status == "stopped"
    lim = c.limits
    for cmd in cmds:
        assert np.all(np.abs(cmd.qd) <= lim.velocity * (1 + 1e-9))
        assert np.all(np.abs(cmd.qdd) <= lim.acceleration * (1 + 1e-9))
        assert np.all(cmd.q >= lim.lower) and np.all(cmd.q <= lim.upper)


@pytest.mark.parametrize(("t_next", "reason"), [(0.01, "went backwards"), (0.04 + 0.6, "jumped by")])
def test_timestamps_that_run_backwards_or_jump_are_faults(scripted: ScriptedPolicy, t_next: float, reason: str) -> None:
    c = holding(scripted)
    q, qd = Q0.copy(), np.zeros(6)
    for k in range(21):
        cmd = c.step(RobotState(q, qd, k * DT))
        q, qd = cmd.q, cmd.qd
    cmd = c.step(RobotState(q, qd, t_next))
    assert cmd.status in ("stopping", "stopped") and reason in cmd.diagnostics.reason
    c2 = holding(scripted)  # an unchanged timestamp (no clock) is fine
    for _ in range(5):
        cmd = c2.step(RobotState(Q0, np.zeros(6)))
    assert cmd.status == "ok"


def ruckig_brake_way(v: float, a: float, a_max: float, j_max: float, dt: float = 2e-4) -> tuple[float, float]:
    """Ruckig's own time-optimal brake of one joint from (v, a) to rest, sampled every ``dt``: the way to the
    point farthest along the motion and the way to rest [rad], signed as the motion."""
    from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig

    otg, inp, out = Ruckig(1, dt), InputParameter(1), OutputParameter(1)
    inp.control_interface = ControlInterface.Velocity
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [v], [a]
    inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [10.0], [a_max], [j_max]
    sign = np.sign(v) if v else np.sign(a)
    far = 0.0
    while otg.update(inp, out) == Result.Working:
        far = max(far, sign * out.new_position[0])
        out.pass_to_input(inp)
    return sign * max(far, sign * out.new_position[0]), out.new_position[0]


def test_brake_travel_bounds_ruckigs_brake_and_finds_where_it_turns_back() -> None:
    """The evasion check's brake model against Ruckig's own brake: the farthest point is never short of
    Ruckig's, and where an acceleration that brakes too hard makes the joint overshoot rest and turn back, both
    turn back and come to rest at the same place."""
    from ippo_ctrl.safety.evasion import brake_travel

    rng = np.random.default_rng(7)
    turned = 0
    for _ in range(200):
        a_max, j_max = 8.0, float(rng.choice([50.0, 100.0]))
        v, a = float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-a_max, a_max))
        far, rest = (
            float(w[0]) for w in brake_travel(np.array([v]), np.array([a]), np.array([a_max]), np.array([j_max]))
        )
        r_far, r_rest = ruckig_brake_way(v, a, a_max, j_max)
        sign = np.sign(v) if v else np.sign(a)
        assert sign * far >= sign * r_far - 1e-6, (v, a, far, r_far)
        if abs(v) < a * a / (2 * j_max) and v * a < 0:  # it overshoots rest
            turned += 1
            assert far != rest and rest == pytest.approx(r_rest, abs=2e-5), (v, a, rest, r_rest)
        else:
            assert sign * rest >= sign * r_rest - 1e-6, (v, a, rest, r_rest)
    assert turned >= 10
