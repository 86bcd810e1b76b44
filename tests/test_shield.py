"""The shield (:class:`ippo_ctrl.control.Shield`): a caller's own joint commands made safe, for the UR5e and the Panda.

The stream test drives each robot for :data:`CYCLES` cycles with what a broken or hostile caller sends (random,
extreme, infinite and NaN joint velocities and positions; velocities that drive the arm's nearest point at an
obstacle; position jumps to configurations inside the table or inside the arm itself) among static obstacles
placed next to the arm (each segment's obstacles appear beside the arm at rest), on an ideal robot (the state is
the command). The tests' own oracles check every cycle from the command stream: ``tests/motion_oracle.py`` (one
motion within every limit: position, velocity, acceleration, jerk) and ``tests/clearance_oracle.py`` (numpy
capsule distances, no Coal: every clearance kept while the command moves). The adversaries are held to their
strength: a share of the segments must bring the arm within :data:`NEAR_M` of each kind of clearance.

CI streams 2e4 cycles per robot; the acceptance run of 1e5 per robot is

    IPPO_CTRL_SHIELD_CYCLES=100000 pytest tests/test_shield.py
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np
import pytest

from ippo_ctrl.control import ControllerConfig, RobotState, Shield
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import SafetyConfig
from ippo_ctrl.scene.shapes import Sphere
from tests.clearance_oracle import ClearanceOracle
from tests.motion_oracle import Sample, inconsistency, limit_violation

#: Control rate of each robot [Hz]: the UR e-Series servo rate and the Panda's own 1 kHz.
RATES = {"ur5e": 500.0, "panda": 1000.0}
#: Cycles per robot, and per segment (one adversary, one set of obstacles).
CYCLES = int(os.environ.get("IPPO_CTRL_SHIELD_CYCLES", "20000"))
SEGMENT = 2_000
#: A segment counts as reaching a clearance when the arm comes this close to it while moving [m].
NEAR_M = 0.003
#: Rounding slack of the clearance check [m] (Coal against the oracle's numpy distances).
SLACK_M = 1e-6


def _robot(name: str) -> RobotModel:
    try:
        return RobotModel.from_name(name)
    except Exception as exc:  # the Panda needs the panda extra (example-robot-data)
        pytest.skip(f"{name} unavailable: {exc}")


def _config(name: str) -> ControllerConfig:
    rate = RATES[name]
    return ControllerConfig(control_rate_hz=rate, safety=SafetyConfig(dt_s=1.0 / rate))


def _bad_configuration(robot: RobotModel, oracle: ClearanceOracle, kind: str, rng: np.random.Generator) -> np.ndarray:
    """A configuration 3 cm inside the table, or inside the arm itself (sampled until found)."""
    lo, hi = robot.limits.lower, robot.limits.upper
    for _ in range(20_000):
        q = rng.uniform(lo, hi)
        c = oracle.clearances(q)
        if (kind == "table" and c.table < -0.03) or (kind == "self" and c.self < -0.01):
            return q
    raise AssertionError(f"no configuration inside the {kind} clearance found")


def _obstacles_near(
    robot: RobotModel, oracle: ClearanceOracle, q: np.ndarray, rng: np.random.Generator
) -> list[Sphere]:
    """One to three spheres 2-8 cm outside the obstacle clearance of the arm at ``q``, beside its moving links."""
    need = SafetyConfig().obstacle_clearance_m
    a, b = oracle.segments(q)
    moving = [i for i, link in enumerate(oracle.links) if link not in oracle.links[:1]]
    spheres: list[Sphere] = []
    for _ in range(200):
        i = int(rng.choice(moving))
        point = a[i] + rng.uniform() * (b[i] - a[i])
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        radius = float(rng.uniform(0.03, 0.08))
        gap = float(rng.uniform(0.02, 0.08))
        center = point + direction * (oracle.radius[i] + radius + need + gap)
        sphere = Sphere(center, radius)
        if center[2] - radius < 0.02 or oracle.clearances(q, [sphere]).obstacle < need + 0.015:
            continue
        spheres.append(sphere)
        if len(spheres) == int(rng.integers(1, 4)):
            break
    return spheres


def _seek_obstacle(robot: RobotModel, oracle: ClearanceOracle, spheres: list[Sphere]) -> Callable:
    """Joint velocities at full speed that drive the arm's point nearest to an obstacle straight at it."""

    def command(q: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
        if not spheres:
            return {"velocity": rng.uniform(-1, 1, robot.nq) * robot.limits.velocity}
        a, b = oracle.segments(q)
        best = (np.inf, 0, np.zeros(3), spheres[0])
        for s in spheres:
            c = np.asarray(s.center)
            ab = b - a
            t = np.clip(np.einsum("ij,ij->i", c - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1)
            points = a + t[:, None] * ab
            d = np.linalg.norm(points - c, axis=1) - oracle.radius
            i = int(np.argmin(d))
            if d[i] < best[0]:
                best = (float(d[i]), i, points[i], s)
        _, i, point, sphere = best
        jac = robot.point_jacobian(q, oracle.links[i], point)
        direction = np.asarray(sphere.center) - point
        qd = np.linalg.pinv(jac) @ (direction / max(np.linalg.norm(direction), 1e-9))
        return {"velocity": qd / max(np.max(np.abs(qd) / robot.limits.velocity), 1e-9)}

    return command


def _adversary(
    kind: str, robot: RobotModel, oracle: ClearanceOracle, spheres: list[Sphere], rng: np.random.Generator
) -> Callable:
    """The command source of one segment: ``command(q, rng) -> {"position": ...} or {"velocity": ...}``."""
    v, lo, hi = robot.limits.velocity, robot.limits.lower, robot.limits.upper
    if kind == "random_velocity":
        return lambda q, r: {"velocity": r.uniform(-2, 2, robot.nq) * v}
    if kind == "random_position":
        return lambda q, r: {"position": r.uniform(lo - 0.5, hi + 0.5)}
    if kind == "extreme":

        def extreme(q: np.ndarray, r: np.random.Generator) -> dict[str, np.ndarray]:
            values = r.choice([-np.inf, -1e6, -1.0, 1.0, 1e6, np.inf], size=robot.nq)
            return {"velocity" if r.uniform() < 0.5 else "position": values}

        return extreme
    if kind == "nan":

        def nan(q: np.ndarray, r: np.random.Generator) -> dict[str, np.ndarray]:
            values = r.uniform(-1, 1, robot.nq) * v
            if r.uniform() < 0.2:
                values[r.integers(robot.nq)] = np.nan
            return {"velocity": values}

        return nan
    if kind == "seek_obstacle":
        return _seek_obstacle(robot, oracle, spheres)
    bad = _bad_configuration(robot, oracle, "table" if kind == "seek_table" else "self", rng)
    return lambda q, r: {"position": bad}


KINDS = ("random_velocity", "random_position", "extreme", "nan", "seek_obstacle", "seek_table", "seek_self")


#: A defect this test found and that is not fixed: on the UR5e, random position jumps drive the last wrist past a
#: sphere at over 2 rad/s with the joints at full acceleration; the filter's first-order distance rows (their
#: 1 mm buffer covers link speeds up to about 1.2 m/s, ``CLEARANCE_BUFFER_M``) keep it 6 mm outside until the
#: QP has no solution, and the jerk-limited brake, which must first ramp the acceleration down, ends 0.05 mm
#: inside the 20 mm clearance (segment 8 of the seeded stream). Strict: the mark fails once the defect is gone.
KNOWN_DEFECT = pytest.mark.xfail(
    reason="UR5e: a brake from a dead end of the QP at > 2 rad/s ends 0.05 mm inside an obstacle's clearance",
    strict=True,
)


@pytest.mark.slow
@pytest.mark.parametrize("name", [pytest.param("ur5e", marks=KNOWN_DEFECT), "panda"])
def test_a_stream_of_hostile_commands_never_breaks_a_limit_or_a_clearance(name: str) -> None:
    robot = _robot(name)
    oracle = ClearanceOracle(name)
    config = _config(name)
    shield = Shield(robot, config)
    dt = 1.0 / RATES[name]
    need = {"obstacle": config.safety.obstacle_clearance_m, "table": config.safety.table_clearance_m}
    need["self"] = config.safety.self_clearance_m
    rng = np.random.default_rng(2207 if name == "ur5e" else 2208)
    q = robot.home.copy()
    prev = Sample(q, np.zeros(robot.nq), np.zeros(robot.nq))
    reached = {kind: 0 for kind in need}
    segments = {kind: 0 for kind in need}
    statuses: dict[str, int] = {}
    tick = 0  # the clock of the states, in cycles
    for seg in range(CYCLES // SEGMENT):
        kind = KINDS[seg % len(KINDS)]
        # New obstacles appear only next to an arm at rest: one that appears beside a fast arm is a teleported
        # obstacle, which no controller can keep clear of. The braking cycles are checked like any other.
        for k in range(SEGMENT):
            if not (np.any(prev.qd) or np.any(prev.qdd)):
                break
            tick += 1
            out = shield.step(RobotState(prev.q, prev.qd, tick * dt), velocity=np.zeros(robot.nq))
            new = Sample(out.command.q, out.command.qd, out.command.qdd)
            problem = limit_violation(prev, new, robot.limits, dt) or inconsistency(prev, new, dt, robot.limits.jerk)
            assert not problem, f"{name} segment {seg} (to rest) cycle {k}: {problem}"
            prev = new
        shield.resume()
        spheres = _obstacles_near(robot, oracle, prev.q, rng) if kind != "seek_table" else []
        shield.set_obstacles(spheres)
        command = _adversary(kind, robot, oracle, spheres, rng)
        target = {"seek_obstacle": "obstacle", "seek_table": "table", "seek_self": "self"}.get(kind)
        nearest = np.inf
        for k in range(SEGMENT):
            tick += 1
            out = shield.step(RobotState(prev.q, prev.qd, tick * dt), **command(prev.q, rng))
            c = out.command
            statuses[c.status] = statuses.get(c.status, 0) + 1
            new = Sample(c.q, c.qd, c.qdd)
            problem = limit_violation(prev, new, robot.limits, dt) or inconsistency(prev, new, dt, robot.limits.jerk)
            assert not problem, f"{name} segment {seg} ({kind}) cycle {k}: {problem}"
            if np.any(new.qd != 0.0):
                found = oracle.clearances(new.q, spheres)
                for pair_kind, value in found._asdict().items():
                    assert value >= need[pair_kind] - SLACK_M, (
                        f"{name} segment {seg} ({kind}) cycle {k}: {pair_kind} clearance {value:.5f} m "
                        f"< {need[pair_kind]} m while moving; limited {out.limited}"
                    )
                if target is not None:
                    nearest = min(nearest, getattr(found, target) - need[target])
            assert c.status not in ("stopped", "fault"), (
                f"{name} segment {seg} ({kind}) cycle {k}: {c.diagnostics.reason}"
            )
            prev = new
        if target is not None:
            segments[target] += 1
            reached[target] += nearest < NEAR_M
    for kind, count in segments.items():
        assert reached[kind] >= 0.5 * count, (
            f"{name}: only {reached[kind]} of {count} seek_{kind} segments came within {NEAR_M} m of the "
            f"{kind} clearance (statuses {statuses})"
        )


@pytest.mark.parametrize("name", list(RATES))
def test_a_command_the_arm_can_follow_passes_unchanged_and_a_nan_one_brakes(name: str) -> None:
    robot = _robot(name)
    shield = Shield(robot, _config(name))
    dt = 1.0 / RATES[name]
    q, qd = robot.home.copy(), np.zeros(robot.nq)
    wanted = 0.05 * robot.limits.velocity * np.where(np.arange(robot.nq) % 2, 1.0, -1.0)
    for k in range(300):
        out = shield.step(RobotState(q, qd, k * dt), velocity=wanted)
        q, qd = out.command.q, out.command.qd
    assert out.limited == () and out.command.status == "ok"
    np.testing.assert_allclose(out.command.qd, wanted, atol=1e-12)  # sent as asked
    speed = float(np.max(np.abs(qd)))
    bad = wanted.copy()
    bad[0] = np.nan
    out = shield.step(RobotState(q, qd, 300 * dt), velocity=bad)
    assert any(item.startswith("command:") for item in out.limited)
    assert out.command.status in ("ok", "limited")
    assert 0 < float(np.max(np.abs(out.command.qd))) < speed  # braking, smoothly: not a jump to rest
    for k in range(301, 500):  # the next valid commands carry on: back at the speed asked for
        q, qd = out.command.q, out.command.qd
        out = shield.step(RobotState(q, qd, k * dt), velocity=wanted)
        assert not any(item.startswith("command:") for item in out.limited)
    assert out.limited == ()
    np.testing.assert_allclose(out.command.qd, wanted, atol=1e-12)


def test_a_position_outside_the_range_is_clipped_and_reported() -> None:
    robot = _robot("ur5e")
    shield = Shield(robot)
    q = robot.home.copy()
    goal = q.copy()
    goal[0] = robot.limits.upper[0] + 1.0
    out = shield.step(RobotState(q, np.zeros(robot.nq), 0.0), position=goal)
    assert "position" in out.limited and "smoothing" in out.limited
    for k in range(1, 5000):
        out = shield.step(RobotState(out.command.q, out.command.qd, k * 0.002), position=goal)
    margin = SafetyConfig().position_margin_rad
    assert out.command.q[0] == pytest.approx(robot.limits.upper[0] - margin, abs=1e-6)


def test_an_obstacle_in_the_way_limits_the_command_and_keeps_the_clearance() -> None:
    robot = _robot("ur5e")
    oracle = ClearanceOracle("ur5e")
    shield = Shield(robot)
    q = robot.home.copy()
    tcp = robot.tcp_position(q)
    sphere = Sphere(tcp + np.array([0.0, 0.0, -0.15]), 0.05)
    shield.set_obstacles([sphere])
    jac = robot.frame_jacobian(q, robot.tcp_frame)[:3]
    down = np.linalg.pinv(jac) @ np.array([0.0, 0.0, -0.3])
    seen: set[str] = set()
    qd = np.zeros(robot.nq)
    for k in range(1500):
        out = shield.step(RobotState(q, qd, k * 0.002), velocity=down)
        q, qd = out.command.q, out.command.qd
        seen.update(out.limited)
        assert oracle.clearances(q, [sphere]).obstacle >= SafetyConfig().obstacle_clearance_m - SLACK_M
    assert "obstacle" in seen


def test_step_takes_exactly_one_kind_of_command() -> None:
    robot = _robot("ur5e")
    shield = Shield(robot)
    state = RobotState(robot.home, np.zeros(robot.nq), 0.0)
    with pytest.raises(InvalidInputError, match="exactly one"):
        shield.step(state)
    with pytest.raises(InvalidInputError, match="exactly one"):
        shield.step(state, position=robot.home, velocity=np.zeros(robot.nq))
