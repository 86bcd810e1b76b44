"""Clearance between the robot's capsules and the table half-space.

For each (capsule end, table) pair inside the influence distance (pairs of kind ``"table"``): each capsule
meets the table through the spheres at its two ends (see :class:`~ippo_ctrl.robot.collision.PairInfo`), each
end's distance is smooth, and each has its own rows. The table is the half-space ``{p : n_t^T p <= c}``;
Coal's normal ``n = -n_t`` points from the capsule into it and the table does not move: the damper and lead
rows of :mod:`~ippo_ctrl.safety.constraints.pairs` with ``g = n^T J_p`` (``J_p`` the witness point's
Jacobian) and ``v_b = 0``.
"""

LABEL = "table"
#: The other witness point moves with the arm (its Jacobian is subtracted from the closing rate).
OTHER_ON_ARM = False
#: The other shape has a velocity of its own (``n^T v_b`` shifts the bound).
OTHER_MOVES = False
