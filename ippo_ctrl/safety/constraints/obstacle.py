"""Clearance between the robot's capsules and obstacle spheres (which may move).

For each (capsule, obstacle) pair inside the influence distance (pairs of kind ``"obstacle"``), with ``d`` the
Coal surface distance [m], ``n`` the unit normal from the capsule toward the obstacle, ``J_p`` the Jacobian of
the capsule's witness point and ``v_o`` the obstacle's velocity [m/s], the distance changes at
``d' = n^T (v_o - J_p x)``: the damper and lead rows of :mod:`~ippo_ctrl.safety.constraints.pairs` with
``g = n^T J_p`` and ``v_b = v_o``. An obstacle moving toward the arm (``n^T v_o < 0``) makes the arm give way.
"""

LABEL = "obstacle"
#: The other witness point moves with the arm (its Jacobian is subtracted from the closing rate).
OTHER_ON_ARM = False
#: The other shape has a velocity of its own (``n^T v_b`` shifts the bound).
OTHER_MOVES = True
