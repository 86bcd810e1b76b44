"""The SafetyFilter: stacks the constraints into a QP (a pure function) and solves it (another).

The QP over the next joint velocity ``x`` [rad/s] (see :mod:`ippo_ctrl.safety.constraint`)::

    minimise    1/2 (x - x_ref)^T W (x - x_ref) + 1/2 w_t |J_tcp x - v_task|^2 + 1/2 eps |x - x_ref|^2
    subject to  G x <= h,   lb <= x <= ub

``x_ref`` is the requested (smoothed policy) velocity, ``W = w_ref I``; the task term is the hybrid mode's
differential IK near the target. :func:`build_qp` turns every single-joint row (position, velocity,
acceleration and jerk limits) into the bounds ``lb, ub`` and keeps the distance rows in ``G``. When
``x_ref`` already satisfies every row and there is no task term, the filter returns it unchanged without
solving (it is then the QP's exact optimum): that is what makes the filter minimally invasive.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from ctypes import c_int
from dataclasses import dataclass
from typing import NamedTuple

import daqp
import numpy as np
import qpsolvers

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot.collision import KINDS, CollisionModel, NearSet
from ippo_ctrl.robot.model import JointLimits, RobotModel
from ippo_ctrl.safety import _kernels as kernels
from ippo_ctrl.safety._pair_rows import DamperParams
from ippo_ctrl.safety.constraint import Constraint, MotionState, box, box_signs

#: The QP solvers the filter accepts. ``osqp`` and ``proxqp`` are called through qpsolvers; ``daqp`` (the default)
#: gets the stacked arrays handed to ``daqp.solve`` exactly as qpsolvers' own daqp backend stacks them, without
#: qpsolvers' problem and solution bookkeeping, which costs more than the solve itself on our 6-variable QPs
#: (``benchmarks/bench_controller.py`` measures both; ``tests/test_safety_filter.py`` checks they agree).
SOLVERS = ("daqp", "osqp", "proxqp")
#: Tight tolerances for the iterative solvers: the filter checks every solution against ``G x <= h``.
SOLVER_OPTIONS: dict[str, dict[str, object]] = {
    "daqp": {},
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True, "max_iter": 10000},
    "proxqp": {"eps_abs": 1e-10},
}
#: A solution may exceed a row of ``G x <= h`` by this much [same units as h] before it counts as failed.
#: daqp's answers on our rows (some 40x scaled lead rows, some with near-zero gradients) miss by up to ~1e-5;
#: on a distance row 1e-4 m/s is 0.2 um over a 2 ms cycle, far below :data:`CLEARANCE_BUFFER_M`, and the
#: final guard still checks every clearance exactly.
FEASIBILITY_TOL = 1e-4
#: The distance rows keep this much [m] beyond each clearance. They are first order in ``dt``: a link sliding
#: along an obstacle at speed ``v`` loses about ``v^2 dt^2 / (2 R)`` per cycle to the distance's curvature
#: (``R`` the radii of the pair), which the damper wins back only at ``(d - d_s) dt / tau``, so the pair
#: settles ``v^2 dt tau / (2 R)`` inside the rows' clearance: 45 um at 0.25 m/s around a 2.5 cm sphere and a
#: 4.5 cm capsule, 0.7 mm at 1 m/s. Without the buffer that is inside the clearance, and the controller's
#: final guard (exact, at the clearance) stops the arm. 1 mm covers link speeds up to about 1.2 m/s.
CLEARANCE_BUFFER_M = 1e-3


@dataclass(frozen=True)
class SafetyConfig:
    """Parameters of the safety filter.

    Attributes:
        dt_s: Control cycle [s]; 0.002 (500 Hz, the UR e-Series rate).
        influence_m: Pairs closer than this [m] get a clearance row.
        obstacle_clearance_m: Smallest allowed surface distance to an obstacle [m].
        table_clearance_m: Smallest allowed surface distance to the table [m].
        self_clearance_m: Smallest allowed surface distance between robot capsules [m].
        decel_fraction: Share of a pair's largest braking deceleration (all joints braking at their limits
            along the pair's distance gradient) that its braking bound assumes; the rest is left to the
            other constraints and the task.
        damper_time_s: Time constant ``tau`` of the velocity damper ``v <= (d - d_s) / tau`` [s].
        emergency_decel_fraction: When the nominal QP is infeasible (a lead row asks the approach's
            acceleration to drop faster than the jerk limit allows, or a pair entered the influence distance
            faster than its braking bound allows), the filter solves again with this share for the damper rows
            and the lead rows soft (:func:`with_slack` on those rows only: the approach brakes as hard as the
            jerk limit allows while every damper row stays hard). Infeasible again: the caller stops.
        position_margin_rad: Distance kept from each joint's position limit [rad] (MoveIt Servo: 0.1).
        solver: QP solver (see :data:`SOLVERS`); ``daqp`` measured fastest here.
    """

    dt_s: float = 0.002
    influence_m: float = 0.25
    obstacle_clearance_m: float = 0.02
    table_clearance_m: float = 0.01
    self_clearance_m: float = 0.01
    decel_fraction: float = 0.5
    damper_time_s: float = 0.05
    emergency_decel_fraction: float = 0.5
    position_margin_rad: float = 0.02
    solver: str = "daqp"

    def __post_init__(self) -> None:
        for name in ("dt_s", "influence_m", "decel_fraction", "damper_time_s", "emergency_decel_fraction"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigurationError(f"SafetyConfig.{name} must be a positive finite number. Got: {value!r}")
        for name in ("obstacle_clearance_m", "table_clearance_m", "self_clearance_m", "position_margin_rad"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigurationError(f"SafetyConfig.{name} must be a finite number >= 0. Got: {value!r}")
        largest = max(self.obstacle_clearance_m, self.table_clearance_m, self.self_clearance_m)
        if self.influence_m <= largest:
            raise ConfigurationError(
                f"SafetyConfig.influence_m must exceed every clearance ({largest} m). Got: {self.influence_m}"
            )
        if self.solver not in SOLVERS:
            raise ConfigurationError(f"SafetyConfig.solver must be one of {', '.join(SOLVERS)}. Got: {self.solver!r}")


class TaskTerm(NamedTuple):
    """The hybrid mode's task-space objective ``1/2 w |J x - v|^2``.

    Attributes:
        jacobian: TCP linear-velocity Jacobian (3, nq) [m/s per rad/s].
        velocity: Desired TCP velocity (3,) [m/s].
        weight: ``w`` [(s/m)^2], > 0.
    """

    jacobian: np.ndarray
    velocity: np.ndarray
    weight: float


class QP(NamedTuple):
    """``min 1/2 x^T P x + c^T x`` s.t. ``G x <= h``, ``lb <= x <= ub``; ``labels[i]`` names row ``i`` of ``G``."""

    P: np.ndarray
    c: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    labels: tuple[str, ...]


class QPSolution(NamedTuple):
    """Result of :func:`solve_qp`.

    Attributes:
        status: ``"optimal"``, ``"infeasible"``, ``"failed"`` or ``"non_finite"``.
        x: The solution [rad/s] (``None`` unless optimal).
        solve_time_s: Wall time of the solver call [s].
        message: Why, when not optimal.
    """

    status: str
    x: np.ndarray | None
    solve_time_s: float
    message: str = ""


class FilterResult(NamedTuple):
    """Result of :meth:`SafetyFilter.filter`.

    Attributes:
        status: ``"ok"`` (request unchanged), ``"limited"`` (QP changed it), or a failed
            :class:`QPSolution` status (``"infeasible"``, ``"failed"``, ``"non_finite"``): the caller must stop.
        x: The safe next velocity [rad/s] (``None`` when failed).
        min_distance_m: Smallest signed distance over all pairs at the current command [m].
        active: Labels of the constraints that bind.
        solve_time_s: QP solve time [s] (0 when no QP was solved).
        message: Why, when failed.
        intrusion: Non-empty when a pair is already inside its clearance at the current command (an obstacle
            moved in, or the start was inside): the caller must stop; the rows still only allow moving apart.
    """

    status: str
    x: np.ndarray | None
    min_distance_m: float
    active: tuple[str, ...]
    solve_time_s: float
    message: str = ""
    intrusion: str = ""


def build_qp(
    constraints: Sequence[tuple[str, Constraint]],
    x_ref: np.ndarray,
    weight_ref: float = 1.0,
    task: TaskTerm | None = None,
    regularization: float = 1e-6,
) -> QP:
    """Stack ``constraints`` and the objective into a :class:`QP` (pure: no solver, no robot)."""
    n = x_ref.shape[0]
    P = (weight_ref + regularization) * np.eye(n)
    c = -(weight_ref + regularization) * x_ref
    if task is not None:
        P = P + task.weight * task.jacobian.T @ task.jacobian
        c = c - task.weight * task.jacobian.T @ task.velocity
    ups: list[np.ndarray] = [np.full(n, np.inf)]
    lows: list[np.ndarray] = [np.full(n, -np.inf)]
    rows: list[np.ndarray] = []
    bounds: list[np.ndarray] = []
    labels: list[str] = []
    for label, con in constraints:
        if con.inactive:
            continue
        signs = box_signs(con.G)
        if signs is not None:  # a box constraint: block b says signs[b] * x <= h_b
            for sign, hb in zip(signs, con.h.reshape(len(signs), n), strict=True):
                (ups if sign > 0 else lows).append(hb / sign)
            continue
        single = np.count_nonzero(con.G, axis=1) == 1
        if np.any(single):
            G1, h1 = con.G[single], con.h[single]
            col = np.argmax(np.abs(G1), axis=1)
            coef = G1[np.arange(G1.shape[0]), col]
            for j_col, c_j, v_j in zip(col.tolist(), coef.tolist(), (h1 / coef).tolist(), strict=True):
                bound = np.full(n, np.inf if c_j > 0 else -np.inf)
                bound[j_col] = v_j
                (ups if c_j > 0 else lows).append(bound)
        if not np.all(single):
            rows.append(con.G[~single])
            bounds.append(con.h[~single])
            labels.extend([label] * int(np.count_nonzero(~single)))
    ub = np.min(ups, axis=0)
    lb = np.max(lows, axis=0)
    G = np.vstack(rows) if rows else np.empty((0, n))
    h = np.concatenate(bounds) if bounds else np.empty(0)
    return QP(P, c, G, h, lb, ub, tuple(labels))


def with_slack(qp: QP, slack_weight: float = 1e6, rows: np.ndarray | None = None) -> QP:
    """The same QP with a slack ``s >= 0`` on the rows of ``G`` selected by the mask ``rows`` (default: every
    row; the bounds and the other rows stay hard).

    Over ``z = (x, s)``: ``min 1/2 x^T P x + c^T x + 1/2 w |s|^2`` s.t. ``G x - E s <= h``, ``lb <= x <= ub``,
    ``s >= 0`` (``E`` picks the softened rows). With every row soft it is feasible whenever the bounds are;
    ``s > 0`` says by how much a row is missed. The first ``n`` entries of a solution are ``x``.
    """
    n, m = qp.P.shape[0], qp.G.shape[0]
    soft = np.flatnonzero(np.ones(m, dtype=bool) if rows is None else rows)
    k = soft.shape[0]
    P = np.zeros((n + k, n + k))
    P[:n, :n] = qp.P
    P[n:, n:] = slack_weight * np.eye(k)
    E = np.zeros((m, k))
    E[soft, np.arange(k)] = 1.0
    G = np.hstack([qp.G, -E])
    lb = np.concatenate([qp.lb, np.zeros(k)])
    ub = np.concatenate([qp.ub, np.full(k, np.inf)])
    return QP(P, np.concatenate([qp.c, np.zeros(k)]), G, qp.h, lb, ub, qp.labels)


def solve_qp(qp: QP, solver: str = "daqp", initvals: np.ndarray | None = None, direct: bool = True) -> QPSolution:
    """Solve ``qp`` with ``solver`` and check the answer; never raises on a solver failure.

    ``direct`` (the default) hands a ``daqp`` problem straight to the daqp binding; ``direct=False`` (or any
    other solver) goes through ``qpsolvers.solve_problem``.
    """
    defect = kernels.qp_defect(qp.P, qp.c, qp.G, qp.h, qp.lb, qp.ub)
    if defect == 1:
        return QPSolution("non_finite", None, 0.0, "the QP holds NaN or an infinite cost or row")
    if defect > 1:
        j = defect - 2
        return QPSolution("infeasible", None, 0.0, f"joint {j}: bounds {qp.lb[j]:.6g} > {qp.ub[j]:.6g}")
    has_rows = qp.G.shape[0] > 0
    start = time.perf_counter()
    try:
        if solver == "daqp" and direct:
            x = _solve_daqp(qp)
        else:
            problem = qpsolvers.Problem(
                qp.P, qp.c, qp.G if has_rows else None, qp.h if has_rows else None, lb=qp.lb, ub=qp.ub
            )
            solution = qpsolvers.solve_problem(problem, solver=solver, initvals=initvals, **SOLVER_OPTIONS[solver])
            x = solution.x if solution.found else None
    except Exception as exc:  # a solver's own error must not escape the 500 Hz loop
        return QPSolution("failed", None, time.perf_counter() - start, f"{solver} raised {exc!r}")
    elapsed = time.perf_counter() - start
    if x is None:
        return QPSolution("infeasible", None, elapsed, f"{solver} found no solution")
    x = np.asarray(x, dtype=float)
    clamped, excess, finite = kernels.clamp_and_excess(x, qp.lb, qp.ub, qp.G, qp.h)  # the solver's bound tolerance
    if not finite:
        return QPSolution("non_finite", None, elapsed, f"{solver} returned {x.tolist()}")
    x = clamped
    if excess > FEASIBILITY_TOL:
        return QPSolution("infeasible", None, elapsed, f"{solver}'s solution violates a row by {excess:.3g}")
    return QPSolution("optimal", x, elapsed)


#: daqp's constraint-sense flags are C ints (the dtype is looked up once: converting ``c_int`` costs microseconds).
_C_INT = np.dtype(c_int)
#: What daqp takes for an infinite bound.
_DAQP_INF = 1e30


def _solve_daqp(qp: QP) -> np.ndarray | None:
    """``daqp.solve`` on ``qp`` as qpsolvers' daqp backend calls it: the bounds as its first ``n`` simple
    constraints, the rows of ``G`` after them (all inequalities). ``None`` when daqp finds no solution."""
    upper, lower = kernels.daqp_limits(qp.lb, qp.ub, qp.h, _DAQP_INF)
    x, _, exitflag, _ = daqp.solve(qp.P, qp.c, qp.G, upper, lower, np.zeros(upper.shape[0], dtype=_C_INT))
    return x if exitflag > 0 else None


#: Per stacked distance row: labels, the index of its constraint, the lead-row mask (see ``_row_layout``).
_RowLayout = tuple[tuple[str, ...], np.ndarray, np.ndarray]


class Stack(NamedTuple):
    """Every constraint at one command, stacked as the QP takes them (from :meth:`SafetyFilter.stack`).

    Attributes:
        bound_labels: Labels of the per-joint limits (``"position"``, ``"velocity"``, ...).
        lo, hi: Their bounds on ``x`` [rad/s], shape (len(bound_labels), nq).
        lb, ub: The intersection: ``lb <= x <= ub`` [rad/s], shape (nq,).
        rows: The distance constraints (``"obstacle"``, ``"table"``, ``"self"``) that have rows.
        G, h: Their rows stacked, ``G x <= h``; ``labels[i]`` names row ``i``.
        row_group: For each row, the index of its constraint in ``rows``.
        lead: Mask of the lead rows (the jerk-aware twin of each damper row) among the rows of ``G``.
        nearest: Smallest signed distance over all pairs at the command [m].
        intrusion: The first pair found inside its clearance, described, or ''.
        near: The pairs inside the influence distance.
    """

    bound_labels: tuple[str, ...]
    lo: np.ndarray
    hi: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    rows: tuple[tuple[str, Constraint], ...]
    G: np.ndarray
    h: np.ndarray
    labels: tuple[str, ...]
    row_group: np.ndarray
    lead: np.ndarray
    nearest: float
    intrusion: str
    near: NearSet

    def admits(self, x: np.ndarray) -> bool:
        """Whether ``x`` [rad/s] satisfies every bound and row."""
        worst, _ = kernels.binding(x, self.lo, self.hi, self.G, self.h, self.row_group, 0.0)
        return bool(worst <= 0.0)

    def active(self, x: np.ndarray, tol: float = 1e-9) -> tuple[str, ...]:
        """Labels of the constraints that bind at ``x`` (violation above ``-tol``)."""
        _, flags = kernels.binding(x, self.lo, self.hi, self.G, self.h, self.row_group, tol)
        names = self.bound_labels + tuple(label for label, _ in self.rows)
        return tuple(name for name, hit in zip(names, flags.tolist(), strict=True) if hit)

    def constraints(self) -> list[tuple[str, Constraint]]:
        """Every constraint as labelled ``G x <= h`` (the bounds as unit rows), for :func:`build_qp`."""
        boxes = [(label, box(lo, hi)) for label, lo, hi in zip(self.bound_labels, self.lo, self.hi, strict=True)]
        return boxes + list(self.rows)


class SafetyFilter:
    """Makes a requested next joint velocity safe.

    Args:
        robot: Kinematics.
        collision: Distances (its obstacles are the filter's obstacles; built on ``robot``).
        limits: Joint limits to enforce (position, velocity, acceleration, jerk).
        config: Filter parameters.
    """

    def __init__(self, robot: RobotModel, collision: CollisionModel, limits: JointLimits, config: SafetyConfig) -> None:
        if collision.robot is not robot:
            raise ConfigurationError("SafetyFilter: collision must be built on the same RobotModel instance")
        self.robot = robot
        self.collision = collision
        self.limits = limits
        self.config = config
        self.reaction_s = float(np.max(limits.acceleration / limits.jerk))
        dt, a = config.dt_s, limits.acceleration
        self._params = {
            False: DamperParams(dt, a, config.decel_fraction, self.reaction_s, config.damper_time_s, self.reaction_s),
            True: DamperParams(
                dt, a, config.emergency_decel_fraction, self.reaction_s, config.damper_time_s, self.reaction_s
            ),
        }
        self._need = {
            "obstacle": config.obstacle_clearance_m,
            "table": config.table_clearance_m,
            "self": config.self_clearance_m,
        }
        self._largest_need = max(self._need.values())
        self._P = (1.0 + 1e-6) * np.eye(robot.nq)  # build_qp's cost for weight_ref = 1
        # Per pair of the collision model: its clearance, the distance its rows keep, whether both points move.
        # (The pairs are fixed when the obstacle count is: CollisionModel.set_obstacles rebuilds otherwise.)
        self._pair_tables()
        self._upper_m = limits.upper - config.position_margin_rad
        self._lower_m = limits.lower + config.position_margin_rad

    def _pair_tables(self) -> None:
        pairs = self.collision.pairs
        self._pairs_seen = pairs
        self._pair_clearance = np.array([self._need[p.kind] for p in pairs])
        self._pair_row_clearance = self._pair_clearance + CLEARANCE_BUFFER_M
        self._pair_relative = np.array([p.kind == "self" for p in pairs], dtype=np.bool_)
        self._no_velocity = np.zeros((len(pairs), 3))
        self._layouts: dict[tuple[tuple[tuple[str, int], ...], bool], _RowLayout] = {}  # see _row_layout

    def stack(self, state: MotionState, relaxed: bool = False, near: tuple[float, NearSet] | None = None) -> Stack:
        """Every constraint at the command ``state`` (:class:`Stack`).

        ``relaxed`` uses the emergency deceleration for the distance rows; ``near`` reuses a
        ``CollisionModel.near_set(state.q, influence_m, jacobians=True)`` result (the Jacobians must still be
        those at ``state.q``).
        """
        cfg, lim, robot = self.config, self.limits, self.robot
        nearest, pairs = near if near is not None else self.collision.near_set(state.q, cfg.influence_m, True)
        if self.collision.pairs is not self._pairs_seen:  # the obstacles were rebuilt (another count or radius)
            self._pair_tables()
        # position_bounds, velocity_bounds, acceleration_bounds, jerk_bounds and position_lead_bounds, compiled
        # (see _kernels).
        lo, hi, lb, ub = kernels.joint_bounds(
            state.q, state.qd, state.qdd, self._upper_m, self._lower_m, lim.velocity, lim.acceleration, lim.jerk,
            cfg.dt_s, self.reaction_s,
        )  # fmt: skip
        rows: tuple[tuple[str, Constraint], ...] = ()
        intrusion = ""
        k = pairs.size
        if k:
            G, h, rows = self._distance_rows(pairs, state.qd, relaxed)
            labels, row_group, lead = self._row_layout(rows, G.shape[0] == 2 * k)
            intrusion = self._intrusion(pairs)
        else:
            G, h, labels, row_group = np.empty((0, robot.nq)), np.empty(0), (), np.empty(0, dtype=np.int64)
            lead = np.zeros(0, dtype=bool)
        return Stack(
            ("position", "velocity", "acceleration", "jerk", "position lead"),
            lo,
            hi,
            lb,
            ub,
            rows,
            G,
            h,
            labels,
            row_group,
            lead,
            nearest,
            intrusion,
            pairs,
        )

    def _row_layout(self, rows: tuple[tuple[str, Constraint], ...], with_lead: bool) -> _RowLayout:
        """Per row of the stacked distance rows: its label, the index of its constraint in ``rows``, and
        whether it is a lead row (damper and lead row per pair, interleaved). Depends only on how many rows
        each kind has, so each layout is built once and kept (callers must not write to the arrays)."""
        counts = tuple((label, c.h.shape[0]) for label, c in rows)
        key = (counts, with_lead)
        layout = self._layouts.get(key)
        if layout is None:
            labels = tuple(label for label, count in counts for _ in range(count))
            row_group = np.repeat(np.arange(len(counts), dtype=np.int64), [count for _, count in counts])
            lead = np.tile(np.array([False, True]), len(labels) // 2) if with_lead else np.zeros(0, dtype=bool)
            if len(self._layouts) > 4096:  # bounded: the counts per kind are small, but never grow without end
                self._layouts.clear()
            layout = self._layouts[key] = (labels, row_group, lead)
        return layout

    def _distance_rows(
        self, near: NearSet, qd: np.ndarray, relaxed: bool
    ) -> tuple[np.ndarray, np.ndarray, tuple[tuple[str, Constraint], ...]]:
        """The obstacle, table and self-collision rows of every near pair in one compiled pass.

        The same rows as :func:`~ippo_ctrl.safety.obstacle_clearance.obstacle_clearance`,
        :func:`~ippo_ctrl.safety.table_clearance.table_clearance` and
        :func:`~ippo_ctrl.safety.self_collision.self_collision` called on the pairs of their kind (the one
        constraint per module; ``tests/test_safety_constraints.py`` checks the identity), without paying the
        fixed cost of three numpy passes every 2 ms. Returns all rows ``G, h`` and the labelled views per kind.
        """
        k = near.size
        clearance, relative = self._pair_row_clearance[near.index], self._pair_relative[near.index]
        velocity = self._no_velocity[:k]
        start, stop = near.bounds.get("obstacle", (0, 0))
        if self.collision.obstacles_moving and stop > start:
            velocity = np.zeros((k, 3))
            velocity[start:stop] = self.collision.obstacle_velocities[near.obstacle[start:stop]]
        p, robot = self._params[relaxed], self.robot
        G, h = kernels.distance_rows(
            near.distance, near.normal, near.point_robot, near.point_other, near.frame, near.other_frame, relative,
            clearance, velocity, robot.data.J, robot.frame_support, qd, p.joint_accel, p.decel_fraction,
            p.reaction_s, p.damper_time_s, p.lead_s, p.dt_s,
        )  # fmt: skip
        per = G.shape[0] // k  # rows per pair (2 with the lead row)
        views = tuple(
            (kind, Constraint(G[per * a : per * b], h[per * a : per * b]))
            for kind, (a, b) in near.bounds.items()
            if b > a
        )
        return G, h, views

    def _intrusion(self, near: NearSet) -> str:
        if float(near.distance.min()) >= self._largest_need:  # the common case, in one reduction
            return ""
        if not np.any(near.distance < self._pair_clearance[near.index]):
            return ""
        for kind in KINDS:
            start, stop = near.bounds.get(kind, (0, 0))
            if start == stop:
                continue
            d = near.distance[start:stop]
            need = self._need[kind]
            inside = np.flatnonzero(d < need)
            if inside.size:
                info = self.collision.pairs[int(near.index[start + inside[0]])]
                return (
                    f"{info.other} is {float(d[inside[0]]):.4g} m from {info.capsule}, inside the clearance "
                    f"(expected >= {need} m)"
                )
        return ""

    def constraints(self, state: MotionState, relaxed: bool = False) -> tuple[list[tuple[str, Constraint]], float, str]:
        """Every constraint at the command ``state`` as labelled ``G x <= h``; the smallest signed distance [m];
        an intrusion (the first pair found inside its clearance, described, or ''). See :meth:`stack`."""
        st = self.stack(state, relaxed)
        return st.constraints(), st.nearest, st.intrusion

    def qp(self, st: Stack, x_ref: np.ndarray, weight_ref: float = 1.0, task: TaskTerm | None = None) -> QP:
        """The filter's QP over ``st``: the QP :func:`build_qp` makes of ``st.constraints()`` (same cost and
        feasible set; ``build_qp`` also folds single-joint rows into the bounds), assembled without parsing."""
        if task is None and weight_ref == 1.0:
            return QP(self._P, -(1.0 + 1e-6) * x_ref, st.G, st.h, st.lb, st.ub, st.labels)
        # build_qp's cost (the rows stay the stack's own, so that masks over them such as st.lead still apply)
        cost = build_qp([], x_ref, weight_ref, task)
        return QP(cost.P, cost.c, st.G, st.h, st.lb, st.ub, st.labels)

    def brake(self, state: MotionState, x_brake: np.ndarray) -> FilterResult:
        """The controlled stop's next velocity: closest to ``x_brake`` [rad/s] (the smoother's brake) with the
        joint limits hard and the distance rows softened (:func:`with_slack`), so that braking steers clear of
        obstacles as far as the limits allow. Status ``"limited"`` (``active`` ends with ``"slack"`` when a
        distance row could not be met) or a failed status.
        """
        st = self.stack(state)
        qp = self.qp(st, x_brake)
        n = x_brake.shape[0]
        sol = solve_qp(with_slack(qp) if qp.G.shape[0] else qp, self.config.solver)
        if sol.status != "optimal" or sol.x is None:
            return FilterResult(sol.status, None, st.nearest, (), sol.solve_time_s, sol.message, st.intrusion)
        x = sol.x[:n]
        missed = qp.G.shape[0] > 0 and float(np.max(qp.G @ x - qp.h)) > FEASIBILITY_TOL
        active = st.active(x) + (("slack",) if missed else ())
        return FilterResult("limited", x, st.nearest, active, sol.solve_time_s, intrusion=st.intrusion)

    def filter(
        self,
        state: MotionState,
        x_ref: np.ndarray,
        task: TaskTerm | None = None,
        weight_ref: float = 1.0,
        fallback_task: TaskTerm | None = None,
    ) -> FilterResult:
        """The safe next velocity closest to ``x_ref`` [rad/s] (and to the task term, when given).

        ``fallback_task`` joins the objective only when ``x_ref`` itself is not safe: an ``x_ref`` that is
        safe still passes unchanged, and a blocked one is replaced by the safe velocity that best keeps the
        task (the joints' redundancy can then move around a constraint the plain projection stops at).
        """
        near = self.collision.near_set(state.q, self.config.influence_m, jacobians=True)
        st = self.stack(state, near=near)
        if task is None and st.admits(x_ref):
            return FilterResult("ok", x_ref, st.nearest, (), 0.0, intrusion=st.intrusion)
        if task is None:
            task = fallback_task
        sol = solve_qp(self.qp(st, x_ref, weight_ref, task), self.config.solver)
        extra: tuple[str, ...] = ()
        if sol.status == "infeasible" and st.near.size:
            st = self.stack(state, relaxed=True, near=near)
            retry = solve_qp(with_slack(self.qp(st, x_ref, weight_ref, task), rows=st.lead), self.config.solver)
            sol = retry._replace(solve_time_s=sol.solve_time_s + retry.solve_time_s)
            extra = ("relaxed",)
        if sol.status != "optimal" or sol.x is None:
            return FilterResult(sol.status, None, st.nearest, extra, sol.solve_time_s, sol.message, st.intrusion)
        x = sol.x[: x_ref.shape[0]]
        return FilterResult("limited", x, st.nearest, st.active(x) + extra, sol.solve_time_s, intrusion=st.intrusion)
