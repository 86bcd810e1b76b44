"""Each safety constraint on its own: its kernel's bounds and rows against hand-computed values, the distance
rows' gradients against finite differences of the Coal distance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ippo_ctrl.robot.collision import CollisionModel, NearPair, NearSet, PairInfo
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import (
    JOINT_LIMITS,
    PAIR_CONSTRAINTS,
    Constraint,
    DamperParams,
    JointLimitParams,
    MotionState,
    approach_bound,
    box,
    braking_speed,
)
from ippo_ctrl.safety.constraints import (
    acceleration,
    jerk,
    obstacle,
    position,
    position_lead,
    self_collision,
    table,
    velocity,
)
from ippo_ctrl.safety.constraints.pairs import rows as pair_kernel
from ippo_ctrl.safety.filter import intersect, joint_bounds
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Sphere
from tests.jacobian_oracle import compute_jacobians, distance_gradient, point_jacobian

DT = 0.002
ROBOT = RobotModel.from_name("ur5e")
LIM = ROBOT.limits
FRAME_IDS = {c.link: ROBOT.model.getFrameId(c.link) for c in ROBOT.capsules}
PARAMS = DamperParams(DT, LIM.acceleration, 0.5, 0.08, 0.05, 0.0)  # no lead row: one row per pair
MARGIN = 0.02


def state(q: object = START_Q, qd: object = None, qdd: object = None) -> MotionState:
    z = np.zeros(6)
    return MotionState(
        np.array(q, dtype=float), z if qd is None else np.array(qd, float), z if qdd is None else np.array(qdd, float)
    )


def joint_params(reaction_s: float = 0.08, scale: float = 1.0, margin: float = MARGIN) -> JointLimitParams:
    return JointLimitParams(
        LIM.lower + margin,
        LIM.upper - margin,
        scale * LIM.velocity,
        scale * LIM.acceleration,
        scale * LIM.jerk,
        DT,
        reaction_s,
    )


def bounds_of(module: object, s: MotionState, p: JointLimitParams) -> tuple[np.ndarray, np.ndarray]:
    """A joint limit's kernel called alone: its ``(lo, hi)``."""
    lo, hi = np.full(6, np.nan), np.full(6, np.nan)
    module.bounds(s, p, lo, hi)
    return lo, hi


def stopping_distance(v: float, a: float, t_r: float) -> float:
    """``v t_r + v^2 / (2 a)``: how far a speed ``v`` travels before it stops, braking at ``a`` after ``t_r``."""
    return v * t_r + v * v / (2.0 * a)


def test_constraint_basics() -> None:
    c = Constraint(np.array([[1.0, 0.0]]), np.array([2.0]))
    assert not c.inactive and Constraint.empty(2).inactive
    assert c.violation(np.array([3.0, 5.0])) == pytest.approx(1.0)
    assert Constraint.empty(2).violation(np.zeros(2)) == -np.inf
    rows = box(np.array([-1.0, -2.0]), np.array([3.0, 4.0]))
    np.testing.assert_array_equal(rows.G, np.vstack([np.eye(2), -np.eye(2)]))
    np.testing.assert_array_equal(rows.h, [3.0, 4.0, 1.0, 2.0])


def test_braking_speed_stops_exactly_within_the_distance() -> None:
    for d in (0.0, 0.01, 0.3, 2.0):
        v = braking_speed(d, 8.0, 0.08)
        assert stopping_distance(v, 8.0, 0.08) == pytest.approx(d, abs=1e-12)
    assert braking_speed(-1.0, 8.0, 0.08) == 0.0
    assert braking_speed(1.0, 8.0, 0.0) == pytest.approx(4.0)  # sqrt(2 a d) without a reaction time


def test_approach_bound_is_zero_at_the_boundary_and_grows() -> None:
    assert approach_bound(0.0, 2.0, 0.08, 0.05) == 0.0
    assert approach_bound(-0.02, 2.0, 0.08, 0.05) == 0.0  # inside: only moving apart
    values = [approach_bound(gap, 2.0, 0.08, 0.05) for gap in (0.01, 0.03, 0.08, 0.18)]
    assert values == sorted(values)
    # With a reaction time below tau, the damper (gap / tau) is the smaller term near the boundary, the
    # braking speed farther out.
    assert approach_bound(1e-4, 2.0, 0.01, 0.05) == pytest.approx(1e-4 / 0.05)
    far = approach_bound(0.18, 2.0, 0.01, 0.05)
    assert stopping_distance(far, 2.0, 0.01) == pytest.approx(0.18) and far < 0.18 / 0.05


