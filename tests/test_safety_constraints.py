"""Each safety constraint on its own: G and h inspected without a solver, Jacobians by finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from ippo_ctrl.robot.collision import CollisionModel, NearPair, NearSet, PairInfo
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import (
    Constraint,
    MotionState,
    acceleration_limit,
    approach_bound,
    braking_speed,
    jerk_limit,
    obstacle_clearance,
    position_limit,
    self_collision,
    table_clearance,
    velocity_limit,
)
from ippo_ctrl.safety._pair_rows import DamperParams, damper_rows
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Sphere
from tests.jacobian_oracle import compute_jacobians, distance_gradient, point_jacobian

DT = 0.002
ROBOT = RobotModel.from_name("ur5e")
LIM = ROBOT.limits
FRAME_IDS = {c.link: ROBOT.model.getFrameId(c.link) for c in ROBOT.capsules}
PARAMS = DamperParams(DT, LIM.acceleration, 0.5, 0.08, 0.05, 0.0)


def state(q: object = START_Q, qd: object = None, qdd: object = None) -> MotionState:
    z = np.zeros(6)
    return MotionState(
        np.array(q, dtype=float), z if qd is None else np.array(qd, float), z if qdd is None else np.array(qdd, float)
    )


def test_constraint_basics() -> None:
    c = Constraint(np.array([[1.0, 0.0]]), np.array([2.0]))
    assert not c.inactive and Constraint.empty(2).inactive
    assert c.violation(np.array([3.0, 5.0])) == pytest.approx(1.0)
    assert Constraint.empty(2).violation(np.zeros(2)) == -np.inf


def test_braking_speed_stops_exactly_within_the_distance() -> None:
    d = np.array([0.0, 0.01, 0.3, 2.0])
    v = braking_speed(d, 8.0, 0.08)
    np.testing.assert_allclose(v * 0.08 + v**2 / (2 * 8.0), d, atol=1e-12)
    assert braking_speed(-1.0, 8.0, 0.08) == 0.0


def test_approach_bound_is_zero_at_the_clearance_and_grows() -> None:
    assert approach_bound(0.02, 0.02, 2.0, 0.08, 0.05) == 0.0
    assert approach_bound(0.0, 0.02, 2.0, 0.08, 0.05) == 0.0  # inside: only moving apart
    values = [approach_bound(d, 0.02, 2.0, 0.08, 0.05) for d in (0.03, 0.05, 0.1, 0.2)]
    assert values == sorted(values)
    assert values[0] == pytest.approx(min(0.01 / 0.05, float(braking_speed(0.01, 2.0, 0.08))))


def test_position_limit_is_braking_aware() -> None:
    q = np.array([6.0, 0.0, 3.0, -6.0, 0.0, 0.0])
    c = position_limit(state(q), LIM.lower, LIM.upper, LIM.acceleration, DT, 0.08, 0.02)
    assert c.G.shape == (12, 6) and c.h.shape == (12,)
    up, lo = c.h[:6], c.h[6:]
    d_up = LIM.upper - 0.02 - q
    # Joint 0 is 0.263 rad from its upper bound: a speed v toward it must stop in time.
    assert up[0] * 0.08 + up[0] ** 2 / (2 * 8.0) == pytest.approx(d_up[0])
    assert up[0] < LIM.velocity[0]
    np.testing.assert_array_equal(c.G[:6], np.eye(6))
    np.testing.assert_array_equal(c.G[6:], -np.eye(6))
    # At the margin: no further motion toward the limit, free motion away.
    at = position_limit(state(LIM.upper - 0.02), LIM.lower, LIM.upper, LIM.acceleration, DT, 0.08, 0.02)
    np.testing.assert_array_equal(at.h[:6], 0.0)
    assert np.all(at.h[6:] > 1.0)
    assert lo[3] < LIM.velocity[3]  # joint 3 sits near its lower bound


def test_position_limit_keeps_the_next_cycle_inside() -> None:
    q = LIM.upper - 0.02 - 1e-4
    c = position_limit(state(q), LIM.lower, LIM.upper, LIM.acceleration, DT, 0.08, 0.02)
    assert np.all(q + c.h[:6] * DT <= LIM.upper - 0.02 + 1e-15)


def test_velocity_limit_rows() -> None:
    c = velocity_limit(state(qd=np.full(6, 1.0)), LIM.velocity, LIM.jerk, DT)
    assert c.G.shape == (12, 6)  # one upper and one lower bound per joint: the tighter of |x| <= v_max and ramp-down
    assert c.violation(LIM.velocity) > 0  # accelerating to v_max from 1 rad/s leaves no room to ramp down
    assert c.violation(np.full(6, 1.0)) <= 0
    at_max = velocity_limit(state(qd=LIM.velocity), LIM.velocity, LIM.jerk, DT)
    assert at_max.violation(LIM.velocity) <= 1e-12
    assert at_max.violation(LIM.velocity + 1e-6) > 0


def test_acceleration_limit_rows() -> None:
    qd = np.linspace(-1, 1, 6)
    c = acceleration_limit(state(qd=qd), LIM.acceleration, DT)
    assert c.violation(qd + LIM.acceleration * DT) == pytest.approx(0.0, abs=1e-15)
    assert c.violation(qd - LIM.acceleration * DT * 1.001) > 0


def test_jerk_limit_rows() -> None:
    qd, qdd = np.full(6, 0.5), np.full(6, 2.0)
    c = jerk_limit(state(qd=qd, qdd=qdd), LIM.jerk, DT)
    centre = qd + qdd * DT
    assert c.violation(centre) < 0
    assert c.violation(centre + LIM.jerk * DT * DT) == pytest.approx(0.0, abs=1e-15)
    assert c.violation(centre - 1.01 * LIM.jerk * DT * DT) > 0


def _fd_gradient(cm: CollisionModel, q: np.ndarray, index: int, eps: float = 1e-6) -> np.ndarray:
    out = np.zeros(6)
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        out[i] = (cm.all_distances(q + dq).distance[index] - cm.all_distances(q - dq).distance[index]) / (2 * eps)
    return out


@pytest.mark.parametrize("seed", range(4))
def test_distance_gradients_match_finite_differences(seed: int) -> None:
    """``-n^T (J_a - J_b)`` is the gradient of the Coal distance for obstacle, table and self pairs."""
    rng = np.random.default_rng(seed)
    robot = RobotModel.from_name("ur5e")
    cm = CollisionModel(robot, [Sphere(rng.uniform([-0.5, -0.5, 0.1], [0.5, 0.5, 0.7]), 0.05)])
    checked = 0
    for _ in range(20):
        q = rng.uniform(-3.0, 3.0, 6)
        _, near = cm.near_pairs(q, 0.3)
        compute_jacobians(robot, q)
        for pair in near[:4]:
            n = np.asarray(pair.normal)
            g = distance_gradient(robot, FRAME_IDS[pair.info.link], pair.point_robot, n)
            np.testing.assert_allclose(
                g, n @ point_jacobian(robot, FRAME_IDS[pair.info.link], pair.point_robot), atol=1e-12
            )
            if pair.info.kind == "self":
                g = g - distance_gradient(robot, FRAME_IDS[pair.info.other_link], pair.point_other, n)
            np.testing.assert_allclose(-g, _fd_gradient(cm, q, pair.index), atol=1e-6)
            checked += 1
    assert checked > 0


def _near(cm: CollisionModel, q: np.ndarray, kind: str) -> tuple[list[NearPair], NearSet]:
    """The pairs of ``kind`` near ``q`` as a list and as the filter's arrays (same order), Jacobians at ``q``."""
    _, near = cm.near_pairs(q, 0.25)
    _, arrays = cm.near_set(q, 0.25, jacobians=True)
    pairs = [p for p in near if p.info.kind == kind]
    subset = arrays.of(kind)
    assert subset.index.tolist() == [p.index for p in pairs]
    return pairs, subset


