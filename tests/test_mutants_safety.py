"""Safety-layer behaviour that mutation testing found untested (``benchmarks/mutation.py``, issue 25).

Each test pins a limit, a clearance, a sign, a comparison or an integration step exactly at its edge, against
values worked out by hand (or an independent computation named in the test), so that the mutant that moved it
fails here.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import qpsolvers

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import Constraint, JointLimitParams, MotionState, SafetyConfig, SafetyFilter, box
from ippo_ctrl.safety._kernels import advance, within_limits
from ippo_ctrl.safety.constraints import position_lead
from ippo_ctrl.safety.constraints.pairs import closing_rates, unit_normal
from ippo_ctrl.safety.filter import intersect
from ippo_ctrl.safety.stack import binding
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Sphere
from tests.jacobian_oracle import compute_jacobians, distance_gradient

ROBOT = RobotModel.from_name("ur5e")

# -- the shared blocks (safety/constraint.py) ----------------------------------------------------------------


def test_an_empty_constraint_has_no_rows_in_g_or_h() -> None:
    empty = Constraint.empty(3)
    assert empty.G.shape == (0, 3) and empty.h.shape == (0,)
    assert empty.inactive and empty.violation(np.zeros(3)) == -np.inf


def test_box_rows_are_shared_and_cannot_be_written() -> None:
    """The unit rows of every box are one cached array: writing to one box's ``G`` would change every box."""
    first, second = box(np.zeros(2), np.ones(2)), box(-np.ones(2), np.zeros(2))
    assert first.G is second.G
    with pytest.raises(ValueError, match="read-only"):
        first.G[0, 0] = 5.0


# -- the controller's compiled helpers (safety/_kernels.py) ---------------------------------------------------

LOWER, UPPER = np.array([-1.0, -2.0, -3.0]), np.array([1.0, 2.0, 3.0])
V_MAX, A_MAX = np.array([1.5, 2.5, 3.5]), np.array([10.0, 20.0, 30.0])
DQDD_MAX = np.array([0.5, 0.25, 0.75])  # exact in binary, and so are A_MAX - DQDD_MAX
ZERO = np.zeros(3)


def inside(q: np.ndarray, qd: np.ndarray = ZERO, qdd: np.ndarray = ZERO, prev_qdd: np.ndarray | None = None) -> bool:
    """The guard on one command; the previous acceleration defaults to ``qdd`` (no jerk)."""
    prev = qdd if prev_qdd is None else prev_qdd
    return bool(within_limits(q, qd, qdd, prev, LOWER, UPPER, V_MAX, A_MAX, DQDD_MAX))


def test_the_final_guard_admits_every_limit_exactly() -> None:
    assert inside(LOWER) and inside(UPPER)
    assert inside(ZERO, qd=V_MAX) and inside(ZERO, qd=-V_MAX)
    assert inside(ZERO, qdd=A_MAX) and inside(ZERO, qdd=-A_MAX)
    assert inside(ZERO, qdd=A_MAX, prev_qdd=A_MAX - DQDD_MAX) and inside(ZERO, qdd=-A_MAX, prev_qdd=DQDD_MAX - A_MAX)


@pytest.mark.parametrize("joint", [0, 2])
def test_the_final_guard_refuses_a_hair_past_any_limit_on_any_joint(joint: int) -> None:
    def past(limit: np.ndarray, sign: float) -> np.ndarray:
        """Zero but for ``joint``: the next float beyond ``sign * limit``."""
        out = np.zeros(3)
        out[joint] = np.nextafter(sign * limit[joint], sign * np.inf)
        return out

    q_low, q_high = LOWER.copy(), UPPER.copy()
    q_low[joint], q_high[joint] = np.nextafter(LOWER[joint], -np.inf), np.nextafter(UPPER[joint], np.inf)
    assert not inside(q_low) and not inside(q_high)
    assert not inside(ZERO, qd=past(V_MAX, 1.0)) and not inside(ZERO, qd=past(V_MAX, -1.0))
    assert not inside(ZERO, qdd=past(A_MAX, 1.0)) and not inside(ZERO, qdd=past(A_MAX, -1.0))
    assert not inside(ZERO, qdd=past(DQDD_MAX, 1.0), prev_qdd=ZERO)
    assert not inside(ZERO, qdd=ZERO, prev_qdd=past(DQDD_MAX, 1.0))


