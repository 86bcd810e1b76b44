"""Only the safety layer: a command stream of your own made safe by the Shield, on the UR5e and the Panda.

    python examples/02_shield.py

Two streams of joint velocities, each through :class:`ippo_ctrl.Shield` on an ideal robot (the robot follows
every command exactly; on a real arm ``q, qd`` come from its encoders):

* ``random``: uniform noise up to twice each joint's speed limit, a new value every cycle (a broken policy);
* ``teleop``: a smooth sweep of the joints, as a joystick would give, that drops out (NaN) for 20 ms every
  second and drives the arm at an obstacle beside it.

It prints, per robot and stream, how often each constraint limited the command and the smallest clearance.
"""

from __future__ import annotations

import numpy as np

from ippo_ctrl import ControllerConfig, RobotModel, RobotState, SafetyConfig, Shield, Sphere


def teleop(robot: RobotModel, k: int, dt: float) -> np.ndarray:
    """A joystick's sweep [rad/s]: 40 % of each joint's speed limit, a different phase per joint."""
    t = k * dt
    v = 0.4 * robot.limits.velocity * np.sin(0.8 * t + np.arange(robot.nq))
    if t % 1.0 < 0.02:  # the device drops out
        v[0] = np.nan
    return v


def stream(robot: RobotModel, rate_hz: float, kind: str, seconds: float = 4.0, seed: int = 0) -> dict[str, object]:
    """Run ``kind`` ("random" or "teleop") through a Shield for ``seconds``; what limited it, and the clearance."""
    shield = Shield(robot, ControllerConfig(control_rate_hz=rate_hz, safety=SafetyConfig(dt_s=1.0 / rate_hz)))
    q, qd = robot.home.copy(), np.zeros(robot.nq)
    tcp = robot.tcp_position(q)
    shield.set_obstacles([Sphere(tcp + np.array([0.0, -0.15, -0.05]), 0.05)])
    rng = np.random.default_rng(seed)
    counts: dict[str, int] = {}
    clearance = np.inf
    dt = 1.0 / rate_hz
    for k in range(int(seconds * rate_hz)):
        noise = rng.uniform(-2.0, 2.0, robot.nq) * robot.limits.velocity
        wanted = noise if kind == "random" else teleop(robot, k, dt)
        out = shield.step(RobotState(q, qd, k * dt), velocity=wanted)
        q, qd = out.command.q, out.command.qd
        for item in out.limited:
            key = "command not finite" if item.startswith("command:") else item
            counts[key] = counts.get(key, 0) + 1
        clearance = min(clearance, out.command.diagnostics.min_clearance_m)
    return {"limited": counts, "min_clearance_m": clearance}


def main(seconds: float = 4.0) -> dict[str, dict[str, object]]:
    results = {}
    for name, rate in (("ur5e", 500.0), ("panda", 1000.0)):
        try:
            robot = RobotModel.from_name(name)
        except Exception as exc:  # the Panda needs the panda extra
            print(f"{name}: skipped ({exc})")
            continue
        for kind in ("random", "teleop"):
            r = results[f"{name} {kind}"] = stream(robot, rate, kind, seconds)
            print(f"{name:6s} {kind:7s} clearance >= {r['min_clearance_m']:.3f} m; limited (cycles): {r['limited']}")
    return results


if __name__ == "__main__":
    main()