def test_obstacle_clearance_rows_and_moving_obstacles() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q)
    tcp = robot.tcp_position(q)
    still = Sphere(tcp + np.array([0.0, 0.0, 0.12]), 0.025)
    cm = CollisionModel(robot, [still], table=None, self_collision=False)
    pairs, near = _near(cm, q, "obstacle")
    assert pairs
    c = obstacle_clearance(robot, near, cm.obstacles, np.zeros(6), 0.02, PARAMS)
    assert c.G.shape == (len(pairs), 6)
    for row, pair in zip(range(len(pairs)), pairs, strict=True):
        np.testing.assert_allclose(c.G[row], -_fd_gradient(cm, q, pair.index), atol=1e-6)
        decel = 0.5 * float(np.abs(c.G[row]) @ LIM.acceleration)
        assert c.h[row] == pytest.approx(approach_bound(pair.distance, 0.02, decel, 0.08, 0.05))
    # The same obstacle moving toward the arm at 0.5 m/s lowers each bound by 0.5 n^T v_dir.
    n = np.asarray(pairs[0].normal)
    moving = Sphere(still.center, 0.025, -0.5 * n)
    c2 = obstacle_clearance(robot, near, [moving], np.zeros(6), 0.02, PARAMS)
    assert c2.h[0] == pytest.approx(c.h[0] - 0.5)