def test_joint_limit_modules_have_labels_and_the_filter_lists_them_in_order() -> None:
    assert [m.LABEL for m in JOINT_LIMITS] == ["position", "velocity", "acceleration", "jerk", "position lead"]
    assert [m.YIELDS for m in JOINT_LIMITS] == [False, False, False, False, True]
    assert sorted(m.LABEL for m in PAIR_CONSTRAINTS) == ["obstacle", "self", "table"]


def test_position_limit_is_braking_aware() -> None:
    q = np.array([6.0, 0.0, 3.0, -6.0, 0.0, 0.0])
    lo, hi = bounds_of(position, state(q), joint_params())
    d_up = LIM.upper - MARGIN - q
    # Joint 0 is 0.263 rad from its upper bound: the speed toward it stops exactly in time.
    assert stopping_distance(hi[0], 8.0, 0.08) == pytest.approx(d_up[0])
    assert hi[0] < LIM.velocity[0]
    d_lo = q[3] - LIM.lower[3] - MARGIN  # joint 3 sits near its lower bound
    assert stopping_distance(-lo[3], 8.0, 0.08) == pytest.approx(d_lo) and -lo[3] < LIM.velocity[3]
    # Far from a limit the braking speed is large (the velocity limit is another constraint's business).
    assert hi[1] == pytest.approx(braking_speed(LIM.upper[1] - MARGIN, 8.0, 0.08))
    # At the margin: no further motion toward the limit, free motion away.
    lo, hi = bounds_of(position, state(LIM.upper - MARGIN), joint_params())
    np.testing.assert_array_equal(hi, 0.0)
    assert np.all(-lo > 1.0)


def test_position_limit_keeps_the_next_cycle_inside() -> None:
    # Without a reaction time a room below 2 a dt^2 is limited by the cycle: q + x dt lands on the margin.
    q = LIM.upper - MARGIN - 1e-5
    _, hi = bounds_of(position, state(q), joint_params(reaction_s=0.0))
    np.testing.assert_allclose(hi, 1e-5 / DT, rtol=1e-9)
    assert np.all(q + hi * DT <= LIM.upper - MARGIN + 1e-15)
    # With one, braking is the tighter term.
    _, hi = bounds_of(position, state(q), joint_params(reaction_s=0.08))
    assert np.all(hi < 1e-5 / DT)
    assert stopping_distance(float(hi[0]), 8.0, 0.08) == pytest.approx(1e-5, rel=1e-6)


def test_velocity_limit_leaves_room_to_ramp_the_acceleration_down() -> None:
    qd = np.full(6, 1.0)
    lo, hi = bounds_of(velocity, state(qd=qd), joint_params())
    w = LIM.jerk * DT * DT
    u = hi - qd  # the step toward +v_max: u + (u + w/2)^2 / (2 w) = v_max - qd exactly
    np.testing.assert_allclose(u + (u + w / 2) ** 2 / (2 * w), LIM.velocity - qd, rtol=1e-12)
    u = qd - lo
    np.testing.assert_allclose(u + (u + w / 2) ** 2 / (2 * w), LIM.velocity + qd, rtol=1e-12)
    assert np.all(hi < LIM.velocity) and np.all(hi > qd)  # accelerating to v_max from 1 rad/s: no room left
    lo, hi = bounds_of(velocity, state(qd=LIM.velocity), joint_params())
    assert np.all(hi < LIM.velocity) and np.all(hi > LIM.velocity - 0.1 * w)  # at the limit: just under it
    above = bounds_of(velocity, state(qd=LIM.velocity + 0.1), joint_params())[1]
    np.testing.assert_allclose(above, LIM.velocity, rtol=1e-12)  # past it: back to it
    assert velocity.ramp_room(-0.1, 1e-3) == -0.1


