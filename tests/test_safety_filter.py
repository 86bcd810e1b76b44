"""The SafetyFilter: the QP built without a solver, the solvers compared, and every failure typed."""

from __future__ import annotations

import numpy as np
import pytest

from ippo_ctrl.exceptions import ConfigurationError, IppoCtrlError
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import (
    CLEARANCE_BUFFER_M,
    QP,
    SOLVERS,
    Constraint,
    MotionState,
    SafetyConfig,
    SafetyFilter,
    TaskTerm,
    build_qp,
    solve_qp,
    with_slack,
)
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Sphere


def _state(q: object = START_Q) -> MotionState:
    return MotionState(np.array(q, dtype=float), np.zeros(6), np.zeros(6))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"dt_s": 0.0}, "SafetyConfig.dt_s must be a positive finite number. Got: 0.0"),
        ({"obstacle_clearance_m": -0.01}, "SafetyConfig.obstacle_clearance_m must be a finite number >= 0"),
        ({"influence_m": 0.01}, "SafetyConfig.influence_m must exceed every clearance (0.02 m). Got: 0.01"),
        ({"solver": "cvxopt"}, "SafetyConfig.solver must be one of daqp, osqp, proxqp. Got: 'cvxopt'"),
    ],
)
def test_config_validation(changes: dict, message: str) -> None:
    with pytest.raises(ConfigurationError) as err:
        SafetyConfig(**changes)
    assert message in str(err.value)
    assert isinstance(err.value, IppoCtrlError)


def test_build_qp_turns_single_joint_rows_into_bounds() -> None:
    box = Constraint(np.vstack([np.eye(2), -2 * np.eye(2)]), np.array([1.0, 2.0, 4.0, 2.0]))
    row = Constraint(np.array([[1.0, 1.0]]), np.array([0.5]))
    qp = build_qp([("box", box), ("row", row), ("none", Constraint.empty(2))], np.array([3.0, -3.0]))
    np.testing.assert_allclose(qp.lb, [-2.0, -1.0])
    np.testing.assert_allclose(qp.ub, [1.0, 2.0])
    np.testing.assert_array_equal(qp.G, [[1.0, 1.0]])
    assert qp.labels == ("row",)
    np.testing.assert_allclose(qp.P, (1 + 1e-6) * np.eye(2))
    np.testing.assert_allclose(qp.c, -(1 + 1e-6) * np.array([3.0, -3.0]))


def test_build_qp_adds_the_task_term() -> None:
    J = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    qp = build_qp([], np.zeros(3), weight_ref=0.0, task=TaskTerm(J, np.array([0.1, -0.2, 0.0]), 10.0))
    np.testing.assert_allclose(qp.P, 1e-6 * np.eye(3) + 10.0 * J.T @ J)
    np.testing.assert_allclose(qp.c, [-1.0, 2.0, 0.0])


def _random_qp(rng: np.random.Generator) -> QP:
    n = 6
    box = Constraint(np.vstack([np.eye(n), -np.eye(n)]), np.full(2 * n, 1.0))
    rows = Constraint(rng.normal(size=(4, n)), rng.uniform(0.0, 0.5, 4))
    return build_qp([("box", box), ("rows", rows)], rng.normal(size=n) * 2)


@pytest.mark.parametrize("seed", range(5))
def test_solvers_agree(seed: int) -> None:
    qp = _random_qp(np.random.default_rng(seed))
    xs = {}
    for solver in SOLVERS:
        sol = solve_qp(qp, solver)
        assert sol.status == "optimal", (solver, sol.message)
        assert np.all(qp.G @ sol.x <= qp.h + 1e-7)
        assert np.all(sol.x >= qp.lb) and np.all(sol.x <= qp.ub)
        xs[solver] = sol.x
    for solver in SOLVERS:
        np.testing.assert_allclose(xs[solver], xs["daqp"], atol=1e-5)
    # The default's direct call to the daqp binding and qpsolvers' daqp backend solve the same problem.
    via_qpsolvers = solve_qp(qp, "daqp", direct=False)
    assert via_qpsolvers.status == "optimal"
    np.testing.assert_allclose(xs["daqp"], via_qpsolvers.x, atol=1e-12)