def test_lead_row_brakes_an_accelerating_approach() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q)
    cm = CollisionModel(robot, [Sphere(robot.tcp_position(q) + np.array([0.0, 0.0, 0.12]), 0.025)], table=None)
    _, near = _near(cm, q, "obstacle")
    first = NearSet(*(field[:1] for field in near[:-1]), {"obstacle": (0, 1)})
    lead = DamperParams(DT, LIM.acceleration, 0.5, 0.08, 0.05, 0.08)
    c = damper_rows(robot, first, np.zeros(6), 0.02, lead)
    assert c.G.shape == (2, 6)
    np.testing.assert_allclose(c.G[1], (1 + 0.08 / DT) * c.G[0])
    assert c.h[1] == pytest.approx(c.h[0])  # from rest the lead row only limits how fast the approach grows


def test_table_clearance_rows() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array([-2.3, 0.14, -0.2, -2.19, 0.71, 1.76])  # forearm and wrist low over the table
    cm = CollisionModel(robot, [], self_collision=False)
    pairs, near = _near(cm, q, "table")
    assert pairs
    c = table_clearance(robot, near, np.zeros(6), 0.01, PARAMS)
    for row, pair in enumerate(pairs):
        np.testing.assert_allclose(np.asarray(pair.normal), [0, 0, -1], atol=1e-9)
        np.testing.assert_allclose(c.G[row], -_fd_gradient(cm, q, pair.index), atol=1e-6)


def test_self_collision_rows_use_both_witness_points() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array([0.0, -1.57, 2.6, -1.0, 1.57, 0.0])  # wrist folded back toward the upper arm
    cm = CollisionModel(robot, [], table=None)
    pairs, near = _near(cm, q, "self")
    assert pairs
    c = self_collision(robot, near, np.zeros(6), 0.01, PARAMS)
    for row, pair in enumerate(pairs):
        np.testing.assert_allclose(c.G[row], -_fd_gradient(cm, q, pair.index), atol=1e-6)


def test_degenerate_normal_gives_an_infeasible_row() -> None:
    info = PairInfo("obstacle", "wrist_3_link", "wrist_3", "obstacle_0", obstacle=0)
    p = np.array([0.1, 0.2, 0.3])
    pair = NearPair(0, float("nan"), p, p, np.array([np.nan, np.nan, np.nan]), info)
    up = np.array([0.0, 0.0, 0.1])
    good = NearPair(1, 0.1, p, p + up, 20 * up, info)  # a normal of length 2: rescaled to unit
    compute_jacobians(ROBOT, np.array(START_Q))
    c = damper_rows(ROBOT, NearSet.from_pairs([pair, good], FRAME_IDS), np.zeros(6), 0.02, PARAMS)
    assert c.G.shape == (2, 6)
    np.testing.assert_array_equal(c.G[0], 0.0)  # the degenerate pair: 0 x <= -1, infeasible on purpose
    assert c.h[0] == -1.0
    assert np.any(c.G[1] != 0.0)
    only_bad = damper_rows(ROBOT, NearSet.from_pairs([pair], FRAME_IDS), np.zeros(6), 0.02, PARAMS)
    assert only_bad.violation(np.zeros(6)) > 0