def test_a_smoother_step_the_velocity_bound_admits_can_still_brake_within_the_limit() -> None:
    """A command the filter passes unchanged may be the smoother's: its cycle ends at the acceleration
    ``(x - qd) / dt + j dt / 2`` (constant jerk ``j`` within the cycle). From every velocity short of the limit
    and the bound's largest step, a brake that then ramps that acceleration to zero at ``j`` peaks within
    ``v_max``; with the bound that took ``(x - qd) / dt`` for the end acceleration it did not (found by a pose
    reach whose pause braked to 3.1419 rad/s against pi)."""
    j, v_max = float(LIM.jerk[0]), float(LIM.velocity[0])
    w = j * DT * DT
    gaps = np.concatenate([np.geomspace(1e-9, 1.0, 300), [2.0, 3.0]])
    worst_new = worst_old = -np.inf
    for gap in gaps:
        for rule in ("new", "old"):
            u = velocity.end_room(gap, w) if rule == "new" else velocity.ramp_room(gap, w)
            end_acceleration = u / DT + j * DT / 2
            peak = (v_max - gap) + u + max(end_acceleration, 0.0) ** 2 / (2 * j)
            if rule == "new":
                worst_new = max(worst_new, peak - v_max)
            else:
                worst_old = max(worst_old, peak - v_max)
    assert worst_new <= 1e-12
    assert worst_old > 1e-6  # the check can fail: it does for the end acceleration taken as (x - qd) / dt


def test_acceleration_limit_bounds() -> None:
    qd = np.linspace(-1, 1, 6)
    lo, hi = bounds_of(acceleration, state(qd=qd), joint_params())
    np.testing.assert_allclose(hi, qd + 8.0 * DT, rtol=0, atol=1e-15)
    np.testing.assert_allclose(lo, qd - 8.0 * DT, rtol=0, atol=1e-15)


def test_jerk_limit_bounds() -> None:
    qd, qdd = np.full(6, 0.5), np.full(6, 2.0)
    lo, hi = bounds_of(jerk, state(qd=qd, qdd=qdd), joint_params())
    centre = 0.5 + 2.0 * DT  # the velocity at today's acceleration
    np.testing.assert_allclose(hi, centre + LIM.jerk * DT * DT, rtol=0, atol=1e-15)
    np.testing.assert_allclose(lo, centre - LIM.jerk * DT * DT, rtol=0, atol=1e-15)


def test_position_lead_judges_the_speed_ahead() -> None:
    t_l, a = 0.08, 8.0
    lead = t_l / DT
    q = LIM.upper - MARGIN - 0.5
    qd = np.full(6, 0.6)  # toward the upper limit: 0.048 rad of the 0.5 rad room go in t_l
    lo, hi = bounds_of(position_lead, state(q, qd), joint_params(t_l))
    ahead = 0.5 - t_l * 0.6
    v = math.sqrt((a * t_l) ** 2 + 2 * a * ahead) - a * t_l
    np.testing.assert_allclose(hi, (min(ahead / DT, v) + lead * 0.6) / (1 + lead), rtol=1e-12)
    # Moving away from the lower limit, the lower side keeps today's room.
    room_lo = q - LIM.lower - MARGIN
    v_lo = np.sqrt((a * t_l) ** 2 + 2 * a * room_lo) - a * t_l
    np.testing.assert_allclose(lo, -(v_lo - lead * 0.6) / (1 + lead), rtol=1e-12)
    # Moving away from the upper limit, likewise the upper side: no room is counted as gained.
    lo, hi = bounds_of(position_lead, state(q, -qd), joint_params(t_l))
    v_up = math.sqrt((a * t_l) ** 2 + 2 * a * 0.5) - a * t_l
    np.testing.assert_allclose(hi, (v_up - lead * 0.6) / (1 + lead), rtol=1e-12)
    ahead_lo = room_lo - t_l * 0.6
    v_lo = np.sqrt((a * t_l) ** 2 + 2 * a * ahead_lo) - a * t_l
    np.testing.assert_allclose(lo, -(v_lo + lead * 0.6) / (1 + lead), rtol=1e-12)


