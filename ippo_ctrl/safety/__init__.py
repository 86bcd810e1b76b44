"""The safety layer: one constraint per module (:mod:`ippo_ctrl.safety.constraints`), the QP and the filter.

It imports neither a simulator nor the learner: it holds for any policy.
"""

from ippo_ctrl.safety.constraint import (
    Constraint,
    JointLimitParams,
    MotionState,
    approach_bound,
    box,
    braking_speed,
)
from ippo_ctrl.safety.constraints.pairs import CLEARANCE_BUFFER_M, DamperParams
from ippo_ctrl.safety.filter import (
    JOINT_LIMITS,
    PAIR_CONSTRAINTS,
    FilterResult,
    SafetyConfig,
    SafetyFilter,
    Stack,
)
from ippo_ctrl.safety.qp import QP, SOLVERS, QPSolution, TaskTerm, build_qp, solve_qp, with_slack

__all__ = [
    "CLEARANCE_BUFFER_M",
    "JOINT_LIMITS",
    "PAIR_CONSTRAINTS",
    "QP",
    "SOLVERS",
    "Constraint",
    "DamperParams",
    "FilterResult",
    "JointLimitParams",
    "MotionState",
    "QPSolution",
    "SafetyConfig",
    "SafetyFilter",
    "Stack",
    "TaskTerm",
    "approach_bound",
    "box",
    "braking_speed",
    "build_qp",
    "solve_qp",
    "with_slack",
]
