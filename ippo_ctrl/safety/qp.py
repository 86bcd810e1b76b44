"""The safety QP: built by a pure function (:func:`build_qp`) and solved by another (:func:`solve_qp`).

Over the next joint velocity ``x`` [rad/s] (see :mod:`ippo_ctrl.safety.constraint`)::

    minimise    1/2 (x - x_ref)^T W (x - x_ref) + 1/2 w_t |J_tcp x - v_task|^2 + 1/2 eps |x - x_ref|^2
    subject to  G x <= h,   lb <= x <= ub

``x_ref`` is the requested (smoothed policy) velocity, ``W = w_ref I``; the task term is the hybrid mode's
differential IK near the target.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from ctypes import c_int
from typing import NamedTuple

import daqp
import numpy as np
import qpsolvers

from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraint import Constraint, box_signs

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
#: on a distance row 1e-4 m/s is 0.2 um over a 2 ms cycle, far below
#: :data:`~ippo_ctrl.safety.constraints.pairs.CLEARANCE_BUFFER_M`, and the final guard still checks every
#: clearance exactly.
FEASIBILITY_TOL = 1e-4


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


def build_qp(
    constraints: Sequence[tuple[str, Constraint]],
    x_ref: np.ndarray,
    weight_ref: float = 1.0,
    task: TaskTerm | None = None,
    regularization: float = 1e-6,
) -> QP:
    """Stack ``constraints`` and the objective into a :class:`QP` (pure: no solver, no robot).

    Every single-joint row (a box from :func:`~ippo_ctrl.safety.constraint.box`, or any row with one non-zero
    entry) becomes a bound in ``lb, ub``; the other rows stay in ``G`` with their labels.
    """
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
    direct_daqp = solver == "daqp" and direct
    if direct_daqp:  # daqp's bound vectors come with the check, in one compiled call; they count as solving
        start = time.perf_counter()
        defect, upper, lower = daqp_problem(qp.P, qp.c, qp.G, qp.h, qp.lb, qp.ub, _DAQP_INF)
    else:
        defect = qp_defect(qp.P, qp.c, qp.G, qp.h, qp.lb, qp.ub)
        start = time.perf_counter()
    if defect == 1:
        return QPSolution("non_finite", None, 0.0, "the QP holds NaN or an infinite cost or row")
    if defect > 1:
        j = defect - 2
        return QPSolution("infeasible", None, 0.0, f"joint {j}: bounds {qp.lb[j]:.6g} > {qp.ub[j]:.6g}")
    has_rows = qp.G.shape[0] > 0
    try:
        if direct_daqp:
            x = _solve_daqp(qp, upper, lower)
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
    clamped, excess, finite = clamp_and_excess(x, qp.lb, qp.ub, qp.G, qp.h)  # the solver's bound tolerance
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


def _solve_daqp(qp: QP, upper: np.ndarray, lower: np.ndarray) -> np.ndarray | None:
    """``daqp.solve`` on ``qp`` as qpsolvers' daqp backend calls it: the bounds as its first ``n`` simple
    constraints, the rows of ``G`` after them (all inequalities; ``upper, lower`` from :func:`daqp_problem`).
    ``None`` when daqp finds no solution."""
    x, _, exitflag, _ = daqp.solve(qp.P, qp.c, qp.G, upper, lower, np.zeros(upper.shape[0], dtype=_C_INT))
    return x if exitflag > 0 else None


@kernel
def qp_defect(P: np.ndarray, c: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> int:
    """0 for a well-formed QP; 1 when the cost or a row is not finite or a bound is NaN; 2 + j when joint ``j``
    has ``lb > ub`` (infeasible)."""
    for a in (P.ravel(), c, G.ravel(), h):
        for v in a:
            if not math.isfinite(v):
                return 1
    for j in range(lb.shape[0]):
        if lb[j] != lb[j] or ub[j] != ub[j]:
            return 1
    for j in range(lb.shape[0]):
        if lb[j] > ub[j]:
            return 2 + j
    return 0


@kernel
def daqp_problem(
    P: np.ndarray, c: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray, inf: float
) -> tuple[int, np.ndarray, np.ndarray]:
    """:func:`qp_defect`, and daqp's ``bupper, blower``: the bounds (``+-inf`` as ``+-inf``) as its first ``n``
    simple constraints, then the rows of ``G x <= h`` (no lower side)."""
    n, m = lb.shape[0], h.shape[0]
    upper = np.empty(n + m)
    lower = np.empty(n + m)
    for j in range(n):
        upper[j] = min(ub[j], inf)
        lower[j] = max(lb[j], -inf)
    for r in range(m):
        upper[n + r] = h[r]
        lower[n + r] = -inf
    return qp_defect(P, c, G, h, lb, ub), upper, lower


@kernel
def clamp_and_excess(
    x: np.ndarray, lb: np.ndarray, ub: np.ndarray, G: np.ndarray, h: np.ndarray
) -> tuple[np.ndarray, float, bool]:
    """``x`` clamped into ``[lb, ub]``, the largest ``(G x - h)_r`` there (``-inf`` without rows), and whether
    every entry of ``x`` was finite (when not, the other two mean nothing)."""
    for v in x:
        if not math.isfinite(v):
            return x, np.inf, False
    out = np.minimum(np.maximum(x, lb), ub)
    excess = -np.inf
    for r in range(G.shape[0]):
        v = -h[r]
        for i in range(out.shape[0]):
            v += G[r, i] * out[i]
        excess = max(excess, v)
    return out, excess, True