def test_intersect_clamps_a_yielding_limit_into_the_others() -> None:
    lo = np.array([[-1.0, -1.0], [-0.5, -2.0], [-3.0, 0.9]])
    hi = np.array([[1.0, 1.0], [2.0, 0.5], [-0.8, 3.0]])
    yields = np.array([False, False, True])
    lb, ub = np.empty(2), np.empty(2)
    intersect(lo, hi, yields, lb, ub)
    # The hard box is [-0.5, 1.0] for joint 0 and [-1.0, 0.5] for joint 1. The yielding limit's upper bound
    # -0.8 (joint 0) and lower bound 0.9 (joint 1) would empty it: they move to its edge, which they then pin.
    np.testing.assert_array_equal(lo[2], [-3.0, 0.5])
    np.testing.assert_array_equal(hi[2], [-0.5, 3.0])
    np.testing.assert_array_equal(lb, [-0.5, 0.5])
    np.testing.assert_array_equal(ub, [-0.5, 0.5])
    # A yielding bound inside the box tightens it.
    lo, hi = np.array([[-1.0], [-0.2]]), np.array([[1.0], [0.3]])
    intersect(lo, hi, np.array([False, True]), lb[:1], ub[:1])
    assert (lb[0], ub[0]) == (-0.2, 0.3)


@pytest.mark.parametrize("seed", range(4))
def test_joint_bounds_rows_are_the_listed_limits_and_their_intersection(seed: int) -> None:
    """The filter's one compiled call gives row b from JOINT_LIMITS[b]'s own kernel, and lb, ub is the
    intersection computed here by hand (the lead clamped into the other four)."""
    rng = np.random.default_rng(seed)
    p = joint_params()
    s = state(rng.uniform(LIM.lower, LIM.upper), rng.uniform(-1, 1, 6) * LIM.velocity, rng.uniform(-8, 8, 6))
    yields = np.array([m.YIELDS for m in JOINT_LIMITS])
    lo, hi, lb, ub = joint_bounds(*s, *p, yields)
    assert lo.shape == hi.shape == (len(JOINT_LIMITS), 6)
    for b, module in enumerate(JOINT_LIMITS):
        alone_lo, alone_hi = bounds_of(module, s, p)
        if module.YIELDS:
            low, high = np.max(lo[~yields], axis=0), np.min(hi[~yields], axis=0)
            alone_lo, alone_hi = np.minimum(alone_lo, high), np.maximum(alone_hi, low)
        np.testing.assert_array_equal(lo[b], alone_lo, err_msg=module.LABEL)
        np.testing.assert_array_equal(hi[b], alone_hi, err_msg=module.LABEL)
    np.testing.assert_array_equal(lb, np.max(lo, axis=0))
    np.testing.assert_array_equal(ub, np.min(hi, axis=0))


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


def pair_rows(
    module: object,
    robot: RobotModel,
    near: NearSet,
    qd: np.ndarray,
    clearance_m: float,
    params: DamperParams,
    obstacle_velocity: np.ndarray | None = None,
    protect_s: float = 0.0,
    approach_floor: float = 0.0,
) -> Constraint:
    """A pair constraint's kernel on the pairs of its kind in ``near``, as a Constraint (G starts as NaN, so
    that a row the kernel leaves unwritten fails every comparison)."""
    start, stop = near.bounds.get(module.LABEL, (0, 0))
    per = params.rows_per_pair
    m = per * near.size
    G, h = np.full((m, robot.nq), np.nan), np.full(m, np.nan)
    velocity = np.zeros((max(int(near.obstacle.max(initial=-1)) + 1, 1), 3))
    if obstacle_velocity is not None:
        velocity = obstacle_velocity
    pair_kernel(
        start, stop, near.distance, near.normal, near.point_robot, near.point_other, near.frame, near.other_frame,
        near.obstacle, velocity, clearance_m, robot.data.J, robot.frame_support, qd, params.joint_accel,
        params.decel_fraction, params.reaction_s, params.damper_time_s, params.lead_s, params.dt_s, G, h,
        module.OTHER_ON_ARM, module.OTHER_MOVES, protect_s, approach_floor,
    )  # fmt: skip
    return Constraint(G[per * start : per * stop], h[per * start : per * stop])


def expected_damper_bound(distance: float, clearance: float, g: np.ndarray, p: DamperParams) -> float:
    """``min((d - d_s) / tau, v_b(d - d_s))`` at the deceleration ``decel_fraction * sum |g_i| a_i``, by hand."""
    gap = max(distance - clearance, 0.0)
    decel = p.decel_fraction * float(np.abs(g) @ p.joint_accel)
    at = decel * p.reaction_s
    return min(gap / p.damper_time_s, math.sqrt(at * at + 2 * decel * gap) - at)


