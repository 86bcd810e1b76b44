"""The SafetyFilter: evaluates the constraints at the last command, stacks them, and solves the QP.

Each constraint is one module of :mod:`ippo_ctrl.safety.constraints` with a ``LABEL`` and a compiled kernel.
The filter composes two lists: :data:`JOINT_LIMITS` (boxes ``lo <= x <= hi``, intersected into the QP's
bounds ``lb, ub``) and :data:`PAIR_CONSTRAINTS` (damper rows ``G x <= h`` for the collision pairs of one kind
each). :meth:`SafetyFilter.stack` evaluates both (:class:`Stack`), :meth:`SafetyFilter.qp` makes the QP of a
stack (the cost is :func:`~ippo_ctrl.safety.qp.build_qp`'s), and :func:`~ippo_ctrl.safety.qp.solve_qp` solves
it. When ``x_ref`` already satisfies every row and there is no task term, the filter returns it unchanged
without solving (it is then the QP's exact optimum): that is what makes the filter minimally invasive.

Adding a constraint is a module and an entry in one of the lists (for a joint limit also its call in
:func:`joint_bounds`, which computes every joint limit in one compiled call: in the control loop each call
from Python into numba costs 1.5-2 us, about what the limits' arithmetic costs in all).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import compress
from typing import NamedTuple

import numpy as np
import qpsolvers

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot.collision import KINDS, CollisionModel, NearSet
from ippo_ctrl.robot.model import JointLimits, RobotModel
from ippo_ctrl.safety._jit import kernel
from ippo_ctrl.safety.constraint import Constraint, JointLimitParams, MotionState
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
from ippo_ctrl.safety.constraints.pairs import CLEARANCE_BUFFER_M, DamperParams
from ippo_ctrl.safety.constraints.pairs import rows as pair_rows
from ippo_ctrl.safety.evasion import (
    approach_shift,
    brake_travel,
    constant_jerk_velocities,
    next_distances,
    stopping_time_s,
    stops_in_time,
)
from ippo_ctrl.safety.qp import (
    FEASIBILITY_TOL,
    QP,
    SOLVER_OPTIONS,
    SOLVERS,
    QPSolution,
    TaskTerm,
    build_qp,
    solve_qp,
    with_slack,
)
from ippo_ctrl.safety.stack import RowLayout, Stack

__all__ = [
    "CLEARANCE_BUFFER_M",
    "FEASIBILITY_TOL",
    "QP",
    "SOLVERS",
    "SOLVER_OPTIONS",
    "FilterResult",
    "QPSolution",
    "SafetyConfig",
    "SafetyFilter",
    "Stack",
    "TaskTerm",
    "build_qp",
    "solve_qp",
    "with_slack",
]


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
        protective_reaction_s: The reaction time ``T_r`` of the protective separation from moving obstacles [s]
            (:mod:`ippo_ctrl.safety.constraints.pairs`): the time from an obstacle's move to the arm's braking
            (sensing, the obstacle's update, a cycle).
        approach_speed_m_s: The least speed [m/s] at which the protective separation assumes every obstacle
            approaches (ISO 13855: 1.6 m/s for a person); 0 trusts the obstacles' own velocities.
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
    protective_reaction_s: float = 0.02
    approach_speed_m_s: float = 0.0
    solver: str = "daqp"

    def __post_init__(self) -> None:
        for name in ("dt_s", "influence_m", "decel_fraction", "damper_time_s", "emergency_decel_fraction"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigurationError(f"SafetyConfig.{name} must be a positive finite number. Got: {value!r}")
        for name in (
            "obstacle_clearance_m",
            "table_clearance_m",
            "self_clearance_m",
            "position_margin_rad",
            "protective_reaction_s",
            "approach_speed_m_s",
        ):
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
        if self.solver != "daqp" and self.solver not in qpsolvers.available_solvers:
            raise ConfigurationError(
                f"SafetyConfig.solver {self.solver!r} is not installed (qpsolvers finds: "
                f"{', '.join(qpsolvers.available_solvers) or 'none'}); "
                "install the extra: pip install 'ippo-ctrl[solvers]'"
            )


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


#: A brake may be steered by a table or self pair this close to its clearance [m] (see ``SafetyFilter._fallback``).
STEER_RANGE_M = 0.05
#: The joint limits, in the order of the rows of :attr:`Stack.lo` / :attr:`Stack.hi` (:func:`joint_bounds`).
JOINT_LIMITS = (position, velocity, acceleration, jerk, position_lead)
#: The pair constraints, one per pair kind of :data:`~ippo_ctrl.robot.collision.KINDS` (their ``LABEL``).
PAIR_CONSTRAINTS = (obstacle, table, self_collision)


@kernel
def joint_bounds(
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    lower_m: np.ndarray,
    upper_m: np.ndarray,
    v_max: np.ndarray,
    a_max: np.ndarray,
    j_max: np.ndarray,
    dt_s: float,
    reaction_s: float,
    yields: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Row ``b`` of ``lo, hi`` (len(JOINT_LIMITS), nq): the bounds of ``JOINT_LIMITS[b]`` [rad/s], one call
    each in the list's order; and their :func:`intersect` ``lb, ub`` (nq,), ``yields[b]`` from the limits'
    ``YIELDS``. The other arguments are a :class:`MotionState` and the :class:`JointLimitParams`, flat (a tuple
    costs microseconds to pass into numba)."""
    state = MotionState(q, qd, qdd)
    params = JointLimitParams(lower_m, upper_m, v_max, a_max, j_max, dt_s, reaction_s)
    nb, n = yields.shape[0], q.shape[0]
    lo = np.full((nb, n), np.nan)  # a limit of the list without its call here leaves NaN: never admitted
    hi = np.full((nb, n), np.nan)
    position.bounds(state, params, lo[0], hi[0])
    velocity.bounds(state, params, lo[1], hi[1])
    acceleration.bounds(state, params, lo[2], hi[2])
    jerk.bounds(state, params, lo[3], hi[3])
    position_lead.bounds(state, params, lo[4], hi[4])
    lb = np.empty(n)
    ub = np.empty(n)
    intersect(lo, hi, yields, lb, ub)
    return lo, hi, lb, ub