def test_the_final_guard_refuses_nan_anywhere() -> None:
    for name in ("q", "qd", "qdd", "prev_qdd"):
        values = {"q": ZERO.copy(), "qd": ZERO.copy(), "qdd": ZERO.copy(), "prev_qdd": ZERO.copy()}
        values[name][1] = np.nan
        assert not inside(**values), name


def test_one_cycle_advances_position_and_acceleration_by_hand() -> None:
    q, qd, x, dt = np.array([0.5, -1.0]), np.array([0.2, -0.4]), np.array([0.3, -0.1]), 0.002
    q_next, qdd = advance(q, qd, x, dt)
    np.testing.assert_allclose(q_next, [0.5 + 0.3 * 0.002, -1.0 - 0.1 * 0.002], rtol=0, atol=1e-15)
    np.testing.assert_allclose(qdd, [(0.3 - 0.2) / 0.002, (-0.1 + 0.4) / 0.002], rtol=1e-12)


# -- a pair's unit normal (safety/constraints/pairs.py) -------------------------------------------------------

SENTINEL = 123.0


def normal_of(normal: list[float], robot: list[float], other: list[float], distance: float) -> tuple[bool, np.ndarray]:
    """``unit_normal`` on its own, each vector the first row of a (2, 3) array whose second row is junk, and
    ``n`` with a fourth slot: a kernel that reads or writes past the three components changes the answer."""
    rows = [np.array([v, [7.0, 8.0, 9.0]]) for v in (normal, robot, other)]
    n = np.array([0.0, 0.0, 0.0, SENTINEL])
    usable = unit_normal(rows[0][0], rows[1][0], rows[2][0], distance, n[:3])
    assert n[3] == SENTINEL, "wrote past the normal's three components"
    return bool(usable), n[:3]


def test_a_unit_normal_is_coals_scaled_else_the_witness_direction() -> None:
    usable, n = normal_of([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [5.0, 0.0, 0.0], 0.1)  # Coal's, rescaled
    assert usable and n.tolist() == [0.0, 0.0, 1.0]
    usable, n = normal_of([0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [1.0, 2.0, 3.5], 0.1)  # zero: the witness direction
    assert usable and n.tolist() == [0.0, 0.0, 1.0]
    usable, n = normal_of([0.0, 0.6, 0.8], [1.0, 2.0, 3.0], [4.0, 2.0, 7.0], 0.1)  # unit: Coal's, exactly
    assert usable and n.tolist() == [0.0, 0.6, 0.8]
    usable, n = normal_of([np.nan, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 3.0, 4.0], 5.0)  # non-finite: the witness
    assert usable and np.allclose(n, [0.0, 0.6, 0.8], rtol=0, atol=1e-15)


def test_a_normal_of_half_a_unit_or_less_is_degenerate() -> None:
    """The threshold between Coal's unit normals and its zero ones: a normal of length 0.5 or less is not
    used; the witness direction (along y here) is."""
    for length in (0.5, 0.25):
        usable, n = normal_of([length, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 2.0, 0.0], 0.1)
        assert usable and n.tolist() == [0.0, 1.0, 0.0], length
    usable, n = normal_of([np.nextafter(0.5, 1.0), 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 2.0, 0.0], 0.1)
    assert usable and n.tolist() == [1.0, 0.0, 0.0]


def test_the_witness_direction_points_into_the_other_shape_unless_they_overlap() -> None:
    """From the robot's point to the other's when apart or touching (distance 0), the reverse when the
    shapes overlap (distance < 0: the points have crossed)."""
    for distance, sign in ((0.02, 1.0), (0.0, 1.0), (-0.0, 1.0), (-0.01, -1.0)):
        usable, n = normal_of([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.25], distance)
        assert usable and n.tolist() == [0.0, 0.0, sign], distance


def test_no_usable_direction_without_a_normal_distinct_points_and_a_finite_distance() -> None:
    """Coincident witness points (or closer than 1e-9 m) or a non-finite distance: no direction to trust."""
    for robot, other, distance in (
        ([1.0, 1.0, 1.0], [1.0, 1.0, 1.0], 0.1),  # coincident, finite distance
        ([0.0, 0.0, 0.0], [1e-9, 0.0, 0.0], 0.1),  # exactly 1e-9 m apart: still too close
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.25], float("nan")),  # distinct points, the distance unknown
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.25], float("inf")),
    ):
        assert not normal_of([0.0, 0.0, 0.0], robot, other, distance)[0], (robot, other, distance)
    assert normal_of([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2e-9, 0.0, 0.0], 0.1)[0]  # just over 1e-9 m: usable