def test_infeasible_and_non_finite_are_typed_results() -> None:
    n = 2
    bad_box = build_qp([("b", Constraint(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0])))], np.zeros(n))
    sol = solve_qp(bad_box)
    assert sol.status == "infeasible" and sol.x is None and "bounds" in sol.message
    rows = Constraint(np.array([[1.0, 1.0], [-1.0, -1.0]]), np.array([-1.0, -1.0]))
    for solver in SOLVERS:
        sol = solve_qp(build_qp([("r", rows)], np.zeros(n)), solver)
        assert sol.status == "infeasible" and sol.x is None, solver
    nan = build_qp([], np.array([np.nan, 0.0]))
    assert solve_qp(nan).status == "non_finite"


def test_slack_makes_an_infeasible_row_solvable() -> None:
    rows = Constraint(np.array([[1.0, 1.0], [-1.0, -1.0]]), np.array([-1.0, -1.0]))
    box = Constraint(np.vstack([np.eye(2), -np.eye(2)]), np.ones(4))
    qp = build_qp([("box", box), ("r", rows)], np.zeros(2))
    sol = solve_qp(with_slack(qp))
    assert sol.status == "optimal"
    assert np.all(np.abs(sol.x[:2]) <= 1.0)


def test_slack_on_selected_rows_keeps_the_others_hard() -> None:
    # Row 0 (x0 + x1 <= -1) conflicts with row 1 (x0 + x1 >= 1); only row 1 may give way.
    rows = Constraint(np.array([[1.0, 1.0], [-1.0, -1.0]]), np.array([-1.0, -1.0]))
    box = Constraint(np.vstack([np.eye(2), -np.eye(2)]), np.ones(4))
    qp = build_qp([("box", box), ("r", rows)], np.zeros(2))
    soft = with_slack(qp, rows=np.array([False, True]))
    assert soft.G.shape == (2, 3)  # one slack column
    sol = solve_qp(soft)
    assert sol.status == "optimal"
    x = sol.x[:2]
    assert x[0] + x[1] <= -1.0 + 1e-9  # the hard row holds, as close to the soft one as it can
    assert x[0] + x[1] == pytest.approx(-1.0, abs=1e-4)
    assert sol.x[2] == pytest.approx(1.0 - (x[0] + x[1]), abs=1e-9)  # the slack is the soft row's miss, about 2


def _filter(obstacles: list[Sphere]) -> SafetyFilter:
    robot = RobotModel.from_name("ur5e")
    return SafetyFilter(robot, CollisionModel(robot, obstacles), robot.limits, SafetyConfig())


def test_filter_passes_a_safe_request_unchanged() -> None:
    f = _filter([])
    x_ref = np.full(6, 1e-4)  # from rest, the jerk limit allows 100 rad/s^3 * (2 ms)^2 = 4e-4 rad/s
    res = f.filter(_state(), x_ref)
    assert res.status == "ok" and res.x is x_ref and res.solve_time_s == 0.0 and res.active == ()


def _obstacle_ahead(gap_m: float) -> tuple[SafetyFilter, np.ndarray, np.ndarray]:
    """A filter with one obstacle on the tool axis at ``gap_m`` [m] beyond the distance its rows keep
    (clearance plus buffer), no table and no self pairs; the start pose, and the joint velocity that moves the
    TCP toward the obstacle at 1 m/s."""
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q)
    pose = robot.tcp_pose(q)
    axis, tcp = pose[:3, 2], pose[:3, 3]  # the tool points along its z axis

    def model(s: float) -> CollisionModel:
        return CollisionModel(robot, [Sphere(tcp + s * axis, 0.025)], table=None, self_collision=False)

    target = SafetyConfig().obstacle_clearance_m + CLEARANCE_BUFFER_M + gap_m
    offset = 0.1 - model(0.1).min_distance(q)  # the distance falls one for one as the sphere slides in
    collision = model(target + offset)
    assert collision.min_distance(q) == pytest.approx(target, abs=1e-9)
    toward = np.linalg.pinv(robot.frame_jacobian(q, robot.tcp_frame)[:3]) @ axis
    return SafetyFilter(robot, collision, robot.limits, SafetyConfig()), q, toward