def test_obstacle_rows_and_moving_obstacles() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q)
    tcp = robot.tcp_position(q)
    still = Sphere(tcp + np.array([0.0, 0.0, 0.12]), 0.025)
    cm = CollisionModel(robot, [still], table=None, self_collision=False)
    pairs, near = _near(cm, q, "obstacle")
    assert pairs
    c = pair_rows(obstacle, robot, near, np.zeros(6), 0.02, PARAMS)
    assert c.G.shape == (len(pairs), 6)
    for row, pair in enumerate(pairs):
        np.testing.assert_allclose(c.G[row], -_fd_gradient(cm, q, pair.index), atol=1e-6)
        assert c.h[row] == pytest.approx(expected_damper_bound(pair.distance, 0.02, c.G[row], PARAMS), rel=1e-12)
    # The same obstacle moving toward the arm at 0.5 m/s lowers each bound by 0.5 n^T v_dir.
    n = np.asarray(pairs[0].normal)
    c2 = pair_rows(obstacle, robot, near, np.zeros(6), 0.02, PARAMS, obstacle_velocity=(-0.5 * n)[None, :])
    assert c2.h[0] == pytest.approx(c.h[0] - 0.5)
    np.testing.assert_array_equal(c2.G, c.G)


def test_lead_row_brakes_an_accelerating_approach() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q)
    cm = CollisionModel(robot, [Sphere(robot.tcp_position(q) + np.array([0.0, 0.0, 0.12]), 0.025)], table=None)
    pairs, near = _near(cm, q, "obstacle")
    lead = DamperParams(DT, LIM.acceleration, 0.5, 0.08, 0.05, 0.08)
    L = 0.08 / DT
    c = pair_rows(obstacle, robot, near, np.zeros(6), 0.02, lead)
    assert c.G.shape == (2 * len(pairs), 6)
    np.testing.assert_allclose(c.G[1::2], (1 + L) * c.G[0::2])
    np.testing.assert_allclose(c.h[1::2], c.h[0::2])  # from rest the lead row only limits how fast it grows
    # Approaching at s0: the lead row judges the speed against the bound at the distance t_l ahead.
    g = c.G[0]
    qd = 0.1 * g / float(g @ g)  # closes the first pair at 0.1 m/s
    moving = pair_rows(obstacle, robot, near, qd, 0.02, lead)
    ahead = pairs[0].distance - 0.08 * 0.1
    expected = expected_damper_bound(ahead, 0.02, g, lead) + L * 0.1
    assert moving.h[1] == pytest.approx(expected, rel=1e-12)


def test_table_rows() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array([-2.3, 0.14, -0.2, -2.19, 0.71, 1.76])  # forearm and wrist low over the table
    cm = CollisionModel(robot, [], self_collision=False)
    pairs, near = _near(cm, q, "table")
    assert pairs
    c = pair_rows(table, robot, near, np.zeros(6), 0.01, PARAMS)
    for row, pair in enumerate(pairs):
        np.testing.assert_allclose(np.asarray(pair.normal), [0, 0, -1], atol=1e-9)
        np.testing.assert_allclose(c.G[row], -_fd_gradient(cm, q, pair.index), atol=1e-6)
        assert c.h[row] == pytest.approx(expected_damper_bound(pair.distance, 0.01, c.G[row], PARAMS), rel=1e-12)


def test_self_collision_rows_use_both_witness_points() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array([0.0, -1.57, 2.6, -1.0, 1.57, 0.0])  # wrist folded back toward the upper arm
    cm = CollisionModel(robot, [], table=None)
    pairs, near = _near(cm, q, "self")
    assert pairs
    c = pair_rows(self_collision, robot, near, np.zeros(6), 0.01, PARAMS)
    for row, pair in enumerate(pairs):
        np.testing.assert_allclose(c.G[row], -_fd_gradient(cm, q, pair.index), atol=1e-6)


