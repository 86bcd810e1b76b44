"""Self-collision between the wrist/tool capsules and the base, shoulder and upper arm.

For each self-collision pair inside the influence distance (pairs of kind ``"self"``) both witness points
move: ``d' = n^T (J_b - J_a) x`` with ``J_a`` the Jacobian of the wrist-side point and ``J_b`` that of the
other capsule's point: the damper and lead rows of :mod:`~ippo_ctrl.safety.constraints.pairs` with
``g = n^T (J_a - J_b)`` and ``v_b = 0``. The witness points can jump only where the two segments pass
parallel, so each pair keeps one set of rows.
"""

LABEL = "self"
#: The other witness point moves with the arm (its Jacobian is subtracted from the closing rate).
OTHER_ON_ARM = True
#: The other shape has a velocity of its own (``n^T v_b`` shifts the bound).
OTHER_MOVES = False