def test_filter_limits_an_unsafe_request_and_names_the_constraint() -> None:
    """At rest 0.1 mm outside the obstacle rows' clearance, a small request toward the obstacle (well inside
    the joint box) breaks an obstacle row and x = 0 keeps every row: the QP is feasible and the request is
    not, so ``limited`` is the only right answer, and only an obstacle row can bind (the projection of a
    point inside the box that no joint bound reaches)."""
    f, q, toward = _obstacle_ahead(1e-4)
    rest = _state(q)
    x_ref = toward * 2e-4 / np.max(np.abs(toward))  # half the jerk limit's 4e-4 rad/s from rest
    st = f.stack(rest)
    assert float(np.max(st.G @ x_ref - st.h)) > 1e-3  # the request breaks an obstacle row ...
    assert np.all(x_ref > st.lb + 1e-4) and np.all(x_ref < st.ub - 1e-4)  # ... well inside the joint box
    assert st.admits(np.zeros(6))  # standing still is safe: the QP has a solution
    assert f.filter(rest, x_ref * 1e-3).status == "ok"  # a tiny request passes
    res = f.filter(rest, x_ref)
    assert res.status == "limited"
    assert res.active == ("obstacle",)
    assert float(np.max(st.G @ res.x - st.h)) == pytest.approx(0.0, abs=1e-9)  # on an obstacle row: kept, binding
    assert np.all(res.x > st.lb) and np.all(res.x < st.ub)


def test_filter_reports_an_obstacle_inside_the_clearance() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q)
    f = _filter([Sphere(robot.tcp_position(q) + np.array([0.0, 0.0, 0.06]), 0.05)])
    res = f.filter(_state(q), np.zeros(6))
    assert "obstacle_0" in res.intrusion and "inside the clearance" in res.intrusion


@pytest.mark.parametrize("seed", range(4))
def test_filter_qp_is_build_qp_of_its_constraints(seed: int) -> None:
    """The filter's stacked QP (bounds and rows assembled directly) is the QP the pure ``build_qp`` makes of the
    same constraints: same cost, same feasible set (``build_qp`` also folds single-joint rows into the bounds),
    same solution."""
    rng = np.random.default_rng(seed)
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q) + rng.uniform(-0.3, 0.3, 6)
    tcp = robot.tcp_position(q)
    obstacles = [Sphere(tcp + rng.uniform(-0.15, 0.15, 3), 0.03, rng.uniform(-0.02, 0.02, 3)) for _ in range(3)]
    above = Sphere(tcp + np.array([0.0, 0.0, 0.15]), 0.03)
    obstacles = [o for o in obstacles if np.linalg.norm(o.center - tcp) > 0.12] or [above]
    f = SafetyFilter(robot, CollisionModel(robot, obstacles), robot.limits, SafetyConfig())
    state = MotionState(q, rng.uniform(-0.1, 0.1, 6), rng.uniform(-1.0, 1.0, 6))
    st = f.stack(state)
    assert st.G.shape[0] > 0  # the scene has distance rows
    x_ref = state.qd + rng.normal(size=6)
    fast, pure = f.qp(st, x_ref), build_qp(st.constraints(), x_ref)
    np.testing.assert_array_equal(fast.P, pure.P)
    np.testing.assert_array_equal(fast.c, pure.c)
    a, b = solve_qp(fast), solve_qp(pure)
    assert a.status == b.status == "optimal"
    np.testing.assert_allclose(a.x, b.x, atol=1e-9)

    def feasible(qp: QP, x: np.ndarray) -> bool:
        return bool(np.all(x >= qp.lb) and np.all(x <= qp.ub) and np.all(qp.G @ x <= qp.h))

    probes = [a.x + rng.normal(scale=s, size=6) for s in (1e-4, 1e-3, 1e-2) for _ in range(30)]
    for x in [x_ref, state.qd, np.zeros(6), *probes]:
        assert feasible(fast, x) == feasible(pure, x) == st.admits(x)
        assert st.admits(x) == all(c.violation(x) <= 0.0 for _, c in st.constraints())


def test_the_brake_keeps_the_limits_and_ignores_moving_obstacles() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q)
    center = robot.tcp_position(q) + np.array([0.0, 0.0, 0.06])
    f = _filter([Sphere(center, 0.05, np.array([0.0, 0.0, -0.05]))])
    res = f.brake(_state(q), np.zeros(6))
    assert res.status == "ok" and res.x is not None and not np.any(res.x)  # rest keeps every row: unchanged
    # A moving obstacle's rows take no part in a stop: a brake velocity toward the sphere passes unchanged.
    toward = np.linalg.pinv(robot.frame_jacobian(q, robot.tcp_frame)[:3]) @ np.array([0.0, 0.0, 1.0])
    small = 0.5 * robot.limits.jerk * 0.002**2 * toward / np.max(np.abs(toward))
    res = f.brake(_state(q), small)
    assert res.status == "ok" and res.x is not None and np.array_equal(res.x, small)
    # One the jerk limit does not allow from rest: the closest that it allows, each joint between rest and it.
    res = f.brake(_state(q), 100.0 * small)
    assert res.status == "limited" and res.x is not None
    assert np.all(np.abs(res.x) <= robot.limits.jerk * 0.002**2 + 1e-12)
    assert np.all(res.x * small >= -1e-15) and np.all(np.abs(res.x) <= np.abs(100.0 * small))
    # Among static obstacles their rows join the table's: the same brake toward the sphere is steered.
    still = _filter([Sphere(center, 0.05)])
    res = still.brake(_state(q), small)
    assert res.status == "limited" and res.x is not None and "obstacle" in res.active
    jac = robot.frame_jacobian(q, robot.tcp_frame)[:3]
    assert float((jac @ res.x)[2]) < float((jac @ small)[2])  # less toward the sphere than asked
    assert np.all(res.x * small >= -1e-15) and np.all(np.abs(res.x) <= np.abs(small) + 1e-15)