def test_pair_kernels_write_only_the_rows_of_their_kind() -> None:
    """Every kind's rows share one G, h: each kernel fills its own pairs' rows and leaves the others."""
    robot = RobotModel.from_name("ur5e")
    q = np.array([-2.3, 0.14, -0.2, -2.19, 0.71, 1.76])
    cm = CollisionModel(robot, [Sphere(robot.tcp_position(q) + np.array([0.0, 0.1, 0.05]), 0.03)])
    _, near = cm.near_set(q, 0.25, jacobians=True)
    assert len(near.bounds) >= 2
    lead = DamperParams(DT, LIM.acceleration, 0.5, 0.08, 0.05, 0.08)
    G, h = np.full((2 * near.size, 6), np.nan), np.full(2 * near.size, np.nan)
    for module in PAIR_CONSTRAINTS:
        before = np.isnan(h).copy()
        start, stop = near.bounds.get(module.LABEL, (0, 0))
        pair_kernel(
            start, stop, near.distance, near.normal, near.point_robot, near.point_other, near.frame,
            near.other_frame, near.obstacle, cm.obstacle_velocities, 0.02, robot.data.J, robot.frame_support,
            np.zeros(6), *lead[1:], lead.dt_s, G, h, module.OTHER_ON_ARM, module.OTHER_MOVES, 0.0, 0.0,
        )  # fmt: skip
        written = before & ~np.isnan(h)
        np.testing.assert_array_equal(np.flatnonzero(written), np.arange(2 * start, 2 * stop))
    assert not np.any(np.isnan(G)) and not np.any(np.isnan(h))