@pytest.mark.parametrize("seed", range(3))
def test_near_pairs_match_all_distances(seed: int) -> None:
    """The filter's fast query returns exactly the pairs of ``all_distances`` inside the influence distance."""
    rng = np.random.default_rng(seed)
    robot = RobotModel.from_name("ur5e")
    obstacles = [Sphere(rng.uniform([-0.5, -0.5, 0.1], [0.5, 0.5, 0.7]), 0.04) for _ in range(3)]
    cm = CollisionModel(robot, obstacles)
    for _ in range(10):
        q = rng.uniform(-3.0, 3.0, 6)
        nearest, near = cm.near_pairs(q, 0.25)
        full = cm.all_distances(q)
        assert nearest == pytest.approx(float(full.distance.min()), abs=1e-12)
        assert sorted(p.index for p in near) == sorted(np.flatnonzero(full.distance < 0.25).tolist())
        for p in near:
            assert p.info == full.pairs[p.index]
            assert p.distance == pytest.approx(full.distance[p.index], abs=1e-12)
            np.testing.assert_allclose(p.normal, full.normal[p.index], atol=1e-12)
            np.testing.assert_allclose(p.point_robot, full.point_robot[p.index], atol=1e-12)
            np.testing.assert_allclose(p.point_other, full.point_other[p.index], atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_filter_rows_are_the_three_clearance_constraints(seed: int) -> None:
    """The filter's one-pass distance rows equal obstacle_clearance, table_clearance and self_collision on the
    pairs of their kind (moving obstacles, the lead row and the relaxed rows included)."""
    from ippo_ctrl.safety import SafetyConfig, SafetyFilter
    from ippo_ctrl.safety.filter import CLEARANCE_BUFFER_M

    rng = np.random.default_rng(seed)
    robot = RobotModel.from_name("ur5e")
    q = np.array([0.0, -1.57, 2.6, -1.0, 1.57, 0.0]) if seed % 2 else np.array([-2.3, 0.14, -0.2, -2.19, 0.71, 1.76])
    q = q + rng.uniform(-0.05, 0.05, 6)
    tcp = robot.tcp_position(q)
    obstacles = [Sphere(tcp + rng.uniform(-0.2, 0.2, 3), 0.03, rng.uniform(-0.5, 0.5, 3)) for _ in range(3)]
    cm = CollisionModel(robot, obstacles)
    f = SafetyFilter(robot, cm, robot.limits, SafetyConfig())
    st_state = state(q, rng.uniform(-0.3, 0.3, 6))
    _, near = cm.near_set(q, f.config.influence_m, jacobians=True)
    assert near.size > 0
    for relaxed in (False, True):
        params = f._params[relaxed]
        s, buffer = f.config, CLEARANCE_BUFFER_M  # the filter keeps this beyond each clearance
        expected = {
            "obstacle": obstacle_clearance(
                robot, near.of("obstacle"), cm.obstacles, st_state.qd, s.obstacle_clearance_m + buffer, params
            ),
            "table": table_clearance(robot, near.of("table"), st_state.qd, s.table_clearance_m + buffer, params),
            "self": self_collision(robot, near.of("self"), st_state.qd, s.self_clearance_m + buffer, params),
        }
        got = dict(f._distance_rows(near, st_state.qd, relaxed)[2])
        assert set(got) == {kind for kind, c in expected.items() if not c.inactive}
        for kind, c in got.items():
            np.testing.assert_allclose(c.G, expected[kind].G, rtol=1e-10, atol=1e-12)
            # atol: a pair the joints barely move (|g| ~ 1e-15, e.g. the shoulder capsule over the table) gets a
            # bound of ~1e-9 m/s that depends on the rounding of g
            np.testing.assert_allclose(c.h, expected[kind].h, rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("scale", [1.0, 0.5, 0.1])
def test_joint_bounds_stay_feasible_while_accelerating_into_the_velocity_limit(scale: float) -> None:
    """Full throttle, then full brake, then full throttle the other way, every cycle at the edge of the box:
    the velocity row must be invariant under the acceleration and jerk rows (lb <= ub at every cycle, and
    |x| <= v_max), whatever the limit scales (the docs example at 0.1 once found 1.8e-5 rad/s of overlap)."""
    from ippo_ctrl.safety._kernels import joint_bounds
    from ippo_ctrl.safety.velocity_limit import velocity_bounds

    v, a, j = scale * LIM.velocity, scale * LIM.acceleration, scale * LIM.jerk
    upper_m, lower_m = np.full(6, 1e3), np.full(6, -1e3)  # position rows out of the way
    q, qd, qdd = np.zeros(6), np.zeros(6), np.zeros(6)
    worst = -np.inf
    for k in range(6000):
        lo, hi, lb, ub = joint_bounds(q, qd, qdd, upper_m, lower_m, v, a, j, DT, 0.0)
        if k % 500 == 0:  # the compiled row is the module's velocity_bounds
            ref = velocity_bounds(MotionState(q, qd, qdd), v, j, DT)
            np.testing.assert_allclose(lo[1], ref[0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(hi[1], ref[1], rtol=0, atol=1e-12)
        worst = max(worst, float(np.max(lb - ub)))
        phase = (k // 1500) % 4  # up, hold the edge, down, back
        x = ub if phase in (0, 1) else lb
        x = np.minimum(np.maximum(x, lb), ub) if np.all(lb <= ub) else x
        qdd = (x - qd) / DT
        q, qd = q + x * DT, x
        assert np.all(np.abs(qd) <= v + 1e-12), k
    assert worst <= 0.0, f"velocity bound inconsistent with the jerk row by {worst:.3g} rad/s"


@pytest.mark.parametrize("reaction_s", [0.08, 0.2])
def test_joint_bounds_stay_feasible_while_accelerating_into_a_position_limit(reaction_s: float) -> None:
    """Every joint driven toward its upper position limit at the edge of the box (the largest velocity the
    bounds allow, every cycle), the case where a random policy once met the limit still accelerating: the
    braking bound fell faster than the jerk limit let the velocity follow (lb > ub, the filter stopped the
    arm). With the position lead the bounds stay consistent, the joint comes to rest inside the margin, and
    the compiled lead row is the module's position_lead_bounds."""
    from ippo_ctrl.safety._kernels import joint_bounds
    from ippo_ctrl.safety.position_limit import position_lead_bounds

    margin = 0.02
    upper_m, lower_m = LIM.upper - margin, LIM.lower + margin
    q, qd, qdd = LIM.upper - 1.0, np.zeros(6), np.zeros(6)
    worst = -np.inf
    for k in range(3000):
        lo, hi, lb, ub = joint_bounds(
            q, qd, qdd, upper_m, lower_m, LIM.velocity, LIM.acceleration, LIM.jerk, DT, reaction_s
        )
        if k % 100 == 0:
            low, high = np.max(lo[:4], axis=0), np.min(hi[:4], axis=0)
            ref = position_lead_bounds(
                MotionState(q, qd, qdd), LIM.lower, LIM.upper, LIM.acceleration, DT, reaction_s, margin, low, high
            )
            np.testing.assert_allclose(lo[4], ref[0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(hi[4], ref[1], rtol=0, atol=1e-12)
        worst = max(worst, float(np.max(lb - ub)))
        x = np.minimum(np.maximum(ub, lb), ub) if np.all(lb <= ub) else ub
        qdd = (x - qd) / DT
        q, qd = q + x * DT, x
        assert np.all(q <= upper_m + 1e-12), k
    assert worst <= 0.0, f"position bound inconsistent with the jerk row by {worst:.3g} rad/s"
    np.testing.assert_allclose(qd, 0.0, atol=1e-6)  # at rest against the limit