def test_filter_with_a_task_term_keeps_the_stack_rows() -> None:
    """With a task term the QP keeps the stack's rows one for one (the soft-lead fallback masks them)."""
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q)
    tcp = robot.tcp_position(q)
    f = SafetyFilter(
        robot, CollisionModel(robot, [Sphere(tcp + np.array([0.0, 0.0, 0.08]), 0.03)]), robot.limits, SafetyConfig()
    )
    state = MotionState(q, np.zeros(6), np.zeros(6))
    st = f.stack(state)
    J = robot.frame_jacobian(q, robot.tcp_frame)[:3]
    task = TaskTerm(J, np.array([0.0, 0.0, 0.1]), 100.0)
    qp = f.qp(st, np.zeros(6), task=task)
    assert qp.G.shape == st.G.shape and np.array_equal(qp.G, st.G)
    pure = build_qp([], np.zeros(6), task=task)
    np.testing.assert_array_equal(qp.P, pure.P)
    np.testing.assert_array_equal(qp.c, pure.c)


def test_filter_brakes_with_soft_lead_rows_when_the_nominal_qp_is_infeasible() -> None:
    """Approaching an obstacle at 0.1 m/s, 12 mm outside its rows' clearance: one lead row cannot be met
    anywhere in the joint box (its smallest value there exceeds its bound: the nominal QP is infeasible),
    while a corner of the box keeps every damper row (the retry with soft lead rows is feasible). So
    ``limited`` with ``relaxed`` is the only right answer, with the obstacle among the binding constraints,
    with and without a task term."""
    f, q, toward = _obstacle_ahead(0.012)
    moving = MotionState(q, 0.1 * toward, np.zeros(6))
    st = f.stack(moving)
    G, h, lead = st.G, st.h, st.lead
    smallest = np.minimum(G * st.lb, G * st.ub).sum(axis=1)  # each row's minimum over the box
    assert np.any(smallest[lead] > h[lead] + 1e-3)  # a lead row no x in the box keeps
    corner = np.where(G[~lead].sum(axis=0) > 0, st.lb, st.ub)  # the corner that closes the pair least
    assert np.all(G[~lead] @ corner <= h[~lead])  # keeps every damper row
    J = f.robot.frame_jacobian(q, f.robot.tcp_frame)[:3]
    for task in (None, TaskTerm(J, np.array([0.0, 0.0, 0.1]), 100.0)):
        res = f.filter(moving, moving.qd, task=task)
        assert res.status == "limited", res.message
        assert "relaxed" in res.active and "obstacle" in res.active
        assert np.all(G[~lead] @ res.x <= h[~lead] + 1e-6)  # the damper rows stayed hard
        assert np.all(res.x >= st.lb - 1e-12) and np.all(res.x <= st.ub + 1e-12)


def test_a_fallback_task_joins_the_objective_only_when_the_request_is_blocked() -> None:
    robot = RobotModel.from_name("ur5e")
    q = np.array(START_Q)
    f = _filter([Sphere(robot.tcp_position(q) + np.array([0.0, 0.0, 0.4]), 0.03)])
    J = robot.frame_jacobian(q, robot.tcp_frame)[:3]
    task = TaskTerm(J, np.array([0.05, 0.0, 0.0]), 100.0)
    safe = np.full(6, 1e-4)
    res = f.filter(_state(q), safe, fallback_task=task)
    assert res.status == "ok" and res.x is safe
    blocked = np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # over the speed limit
    with_fallback = f.filter(_state(q), blocked, fallback_task=task)
    plain = f.filter(_state(q), blocked)
    with_task = f.filter(_state(q), blocked, task=task)
    assert with_fallback.status == plain.status == with_task.status == "limited"
    np.testing.assert_allclose(with_fallback.x, with_task.x, rtol=0, atol=1e-12)
    # The task-weighted solution tracks the TCP velocity better than the plain projection does.
    assert np.linalg.norm(J @ with_task.x - task.velocity) < np.linalg.norm(J @ plain.x - task.velocity)


