"""The safety constraints, one module each: the rows' maths in its docstring and the compiled kernel the filter
runs, beside its ``LABEL``.

Joint limits (a box ``lo <= x <= hi`` on the next joint velocity, ``bounds(state, params, lo, hi)``, see
:mod:`ippo_ctrl.safety.constraint`): :mod:`.position`, :mod:`.velocity`, :mod:`.acceleration`, :mod:`.jerk`,
and :mod:`.position_lead` (which yields to the others). Pair constraints (the damper rows of :mod:`.pairs`
for the collision pairs of one kind, ``rows(...)``): :mod:`.obstacle`, :mod:`.table`, :mod:`.self_collision`.
:class:`~ippo_ctrl.safety.filter.SafetyFilter` composes them (``JOINT_LIMITS``, ``PAIR_CONSTRAINTS``).
"""