def test_closing_rates_are_each_pairs_gradient_and_both_points_for_self_pairs() -> None:
    """The policy side's rows (``closing_rates``: the clearance layer, the observation's gradients) against
    Pinocchio's frame Jacobians (``tests/jacobian_oracle.py``): ``n^T J_a`` for obstacle and table pairs,
    ``n^T (J_a - J_b)`` for the self pairs (the first of them included). A pair with no usable normal in the
    middle gets a zero row and leaves the pairs after it theirs."""
    q = np.array([0.0, -1.57, 2.6, -1.0, 1.57, 0.0])  # the wrist folded back toward the upper arm
    cm = CollisionModel(ROBOT, [Sphere(ROBOT.tcp_position(q) + np.array([0.0, 0.1, 0.05]), 0.03)])
    _, near = cm.near_set(q, 0.25, jacobians=True)
    start, stop = near.bounds["self"]
    assert near.bounds["obstacle"][1] > 0 and stop - start >= 2
    jac = ROBOT.data.J.copy()
    normal, robot_point, other_point = near.normal.copy(), near.point_robot.copy(), near.point_other.copy()
    bad = 1  # an obstacle pair whose normal and witness points say nothing
    normal[bad], other_point[bad] = np.nan, robot_point[bad]
    G = np.full((near.size, ROBOT.nq), np.nan)
    usable = closing_rates(
        near.distance, normal, robot_point, other_point, near.frame, near.other_frame, start, stop, jac,
        ROBOT.frame_support, G,
    )  # fmt: skip
    compute_jacobians(ROBOT, q)
    assert usable.tolist() == [i != bad for i in range(near.size)]
    for i in range(near.size):
        if i == bad:
            np.testing.assert_array_equal(G[i], 0.0)
            continue
        n = near.normal[i] / np.linalg.norm(near.normal[i])
        expected = distance_gradient(ROBOT, int(near.frame[i]), near.point_robot[i], n)
        if start <= i < stop:
            expected = expected - distance_gradient(ROBOT, int(near.other_frame[i]), near.point_other[i], n)
        np.testing.assert_allclose(G[i], expected, rtol=0, atol=1e-10, err_msg=f"pair {i}")


# -- the filter's configuration (safety/filter.py) ------------------------------------------------------------


def test_safety_config_defaults_are_the_documented_values() -> None:
    """The defaults its docstring names: 500 Hz, 25 cm influence, 2 cm from obstacles, 1 cm from the table and
    between links, half the braking deceleration, a 50 ms damper, 0.02 rad from each joint limit."""
    c = SafetyConfig()
    assert (c.dt_s, c.influence_m) == (0.002, 0.25)
    assert (c.obstacle_clearance_m, c.table_clearance_m, c.self_clearance_m) == (0.02, 0.01, 0.01)
    assert (c.decel_fraction, c.damper_time_s, c.emergency_decel_fraction) == (0.5, 0.05, 0.5)
    assert c.position_margin_rad == 0.02 and c.solver == "daqp"
    assert (c.protective_reaction_s, c.approach_speed_m_s) == (0.02, 0.0)