@kernel
def intersect(lo: np.ndarray, hi: np.ndarray, yields: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> None:
    """The box ``lb <= x <= ub`` [rad/s] of the limits' bounds ``lo, hi`` (b, nq), into ``lb, ub`` (nq,).

    The limits that do not yield are intersected in order; each limit with ``yields[b]`` is then clamped into
    that intersection, in place (``hi[b] >= max lo``, ``lo[b] <= min hi``: it never empties the box), and
    intersected too.
    """
    nb, n = lo.shape
    for i in range(n):
        low, high, first = -np.inf, np.inf, True
        for b in range(nb):
            if yields[b]:
                continue
            if first:
                low, high, first = lo[b, i], hi[b, i], False
            else:
                low = max(low, lo[b, i])
                high = min(high, hi[b, i])
        for b in range(nb):
            if yields[b]:
                hi[b, i] = max(hi[b, i], low)
                lo[b, i] = min(lo[b, i], high)
                low = max(low, lo[b, i])
                high = min(high, hi[b, i])
        lb[i] = low
        ub[i] = high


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
        #: The time a jerk-limited profile needs to build up full deceleration, ``max a / j`` [s]: the braking
        #: bounds' reaction time and the lead rows' lead time.
        self.reaction_s = float(np.max(limits.acceleration / limits.jerk))
        dt, a, margin = config.dt_s, limits.acceleration, config.position_margin_rad
        #: The joint limits' parameters (:data:`JOINT_LIMITS`).
        self.joint_params = JointLimitParams(
            limits.lower + margin, limits.upper - margin, limits.velocity, a, limits.jerk, dt, self.reaction_s
        )
        self._yields = np.array([limit.YIELDS for limit in JOINT_LIMITS], dtype=np.bool_)
        self._bound_labels = tuple(limit.LABEL for limit in JOINT_LIMITS)
        #: The distance rows' shape: nominal, and with the emergency deceleration (``relaxed``).
        self._params = {
            False: DamperParams(dt, a, config.decel_fraction, self.reaction_s, config.damper_time_s, self.reaction_s),
            True: DamperParams(
                dt, a, config.emergency_decel_fraction, self.reaction_s, config.damper_time_s, self.reaction_s
            ),
        }
        self._rows_per_pair = self._params[False].rows_per_pair
        #: Per pair kind: the clearance [m].
        self._need = {
            obstacle.LABEL: config.obstacle_clearance_m,
            table.LABEL: config.table_clearance_m,
            self_collision.LABEL: config.self_clearance_m,
        }
        #: Per pair constraint: its label, kernel, and the distance its rows keep (CLEARANCE_BUFFER_M beyond the
        #: clearance) [m].
        self._pair_rows = tuple(
            (c.LABEL, c.OTHER_ON_ARM, c.OTHER_MOVES, self._need[c.LABEL] + CLEARANCE_BUFFER_M) for c in PAIR_CONSTRAINTS
        )
        self._largest_need = max(self._need.values())
        self._P = (1.0 + 1e-6) * np.eye(robot.nq)  # build_qp's cost for weight_ref = 1
        self._layouts: dict[tuple[tuple[str, tuple[int, int]], ...], RowLayout] = {}  # see _row_layout
        self._pair_tables()
        if sorted(c.LABEL for c in PAIR_CONSTRAINTS) != sorted(KINDS):  # every pair of the NearSet gets its rows
            raise ConfigurationError(f"PAIR_CONSTRAINTS must hold one constraint per pair kind {KINDS}")

    def _pair_tables(self) -> None:
        """Per pair of the collision model, its clearance (the pairs are fixed while the obstacle count is:
        ``CollisionModel.set_obstacles`` rebuilds them otherwise)."""
        pairs = self.collision.pairs
        self._pairs_seen = pairs
        self._pair_clearance = np.array([self._need[p.kind] for p in pairs])

    def stack(self, state: MotionState, relaxed: bool = False, near: tuple[float, NearSet] | None = None) -> Stack:
        """Every constraint at the command ``state`` (:class:`Stack`).

        ``relaxed`` uses the emergency deceleration for the distance rows; ``near`` reuses a
        :meth:`near_pairs` result (the Jacobians must still be those at ``state.q``).
        """
        nearest, pairs = near if near is not None else self.near_pairs(state)
        if self.collision.pairs is not self._pairs_seen:  # the obstacles were rebuilt (another count or radius)
            self._pair_tables()
        lim = self.joint_params
        lo, hi, lb, ub = joint_bounds(
            state.q, state.qd, state.qdd, lim.lower_m, lim.upper_m, lim.v_max, lim.a_max, lim.j_max, lim.dt_s,
            lim.reaction_s, self._yields,
        )  # fmt: skip
        k, nq = pairs.size, self.robot.nq
        if k:
            m = self._rows_per_pair * k
            G, h = np.empty((m, nq)), np.empty(m)
            p, qd = self._params[relaxed], state.qd
            protect_s = self.protection_time(qd)
            jac, support, velocity = self.robot.data.J, self.robot.frame_support, self.collision.obstacle_velocities
            for label, on_arm, moves, clearance in self._pair_rows:
                span = pairs.bounds.get(label)
                if span is not None:
                    pair_rows(
                        span[0], span[1], pairs.distance, pairs.normal, pairs.point_robot, pairs.point_other,
                        pairs.frame, pairs.other_frame, pairs.obstacle, velocity, clearance, jac, support, qd,
                        p.joint_accel, p.decel_fraction, p.reaction_s, p.damper_time_s, p.lead_s, p.dt_s, G, h,
                        on_arm, moves, protect_s, self.config.approach_speed_m_s,
                    )  # fmt: skip
            labels, row_group, lead, spans = self._row_layout(pairs.bounds)
            intrusion = self._intrusion(pairs, nearest)
        else:
            G, h, labels, row_group = np.empty((0, nq)), np.empty(0), (), np.empty(0, dtype=np.int64)
            spans, lead, intrusion = (), np.zeros(0, dtype=bool), ""
        return Stack(
            self._bound_labels, lo, hi, lb, ub, spans, G, h, labels, row_group, lead, nearest, intrusion, pairs
        )

    def protection_time(self, qd: np.ndarray) -> float:
        """``T_r + T_s`` [s] of the protective separation at joint velocity ``qd`` [rad/s]: the reaction time
        and the jerk-limited brake's stopping time ``max_i |qd_i| / a_i + max_i a_i / j_i``."""
        stopping = float(np.max(np.abs(qd) / self.limits.acceleration)) + self.reaction_s
        return self.config.protective_reaction_s + stopping

    def near_pairs(self, state: MotionState) -> tuple[float, NearSet]:
        """The pairs that get rows at the command ``state`` (with Jacobians at ``state.q``): those inside the
        influence distance, widened per pair by the distance the arm can close it in :meth:`protection_time`
        (``CollisionModel.pair_speeds``: so that a pair the arm closes fast gets its rows while the damper can
        still brake it; with ``decel_fraction`` 1/2 that distance is about what the damper needs at the pair's
        own deceleration), and for each moving obstacle by the distance it covers in that time."""
        collision, cfg = self.collision, self.config
        protect_s = self.protection_time(state.qd)
        arm_reach = collision.pair_speeds(state.qd) * protect_s if np.any(state.qd) else None
        reach = None
        if collision.obstacles_moving or cfg.approach_speed_m_s > 0:
            speed = np.sqrt(np.einsum("ij,ij->i", collision.obstacle_velocities, collision.obstacle_velocities))
            reach = protect_s * np.maximum(speed, cfg.approach_speed_m_s)
        return collision.near_set(state.q, cfg.influence_m, True, reach, arm_reach)

    def _row_layout(self, bounds: dict[str, tuple[int, int]]) -> RowLayout:
        """For the pairs of each kind at ``bounds`` (a NearSet's): per row, its label, the index of its
        constraint, whether it is a lead row (damper and lead row per pair, interleaved); and each kind's rows.
        Depends only on how many pairs each kind has, so each layout is built once and kept (callers must not
        write to it)."""
        key = tuple(bounds.items())
        layout = self._layouts.get(key)
        if layout is None:
            per = self._rows_per_pair
            spans = tuple((kind, slice(per * a, per * b)) for kind, (a, b) in key if b > a)
            counts = [span.stop - span.start for _, span in spans]
            labels = tuple(kind for (kind, _), count in zip(spans, counts, strict=True) for _ in range(count))
            row_group = np.repeat(np.arange(len(spans), dtype=np.int64), counts)
            lead = np.tile(np.array([False, True]), len(labels) // 2) if per == 2 else np.zeros(len(labels), bool)
            if len(self._layouts) > 4096:  # bounded: the counts per kind are small, but never grow without end
                self._layouts.clear()
            layout = self._layouts[key] = (labels, row_group, lead, spans)
        return layout

    def _intrusion(self, near: NearSet, nearest: float) -> str:
        """The first obstacle pair of ``near`` inside its clearance, described, or ''. ``nearest`` [m] is
        near_set's smallest distance, that of a pair of ``near`` (the nearest pair is inside the influence
        distance). A table or self pair inside its clearance is no intrusion: neither moves by itself, and its
        rows let the arm only move out (a start inside, or a brake that could not steer)."""
        if nearest >= self._largest_need:  # the common case
            return ""
        if not np.any(near.distance < self._pair_clearance[near.index]):
            return ""
        for kind in (obstacle.LABEL,):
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

    def _fallback(self, state: MotionState, st: Stack, x_ref: np.ndarray, spent_s: float) -> tuple[QPSolution, str]:
        """No velocity keeps every row of the relaxed stack ``st`` at the command ``state``: the evasive problem,
        with no task, and its label; ``"infeasible"`` when nothing qualifies (the caller stops).

        * ``"evading"`` (obstacles move): the obstacle rows soft (:func:`with_slack`, weighted far above the
          reference), the table and self rows and every joint limit hard: the arm gets as close to keeping each
          obstacle's protective separation as its limits allow. Taken only while it could still come to rest
          (:func:`~ippo_ctrl.safety.evasion.stopping_time_s` from the motion it would command, plus the
          protective reaction time) before an approaching obstacle reaches the clearance
          (:func:`~ippo_ctrl.safety.evasion.stops_in_time`): else it is at rest before the obstacle can reach
          it.
        * ``"slack"``: the table and self rows soft, the obstacle rows hard: the one-step QP's dead end of a pair
          whose closing rate grows with the configuration faster than the jerk limit lets the joints answer (a
          gripper turning toward the upper arm while it slides along the table misses its damper row by a
          fraction of a mm/s, far from its clearance).

        Either is taken only if every pair stays outside its clearance by a quarter of
        :data:`CLEARANCE_BUFFER_M` one cycle ahead (:func:`~ippo_ctrl.safety.evasion.next_distances`).
        """
        qp, cfg, near, nq = self.qp(st, x_ref), self.config, st.near, x_ref.shape[0]
        g = st.G[:: self._rows_per_pair]
        shift = approach_shift(near, self.collision.obstacle_velocities)
        need = self._pair_clearance[near.index] + CLEARANCE_BUFFER_M / 4
        on_obstacle = st.rows_of(obstacle.LABEL)
        why = "no motion keeps every obstacle's protective separation"
        for label, soft in (("evading", on_obstacle), ("slack", ~on_obstacle)):
            if not soft.any() or (label == "evading" and not self.collision.obstacles_moving):
                continue
            sol = solve_qp(with_slack(qp, rows=soft), cfg.solver)
            spent_s += sol.solve_time_s
            if sol.status != "optimal" or sol.x is None:
                continue
            x = sol.x[:nq]
            if np.any(next_distances(near, g, shift, x, cfg.dt_s) < need):
                why = "no motion keeps every pair outside its clearance"
                continue
            if label == "evading":
                # A brake the filter steers clear of the table or the arm itself changes its deceleration from
                # cycle to cycle (within the room of a constant-jerk cycle: see brake): where a table or self
                # pair lies within STEER_RANGE_M of its clearance, the stop is judged at half the jerk limit.
                start, stop = near.bounds.get(obstacle.LABEL, (0, 0))
                steerable = near.distance < self._pair_clearance[near.index] + STEER_RANGE_M
                steerable[start:stop] = False
                jerk = self.limits.jerk / (2 if np.any(steerable & np.any(g != 0.0, axis=1)) else 1)
                stop_s = stopping_time_s(x, (x - state.qd) / cfg.dt_s, self.limits.acceleration, jerk)
                stop_s += cfg.protective_reaction_s
                clearance = self._need[obstacle.LABEL] + CLEARANCE_BUFFER_M / 4
                if not (
                    stops_in_time(near, shift, g, x, stop_s, clearance, cfg.approach_speed_m_s)
                    and self._brake_keeps_clear(state, x, jerk, stop_s, clearance)
                ):
                    why = "no evasion could still stop before an obstacle arrives"
                    continue
            return sol._replace(solve_time_s=spent_s), label
        return QPSolution("infeasible", None, spent_s, why), ""

    def _brake_keeps_clear(
        self, state: MotionState, x: np.ndarray, jerk: np.ndarray, stop_s: float, clearance_m: float
    ) -> bool:
        """Whether the brake that would follow the command ``x`` [rad/s] keeps every obstacle outside
        ``clearance_m`` [m] where the arm passes halfway through it, where it turns back (a brake that came in
        too hard overshoots rest) and where it comes to rest (:func:`~ippo_ctrl.safety.evasion.brake_travel`),
        against each obstacle as it moves for the whole ``stop_s`` [s] (half of it for the halfway point: a
        brake whose speed falls from the start covers the first half of its way in less than half its time).
        With the arm held at one configuration, the distance between a convex capsule and a convex obstacle
        moving on a straight line is convex in time, so it stays above its tangent: the distance now less the
        time times the approach along today's normal there (:func:`~ippo_ctrl.safety.evasion.approach_shift`;
        at least ``approach_speed_m_s``) bounds it from below. This catches what the first-order check at the
        present configuration misses: an arm whose brake, still speeding up while its acceleration ramps down,
        turns its link toward the obstacle."""
        cfg, collision = self.config, self.collision
        dt = cfg.dt_s
        q1 = state.q + dt * x
        farthest, rest = brake_travel(x, (x - state.qd) / dt, self.limits.acceleration, jerk)
        velocities = collision.obstacle_velocities
        speed = float(np.sqrt(np.max(np.einsum("ij,ij->i", velocities, velocities), initial=0.0)))
        reach = clearance_m + max(speed, cfg.approach_speed_m_s) * stop_s + CLEARANCE_BUFFER_M
        # (the way, by when the arm is there [s]): a brake that slows down covers half its way in half its time
        samples = [(farthest / 2, stop_s / 2), (farthest, stop_s)]
        if np.any(farthest != rest):
            samples.append((rest, stop_s))
        for way, by_s in samples:
            q = np.clip(q1 + way, self.limits.lower, self.limits.upper)
            _, near = collision.near_set(q, reach)
            start, stop = near.bounds.get(obstacle.LABEL, (0, 0))
            if stop > start:
                approach = np.maximum(-approach_shift(near, velocities)[start:stop], cfg.approach_speed_m_s)
                if np.any(near.distance[start:stop] - approach * by_s < clearance_m):
                    return False
        return True

    def brake(self, state: MotionState, x_brake: np.ndarray) -> FilterResult:
        """The controlled stop's next velocity: closest to ``x_brake`` [rad/s] (the smoother's brake) with every
        limit and the table and self rows hard, each joint between rest and its brake velocity (steering never
        slows the stop nor turns a joint back); where that has no solution, the least miss of those rows
        (:func:`with_slack`), so that the brake goes no deeper into the table or the arm itself than its limits
        force. Among static obstacles their rows join them (a brake from a one-step dead end of the QP steers
        clear of a sphere as of the table); among moving ones they take no part: the arm comes to rest as fast
        as the smoother's brake allows and never moves to flee, since a stop is what an obstacle inside its
        protective separation leaves (ISO/TS 15066: at rest before it can reach the arm).
        Status ``"ok"`` (``x_brake`` keeps those rows: the caller
        keeps its brake as it is), ``"limited"`` (``active`` ends with ``"slack"`` when a row was missed), or a
        failed status: the caller then brakes along ``x_brake`` itself.
        """
        st = self.stack(state)
        static = ~st.rows_of(obstacle.LABEL)
        if not (self.collision.obstacles_moving or self.config.approach_speed_m_s > 0):
            static[:] = True  # nothing moves: the obstacles' rows are distance rows like the table's
        if st.admits(x_brake, static):
            return FilterResult("ok", x_brake, st.nearest, (), 0.0, intrusion=st.intrusion)
        # Each joint between rest and its brake velocity: steering never slows the stop, nor turns a joint back.
        lb, ub = np.maximum(st.lb, np.minimum(x_brake, 0.0)), np.minimum(st.ub, np.maximum(x_brake, 0.0))
        # ... and a cycle of constant jerk from the state's acceleration, as Ruckig's own cycles are, within the
        # jerk and acceleration limits (:func:`constant_jerk_velocities`): the caller hands its end acceleration
        # back to Ruckig, which then brakes on at the full jerk limit from where the steering left it.
        low, high = constant_jerk_velocities(state, self.limits, self.config.dt_s)
        lb, ub = np.maximum(lb, low), np.minimum(ub, high)
        if np.any(lb > ub):
            return FilterResult("infeasible", None, st.nearest, (), 0.0, "no room beside the brake", st.intrusion)
        qp = self.qp(st, x_brake)
        qp = qp._replace(G=qp.G[static], h=qp.h[static], lb=lb, ub=ub, labels=tuple(compress(qp.labels, static)))
        sol = solve_qp(qp, self.config.solver)
        missed = sol.status == "infeasible" and bool(static.any())
        if missed:
            sol = solve_qp(with_slack(qp), self.config.solver)
        if sol.status != "optimal" or sol.x is None:
            return FilterResult(sol.status, None, st.nearest, (), sol.solve_time_s, sol.message, st.intrusion)
        x = sol.x[: x_brake.shape[0]]
        missed = missed and float(np.max(qp.G @ x - qp.h)) > FEASIBILITY_TOL
        moving = not bool(static.all())
        active = tuple(a for a in st.active(x) if a != obstacle.LABEL or not moving) + (("slack",) if missed else ())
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
        near = self.near_pairs(state)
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
            if sol.status == "infeasible":
                sol, label = self._fallback(state, st, x_ref, sol.solve_time_s)
                extra = (label,) if label else ()
        if sol.status != "optimal" or sol.x is None:
            return FilterResult(sol.status, None, st.nearest, extra, sol.solve_time_s, sol.message, st.intrusion)
        x = sol.x[: x_ref.shape[0]]
        return FilterResult("limited", x, st.nearest, st.active(x) + extra, sol.solve_time_s, intrusion=st.intrusion)
