"""Use the Controller from your own loop: the shipped obstacle policy, hybrid mode, an ideal robot.

    python examples/01_controller_loop.py

Each call to ``step`` is one 2 ms control cycle. Here the "robot" follows every command exactly; on a real arm
``q, qd`` come from its encoders and the command goes to its position interface (servoJ on a UR).
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl import Controller, ControllerConfig, Policy, RobotState, Sphere
from ippo_ctrl.scene.sampling import START_Q


def main(cycles: int = 1500) -> float:
    controller = Controller(Policy.from_pretrained("ur5e_reach_obstacles"), config=ControllerConfig(mode="hybrid"))
    target = np.array([0.45, -0.45, 0.35])
    controller.set_target(target)
    controller.set_obstacles([Sphere([0.30, -0.30, 0.30], 0.025)])
    q, qd = np.array(START_Q), np.zeros(6)
    for k in range(cycles):  # 1500 cycles = 3 s at 500 Hz
        cmd = controller.step(RobotState(q, qd, k * 0.002))
        q, qd = cmd.q, cmd.qd  # the ideal robot
    error = float(np.linalg.norm(controller.robot.tcp_position(q) - target))
    print(f"status {cmd.status}, TCP error {error * 1000:.4f} mm, clearance {cmd.diagnostics.min_clearance_m:.3f} m")
    return error


if __name__ == "__main__":
    main()