def test_safety_config_is_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        SafetyConfig().obstacle_clearance_m = 0.0  # type: ignore[misc]


def test_the_default_solver_needs_no_qpsolvers_backend_and_a_missing_one_is_named(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(qpsolvers, "available_solvers", [])
    assert SafetyConfig().solver == "daqp"  # daqp is called directly, whatever qpsolvers finds
    with pytest.raises(ConfigurationError, match=r"qpsolvers finds: none\)"):
        SafetyConfig(solver="osqp")
    monkeypatch.setattr(qpsolvers, "available_solvers", ["daqp", "proxqp"])
    with pytest.raises(ConfigurationError, match=r"qpsolvers finds: daqp, proxqp\)"):
        SafetyConfig(solver="osqp")


@pytest.mark.parametrize("name", ["dt_s", "influence_m", "decel_fraction", "damper_time_s", "emergency_decel_fraction"])
def test_safety_config_positive_numbers_refuse_zero(name: str) -> None:
    with pytest.raises(ConfigurationError, match=f"SafetyConfig.{name} must be a positive finite number"):
        SafetyConfig(**{name: 0.0})


@pytest.mark.parametrize(
    "name", ["obstacle_clearance_m", "table_clearance_m", "self_clearance_m", "position_margin_rad"]
)
def test_safety_config_clearances_and_margin_may_be_zero_but_not_below(name: str) -> None:
    assert getattr(SafetyConfig(**{name: 0.0}), name) == 0.0
    with pytest.raises(ConfigurationError, match=f"SafetyConfig.{name} must be a finite number >= 0"):
        SafetyConfig(**{name: -1e-9})


def test_the_influence_distance_must_exceed_every_clearance() -> None:
    for name in ("obstacle_clearance_m", "table_clearance_m", "self_clearance_m"):
        with pytest.raises(ConfigurationError, match="must exceed every clearance"):
            SafetyConfig(influence_m=0.1, **{name: 0.1})  # equal is not enough
        assert SafetyConfig(influence_m=0.1, **{name: 0.0999}).influence_m == 0.1


# -- the position lead bound toward the lower limit (safety/constraints/position_lead.py) ---------------------


def test_position_lead_toward_the_lower_limit_by_hand() -> None:
    """The mirror of the upper side (``tests/test_safety_constraints.py`` checks that one): a joint 0.5 rad above
    its lower margin moving down at 0.6 rad/s is judged at the room it will have after the lead time,
    ``A_lo = 0.5 - t_l 0.6``; within a radian of the limit, so a floor on the room shows."""
    lim = ROBOT.limits
    dt, t_l, margin = 0.002, 0.08, 0.02
    params = JointLimitParams(lim.lower + margin, lim.upper - margin, lim.velocity, lim.acceleration, lim.jerk, dt, t_l)
    lead = t_l / dt
    for room, speed in ((0.5, -0.6), (0.3, 0.0), (0.05, -0.2)):
        q = lim.lower + margin + room
        qd = np.full(6, speed)
        lo, hi = np.full(6, np.nan), np.full(6, np.nan)
        position_lead.bounds(MotionState(q, qd, np.zeros(6)), params, lo, hi)
        ahead = room - t_l * max(-speed, 0.0)
        a = lim.acceleration
        braking = np.sqrt((a * t_l) ** 2 + 2 * a * ahead) - a * t_l
        bound = np.minimum(ahead / dt, braking)
        np.testing.assert_allclose(lo, -(bound - lead * speed) / (1 + lead), rtol=1e-12, err_msg=f"room {room}")


# -- the filter: the joint box, what binds, the stack without pairs (safety/filter.py) -------------------------


def test_intersect_takes_every_non_yielding_limit_wherever_a_yielding_one_sits() -> None:
    """Limits 0 and 2 hold, limit 1 yields: the box is limits 0 and 2 together, and limit 1 is clamped into it."""
    lo = np.array([[-1.0, -2.0], [0.5, -9.0], [-3.0, -0.5]])
    hi = np.array([[1.0, 2.0], [0.8, 9.0], [0.25, 3.0]])
    lb, ub = np.empty(2), np.empty(2)
    intersect(lo, hi, np.array([False, True, False]), lb, ub)
    np.testing.assert_array_equal(lb, [0.25, -0.5])  # joint 0: the yielding [0.5, 0.8] clamped to [0.25, 0.25]
    np.testing.assert_array_equal(ub, [0.25, 2.0])
    np.testing.assert_array_equal(hi[1], [0.8, 9.0])
    np.testing.assert_array_equal(lo[1], [0.25, -9.0])


def test_intersect_of_yielding_limits_alone_is_their_own_box() -> None:
    lo, hi = np.array([[-1.0, 0.5], [-2.0, 0.0]]), np.array([[1.0, 2.0], [0.5, 3.0]])
    lb, ub = np.empty(2), np.empty(2)
    intersect(lo, hi, np.array([True, True]), lb, ub)
    np.testing.assert_array_equal(lb, [-1.0, 0.5])
    np.testing.assert_array_equal(ub, [0.5, 2.0])


def test_binding_by_hand() -> None:
    """Two bound groups over two joints and two row groups (row 0 | rows 1 and 2): the largest violation, and
    which group binds: a violation above ``-tol`` binds, one of exactly ``-tol`` does not; NaN binds everything
    it touches (and is an infinite violation)."""
    lo = np.array([[-1.0, -1.0], [-0.5, -4.0]])
    hi = np.array([[1.0, 1.0], [0.5, 4.0]])
    G = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    h = np.array([1.0, 0.75, 2.0])
    groups = np.array([0, 1, 1])

    def at(x: list[float], tol: float) -> tuple[float, list[bool]]:
        worst, flags = binding(np.array(x), lo, hi, G, h, groups, tol)
        return float(worst), flags.tolist()

    # x = (0.25, 0.75): row 1 on its bound (0); bound 0 joint 1 and bound 1 joint 0 are 0.25 inside; the rest more.
    assert at([0.25, 0.75], 1e-9) == (0.0, [False, False, False, True])
    assert at([0.25, 0.75], 0.25) == (0.0, [False, False, False, True])  # exactly -tol: not binding
    assert at([0.25, 0.75], 0.2500001) == (0.0, [True, True, False, True])
    # x = (0.5, 0): on bound 1's upper side (joint 0); row 0 (0.5 inside), row 1 (0.75), row 2 (1.5) not.
    assert at([0.5, 0.0], 1e-9) == (0.0, [False, True, False, False])
    assert at([0.5, 0.0], 0.5) == (0.0, [False, True, False, False])  # bound 0 and row 0: exactly 0.5 inside
    assert at([0.5, 0.0], 0.5000001) == (0.0, [True, True, True, False])
    # Over a row of group 1 by 0.25 (row 1) while everything else holds: group 1 binds, and the worst is 0.25.
    assert at([0.0, 1.0], 1e-9) == (0.25, [True, False, False, True])  # bound 0 joint 1 on its hi
    # NaN: every bound group and every row (0 * NaN is NaN) binds, the violation is infinite.
    assert at([np.nan, 0.0], 1e-9) == (np.inf, [True, True, True, True])
    # Without rows: one flag per bound group.
    worst, flags = binding(np.array([0.0, 0.0]), lo, hi, np.empty((0, 2)), np.empty(0), np.empty(0, np.int64), 0.5)
    assert float(worst) == -0.5 and flags.tolist() == [False, False]


Q0 = np.array(START_Q)


def bare_filter(obstacles: list[Sphere] | None = None, **config: float) -> SafetyFilter:
    """A filter on the UR5e with only ``obstacles`` (no table, no self pairs)."""
    collision = CollisionModel(ROBOT, obstacles or [], table=None, self_collision=False)
    return SafetyFilter(ROBOT, collision, ROBOT.limits, SafetyConfig(**config))


def sphere_at_gap(gap_m: float, radius: float = 0.025, velocity: np.ndarray | None = None) -> Sphere:
    """A sphere on the tool axis at START_Q whose surface distance to the arm is ``gap_m`` [m]."""
    pose = ROBOT.tcp_pose(Q0)
    axis, tcp = pose[:3, 2], pose[:3, 3]

    def distance(s: float) -> float:
        return CollisionModel(ROBOT, [Sphere(tcp + s * axis, radius)], table=None, self_collision=False).min_distance(
            Q0
        )

    s = gap_m + 0.1 - distance(0.1)  # the distance falls one for one along the axis
    sphere = Sphere(tcp + s * axis, radius) if velocity is None else Sphere(tcp + s * axis, radius, velocity)
    assert distance(s) == pytest.approx(gap_m, abs=1e-9)
    return sphere


def test_a_stack_without_pairs_has_no_rows_and_reports_what_binds() -> None:
    """No pair inside the influence distance: no rows at all (G (0, nq), h, the row groups and the lead mask
    empty); a small request passes, and a request on the position lead's bound is limited by it alone."""
    f = bare_filter()
    rest = MotionState(Q0, np.zeros(6), np.zeros(6))
    st = f.stack(rest)
    assert st.G.shape == (0, 6) and st.h.shape == (0,) and st.row_group.shape == (0,) and st.lead.shape == (0,)
    assert st.labels == () and st.spans == () and st.nearest == np.inf
    assert f.filter(rest, np.full(6, 1e-4)).status == "ok"
    # Joint 0 at 2.5 rad/s toward its upper limit 0.79 rad away: the position lead's bound (about 2.5 rad/s: the
    # braking speed for the 0.59 rad left after the lead time) is inside every other limit's box.
    q = Q0.copy()
    q[0] = ROBOT.limits.upper[0] - 0.02 - 0.79
    moving = MotionState(q, np.array([2.5, 0, 0, 0, 0, 0]), np.zeros(6))
    st = f.stack(moving)
    lead_hi = st.hi[st.bound_labels.index("position lead"), 0]
    others = [b for b, label in enumerate(st.bound_labels) if label != "position lead"]
    assert lead_hi == st.ub[0] and all(st.lo[b, 0] + 1e-6 < lead_hi < st.hi[b, 0] - 1e-6 for b in others)
    assert st.active(np.array([lead_hi, 0, 0, 0, 0, 0])) == ("position lead",)


def test_the_filter_keeps_the_position_margin_from_both_limits() -> None:
    """At ``limit -+ position_margin_rad`` the position bound allows no motion toward the limit."""
    margin = 0.05
    f = bare_filter(position_margin_rad=margin)
    lim = ROBOT.limits
    q = Q0.copy()
    q[0], q[3] = lim.upper[0] - margin, lim.lower[3] + margin
    st = f.stack(MotionState(q, np.zeros(6), np.zeros(6)))
    position = st.bound_labels.index("position")
    assert st.hi[position, 0] == 0.0 and st.lo[position, 3] == 0.0
    assert st.hi[position, 3] > 0.0 and st.lo[position, 0] < 0.0


def test_the_stack_uses_the_nominal_deceleration_unless_relaxed() -> None:
    f = bare_filter([sphere_at_gap(0.08)], decel_fraction=0.5, emergency_decel_fraction=0.25)
    moving = MotionState(Q0, np.full(6, 0.01), np.zeros(6))
    nominal, relaxed = f.stack(moving), f.stack(moving, relaxed=True)
    assert nominal.h.shape[0] > 0
    np.testing.assert_array_equal(nominal.h, f.stack(moving, relaxed=False).h)
    assert np.all(relaxed.h <= nominal.h) and np.any(relaxed.h < nominal.h)  # less deceleration: tighter rows


def test_an_intrusion_is_found_after_the_obstacles_are_rebuilt() -> None:
    """The per-pair clearances follow the obstacles when their count changes."""
    f = bare_filter([sphere_at_gap(0.2)])
    rest = MotionState(Q0, np.zeros(6), np.zeros(6))
    assert f.filter(rest, np.zeros(6)).intrusion == ""
    f.collision.set_obstacles([sphere_at_gap(0.2), sphere_at_gap(0.2), sphere_at_gap(0.01)])
    result = f.filter(rest, np.zeros(6))
    assert "obstacle_2" in result.intrusion and "inside the clearance" in result.intrusion


def test_protection_time_by_hand() -> None:
    """``T_r + max_i |qd_i| / a_i + max_i a_i / j_i``: 0.02 s + 2 rad/s / 8 rad/s^2 + 8 / 100 s."""
    f = bare_filter(protective_reaction_s=0.02)
    assert f.protection_time(np.array([0.5, -2.0, 0, 0, 0, 0])) == pytest.approx(0.02 + 0.25 + 0.08, abs=1e-15)
    assert f.protection_time(np.zeros(6)) == pytest.approx(0.1, abs=1e-15)


def test_moving_or_assumed_approach_widens_the_influence_distance() -> None:
    """An obstacle 27 cm away, 2 cm beyond the 25 cm influence distance: in reach only when it moves, or when
    every obstacle is assumed to approach (``approach_speed_m_s``), by the distance covered in the protection
    time (0.1 s at rest: 5 cm at 0.5 m/s)."""
    rest = MotionState(Q0, np.zeros(6), np.zeros(6))
    still = sphere_at_gap(0.27)
    assert bare_filter([still]).near_pairs(rest)[1].size == 0
    assert bare_filter([still], approach_speed_m_s=0.5).near_pairs(rest)[1].size > 0
    assert bare_filter([still], approach_speed_m_s=0.1).near_pairs(rest)[1].size == 0  # 1 cm is not enough
    moving = sphere_at_gap(0.27, velocity=np.array([0.5, 0.0, 0.0]))
    assert bare_filter([moving]).near_pairs(rest)[1].size > 0


def test_build_qp_keeps_the_feasible_set_of_its_constraints() -> None:
    """Whatever the mix (an inactive constraint first, boxes from ``box``, single-joint rows of either sign and
    scale, rows over several joints), a velocity is feasible for ``build_qp``'s bounds and rows exactly when it
    keeps every constraint given, and the labels follow the rows that stay."""
    from ippo_ctrl.safety.constraint import Constraint
    from ippo_ctrl.safety.constraint import box as box_rows
    from ippo_ctrl.safety.qp import build_qp

    rng = np.random.default_rng(11)
    n = 4
    for _ in range(30):
        lo = rng.uniform(-1.0, 0.0, n)
        cons = [
            ("none", Constraint.empty(n)),
            ("box", box_rows(lo, lo + rng.uniform(0.2, 1.5, n))),
            ("single", Constraint(np.diag(rng.choice([-2.0, -0.5, 0.5, 3.0], n)), rng.uniform(0.1, 1.0, n))),
            ("mixed", Constraint(np.vstack([np.eye(n)[:1] * -1.5, rng.normal(size=(2, n))]), rng.uniform(0, 1, 3))),
        ]
        qp = build_qp(cons, rng.normal(size=n))
        assert qp.labels == ("mixed", "mixed")
        for x in rng.uniform(-2.0, 2.0, (400, n)):
            given = all(np.all(c.G @ x <= c.h) for _, c in cons if not c.inactive)
            built = np.all(qp.lb <= x) and np.all(x <= qp.ub) and np.all(qp.G @ x <= qp.h)
            assert given == built, x