def test_stack_row_layout_follows_its_rows_as_the_pairs_change() -> None:
    """Each row's label and constraint index, and the lead-row mask, match the rows of every kind, cycle after
    cycle as pairs enter and leave the influence distance (the layouts are kept per row count)."""
    robot = RobotModel.from_name("ur5e")
    q0 = np.array(START_Q)
    tcp = robot.tcp_position(q0)
    collision = CollisionModel(robot, [Sphere(tcp + np.array([0.3, 0.0, 0.0]), 0.03)])
    f = SafetyFilter(robot, collision, robot.limits, SafetyConfig())
    seen = set()
    for k in range(60):
        q = q0 + np.array([0.0, -0.02 * k, 0.025 * k, 0.0, 0.0, 0.0])  # the arm swings down toward the table
        st = f.stack(MotionState(q, np.zeros(6), np.zeros(6)))
        expected_labels = tuple(label for label, c in st.rows for _ in range(c.h.shape[0]))
        assert st.labels == expected_labels
        np.testing.assert_array_equal(
            st.row_group, np.repeat(np.arange(len(st.rows)), [c.h.shape[0] for _, c in st.rows])
        )
        assert st.lead.shape == (st.G.shape[0],)
        # The lead row of a pair is its damper row scaled: G_lead = (1 + lead_s / dt) G_damper, lead_s = reaction_s.
        np.testing.assert_allclose(st.G[st.lead], (1 + f.reaction_s / f.config.dt_s) * st.G[~st.lead], rtol=1e-12)
        seen.add(tuple((label, c.h.shape[0]) for label, c in st.rows))
    assert len(seen) >= 3  # the layout changed along the way


def test_a_solver_that_is_not_installed_is_refused_at_construction(monkeypatch: pytest.MonkeyPatch) -> None:
    import qpsolvers

    monkeypatch.setattr(qpsolvers, "available_solvers", ["daqp"])
    with pytest.raises(ConfigurationError, match=r"'osqp' is not installed.*ippo-ctrl\[solvers\]"):
        SafetyConfig(solver="osqp")
    assert SafetyConfig(solver="daqp").solver == "daqp"  # the default never needs qpsolvers' backends


def test_a_steered_brake_keeps_to_cycles_of_constant_jerk_within_the_limits() -> None:
    """``constant_jerk_velocities`` bounds the steered brake's next velocity: inside the range a constant-jerk
    cycle (``advance_jerk``, Ruckig's own kind) keeps the jerk and acceleration limits and the tests' Ruckig
    relation; just outside it one of them breaks."""
    from ippo_ctrl.robot.model import RobotModel
    from ippo_ctrl.safety import MotionState
    from ippo_ctrl.safety._kernels import advance_jerk
    from ippo_ctrl.safety.evasion import constant_jerk_velocities
    from tests.motion_oracle import Sample, residuals

    limits, dt = RobotModel.from_name("ur5e").limits, 0.002
    rng = np.random.default_rng(5)
    for _ in range(200):
        state = MotionState(
            rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6) * limits.velocity, rng.uniform(-1, 1, 6) * limits.acceleration
        )
        low, high = constant_jerk_velocities(state, limits, dt)
        assert np.all(low <= high)
        for x in (low, high, low + rng.uniform(0, 1, 6) * (high - low)):
            q1, qdd1 = advance_jerk(state.q, state.qd, state.qdd, x, dt)
            assert np.all(np.abs(qdd1 - state.qdd) <= limits.jerk * dt * (1 + 1e-9))
            assert np.all(np.abs(qdd1) <= limits.acceleration * (1 + 1e-9))
            found = residuals(Sample(*state), Sample(q1, x, qdd1), dt, limits.jerk)
            assert max(found["ruckig"]) <= 0.0
        for beyond in (low - 1e-6, high + 1e-6):
            _, qdd1 = advance_jerk(state.q, state.qd, state.qdd, beyond, dt)
            over = (np.abs(qdd1 - state.qdd) > limits.jerk * dt) | (np.abs(qdd1) > limits.acceleration)
            assert np.all(over)