def test_degenerate_normal_gives_an_infeasible_row() -> None:
    info = PairInfo("obstacle", "wrist_3_link", "wrist_3", "obstacle_0", obstacle=0)
    p = np.array([0.1, 0.2, 0.3])
    bad = NearPair(0, float("nan"), p, p, np.array([np.nan, np.nan, np.nan]), info)
    up = np.array([0.0, 0.0, 0.1])
    good = NearPair(1, 0.1, p, p + up, 20 * up, info)  # a normal of length 2: rescaled to unit
    no_normal = NearPair(2, 0.1, p, p + up, np.zeros(3), info)  # Coal's normal zero: the witness direction
    inside = NearPair(3, -0.01, p, p + up, np.zeros(3), info)  # overlapping: the witness direction flipped
    compute_jacobians(ROBOT, np.array(START_Q))
    pairs = [bad, good, no_normal, inside]
    c = pair_rows(obstacle, ROBOT, NearSet.from_pairs(pairs, FRAME_IDS), np.zeros(6), 0.02, PARAMS)
    assert c.G.shape == (4, 6)
    np.testing.assert_array_equal(c.G[0], 0.0)  # the degenerate pair: 0 x <= -1, infeasible on purpose
    assert c.h[0] == -1.0
    expected = -distance_gradient(ROBOT, FRAME_IDS["wrist_3_link"], p, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(c.G[1], -expected, atol=1e-12)  # n^T J_p with the unit normal (0, 0, 1)
    np.testing.assert_allclose(c.G[2], c.G[1], atol=1e-12)
    np.testing.assert_allclose(c.G[3], -c.G[1], atol=1e-12)
    only_bad = pair_rows(obstacle, ROBOT, NearSet.from_pairs([bad], FRAME_IDS), np.zeros(6), 0.02, PARAMS)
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
def test_filter_rows_are_the_closing_rates_and_damper_bounds(seed: int) -> None:
    """The filter's stacked distance rows, every kind and the relaxed rows included, against independent
    values: each damper row is minus the finite-difference gradient of its pair's Coal distance, its bound
    the damper formula by hand (with the obstacle's velocity for moving obstacles, the clearance plus the
    buffer), and each lead row follows from its damper row."""
    from ippo_ctrl.safety import CLEARANCE_BUFFER_M, SafetyConfig, SafetyFilter

    rng = np.random.default_rng(seed)
    robot = RobotModel.from_name("ur5e")
    q = np.array([0.0, -1.57, 2.6, -1.0, 1.57, 0.0]) if seed % 2 else np.array([-2.3, 0.14, -0.2, -2.19, 0.71, 1.76])
    q = q + rng.uniform(-0.05, 0.05, 6)
    tcp = robot.tcp_position(q)
    obstacles = [Sphere(tcp + rng.uniform(-0.2, 0.2, 3), 0.03, rng.uniform(-0.5, 0.5, 3)) for _ in range(3)]
    cm = CollisionModel(robot, obstacles)
    f = SafetyFilter(robot, cm, robot.limits, SafetyConfig())
    s = state(q, rng.uniform(-0.3, 0.3, 6))
    clearance = {"obstacle": 0.02, "table": 0.01, "self": 0.01}
    for relaxed in (False, True):
        st = f.stack(s, relaxed=relaxed)
        near = st.near
        assert near.size > 0 and st.G.shape == (2 * near.size, 6)
        p = f._params[relaxed]
        full = cm.all_distances(q)
        lead = p.lead_s / p.dt_s
        for i in range(near.size):
            info = cm.pairs[int(near.index[i])]
            g, h = st.G[2 * i], st.h[2 * i]
            np.testing.assert_allclose(g, -_fd_gradient(cm, q, int(near.index[i])), atol=1e-6)
            assert st.labels[2 * i] == st.labels[2 * i + 1] == info.kind
            n = full.normal[int(near.index[i])]
            shift = float(n @ obstacles[info.obstacle].velocity) if info.kind == "obstacle" else 0.0
            # an approaching obstacle's protective separation: what it covers while the arm stops
            d_s = clearance[info.kind] + CLEARANCE_BUFFER_M + f.protection_time(s.qd) * max(-shift, 0.0)
            d = float(near.distance[i])
            # atol: a pair the joints barely move (|g| ~ 1e-15) gets a bound of ~1e-9 m/s from the rounding of g
            assert h == pytest.approx(expected_damper_bound(d, d_s, g, p) + shift, rel=1e-9, abs=1e-8)
            np.testing.assert_allclose(st.G[2 * i + 1], (1 + lead) * g, rtol=1e-12)
            g_qd = float(g @ s.qd)
            ahead = d - p.lead_s * max(g_qd - shift, 0.0)
            expected = expected_damper_bound(ahead, d_s, g, p) + shift + lead * g_qd
            assert st.h[2 * i + 1] == pytest.approx(expected, rel=1e-9, abs=1e-8)


@pytest.mark.parametrize("scale", [1.0, 0.5, 0.1])
def test_joint_bounds_stay_feasible_while_accelerating_into_the_velocity_limit(scale: float) -> None:
    """Full throttle, then full brake, then full throttle the other way, every cycle at the edge of the box:
    the velocity row must be invariant under the acceleration and jerk rows (lb <= ub at every cycle, and
    |x| <= v_max), whatever the limits' scale."""
    p = joint_params(reaction_s=0.0, scale=scale, margin=-1e3)  # position rows out of the way
    yields = np.array([m.YIELDS for m in JOINT_LIMITS])
    v, w = p.v_max, p.j_max * DT * DT
    q, qd, qdd = np.zeros(6), np.zeros(6), np.zeros(6)
    worst = -np.inf
    for k in range(6000):
        _, hi, lb, ub = joint_bounds(q, qd, qdd, *p, yields)
        if k % 500 == 0:  # the velocity row: room to ramp down, u + (u + w/2)^2 / (2 w) = v_max - qd
            u = hi[1] - qd
            ahead = v - qd > 0
            room = u + (u + w / 2) ** 2 / (2 * w)
            np.testing.assert_allclose(room[ahead], (v - qd)[ahead], rtol=1e-9, atol=1e-12)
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
    bounds allow, every cycle): a joint that meets its limit still accelerating needs the braking bound to fall
    no faster than the jerk limit lets the velocity follow (else lb > ub and the filter stops the arm). The
    position lead keeps the bounds consistent, binds on the way, and the joint comes to rest inside the
    margin."""
    p = joint_params(reaction_s)
    yields = np.array([m.YIELDS for m in JOINT_LIMITS])
    q, qd, qdd = LIM.upper - 1.0, np.zeros(6), np.zeros(6)
    worst, lead_bound = -np.inf, 0
    for _ in range(3000):
        _, hi, lb, ub = joint_bounds(q, qd, qdd, *p, yields)
        worst = max(worst, float(np.max(lb - ub)))
        lead_bound += int(np.any(hi[4] < np.min(hi[:4], axis=0)))  # the lead is the tightest upper bound
        x = np.minimum(np.maximum(ub, lb), ub) if np.all(lb <= ub) else ub
        qdd = (x - qd) / DT
        q, qd = q + x * DT, x
        assert np.all(q <= p.upper_m + 1e-12)
    assert worst <= 0.0, f"position bound inconsistent with the jerk row by {worst:.3g} rad/s"
    assert lead_bound > 0  # the lead bound did the braking
    np.testing.assert_allclose(qd, 0.0, atol=1e-6)  # at rest against the limit
