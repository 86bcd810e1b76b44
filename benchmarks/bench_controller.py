"""Time ``Controller.step`` with three obstacles and the safety filter active, and compare the QP solvers.

Four scenes, each ``--cycles`` control cycles from the start pose, on one core, each controller warmed up
(:meth:`Controller.warm_up`) first:

* ``adversarial``: a stand-in policy that drives the TCP straight into an obstacle at full speed, so the
  filter limits most cycles (the latency that matters);
* ``random MLP``: a random 2 x 256 actor (the deployable ``Policy``'s size) among three obstacles;
* the shipped policies on their own robot, ``ur5e_2f140`` (``Controller.from_pretrained(name)``):
  ``ur5e_reach_obstacles`` among the three obstacles (37 observation values, its clearance layer's obstacle
  rows applied by the controller), and ``ur5e_reach`` (16 values) on its own obstacle-free task and among the
  three obstacles, which it does not see (the filter limits nearly every cycle, as in ``adversarial``); and
  ``ur5e_reach_obstacles`` among the three obstacles moving at 0.1 m/s (handed over before every step).

The three obstacles and the target sit at the same offsets from each robot's TCP. ``statuses`` counts the
cycles by status; ``step_running`` times only the ``ok`` and ``limited`` cycles (a controlled stop's cycles
are cheaper: no policy, no QP), so that a run that ends in a stop cannot flatter the figures. The policy's
work is reported apart (running cycles only): ``step_with_query_stage`` (the ``QUERY_STAGES`` cycles before a
new policy action takes effect, which run its observation, network and clearance layer, one each),
``step_with_policy_query`` (the cycles in which it takes effect: a new Ruckig target) and
``step_without_policy_query`` (the rest); ``step`` and ``step_running`` include them all.

Every QP the filter solved in the adversarial scene is then solved again by each qpsolvers backend
(``daqp``, ``osqp``, ``proxqp``): time (median, p99), failures, and distance to the default's solution.
Writes ``benchmarks/results/controller.json``. With ``--robot panda`` it times instead, side by side with the
UR5e in the same run, the model-only controller (``mode="model"``, no policy) among the three obstacles and
:class:`~ippo_ctrl.control.Shield` on velocity commands that drive the TCP into one, each robot at its own rate
(the Panda at 1 kHz), and writes ``benchmarks/results/controller_robots.json``.

The load average is recorded, and so is the host's speed on two
fixed workloads (``calibration``: a pure-Python loop and one Coal distance pass over every pair of the
scene): this machine's speed changes by up to 2x from day to day, so compare only numbers measured in one
run, and numbers from different days only together with their calibration.

    python benchmarks/bench_controller.py
    python benchmarks/bench_controller.py --robot panda
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

import ippo_ctrl.safety.filter as filter_module
from ippo_ctrl.control import Controller, ControllerConfig, RobotState, Shield
from ippo_ctrl.control.controller import QUERY_STAGES
from ippo_ctrl.policy import folder
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import SOLVERS, SafetyConfig, solve_qp
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Sphere

RESULTS = Path(__file__).resolve().parent / "results"
Q0 = np.array(START_Q)
#: Each robot's own control rate [Hz] (``--robot``): the UR e-Series servo rate, the Panda's 1 kHz.
RATES = {"panda": 1000.0}
#: The shipped policies timed on their own robots, and whether among the three obstacles.
SHIPPED = (("ur5e_reach_obstacles", True), ("ur5e_reach", False), ("ur5e_reach", True))


def random_policy(folder: Path, seed: int, hidden: int = 256) -> Policy:
    """A deployable policy with random weights (19 observations, 6 actions), saved and loaded back."""
    return Policy.load(Policy.random(19, (hidden, hidden), seed=seed).save(folder))


class SeekingPolicy(Policy):
    """Drives the TCP into ``goal`` at full speed (saturated delta actions): the filter has to act."""

    robot: RobotModel
    goal: np.ndarray

    def act(self, obs: object) -> np.ndarray:
        q = np.asarray(obs, dtype=float)[:6]
        J = self.robot.frame_jacobian(q, self.robot.tcp_frame)[:3]
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), self.goal - self.robot.tcp_position(q))
        return np.clip(dq / max(float(np.max(np.abs(dq))), 1e-9), -1.0, 1.0)


def percentiles(values_s: list[float]) -> dict[str, float]:
    v = np.asarray(values_s) * 1e6
    if v.size == 0:
        return {"n": 0}
    return {
        "n": int(v.size),
        "median_us": float(np.median(v)),
        "p99_us": float(np.percentile(v, 99)),
        "max_us": float(v.max()),
    }


def run(controller: Controller, cycles: int, moving: list[Sphere] | None = None) -> dict[str, object]:
    """Time ``cycles`` steps from the robot's start pose at the controller's rate; ``moving``: spheres that move
    at their velocities, handed to the controller before every step (set_obstacles is outside the timed call)."""
    controller.warm_up()
    robot, dt = controller.robot, controller.dt_s
    q, qd = robot.home.copy(), np.zeros(robot.nq)
    step_s, solve_s, statuses, queried, running = [], [], {}, [], []
    clearance = np.inf
    for k in range(cycles):
        if moving is not None:
            controller.set_obstacles([o.moved_to(o.center + o.velocity * (k * dt)) for o in moving])
        start = time.perf_counter()
        cmd = controller.step(RobotState(q, qd, k * dt))
        step_s.append(time.perf_counter() - start)
        queried.append(cmd.diagnostics.policy_queried)
        running.append(cmd.status in ("ok", "limited"))  # a stopping or stopped cycle skips the policy and the QP
        if cmd.diagnostics.solve_time_s > 0:
            solve_s.append(cmd.diagnostics.solve_time_s)
        statuses[cmd.status] = statuses.get(cmd.status, 0) + 1
        clearance = min(clearance, cmd.diagnostics.min_clearance_m)
        q, qd = cmd.q, cmd.qd
    # The QUERY_STAGES cycles before a new policy action takes effect run its query, one piece each.
    staged = [any(queried[k + 1 : k + 1 + QUERY_STAGES]) for k in range(cycles)]
    kinds = ["query" if a else "stage" if b else "other" for a, b in zip(queried, staged, strict=True)]

    def of_kind(kind: str) -> dict[str, float]:
        return percentiles([t for t, k, r in zip(step_s, kinds, running, strict=True) if k == kind and r])

    return {
        "step": percentiles(step_s),
        "step_running": percentiles([t for t, r in zip(step_s, running, strict=True) if r]),
        "step_with_policy_query": of_kind("query"),
        "step_with_query_stage": of_kind("stage"),
        "step_without_policy_query": of_kind("other"),
        "qp_solve": percentiles(solve_s),
        "statuses": statuses,
        "min_clearance_m": float(clearance),
    }


def scene(robot: RobotModel) -> tuple[list[Sphere], np.ndarray]:
    """Three obstacles around the path to the target, at fixed offsets from ``robot``'s TCP at the start [m]."""
    tcp = robot.tcp_position(robot.home)
    obstacles = [
        Sphere(tcp + np.array([0.15, 0.05, 0.0]), 0.04),
        Sphere(tcp + np.array([-0.25, 0.1, 0.1]), 0.03),
        Sphere(tcp + np.array([0.05, 0.3, 0.15]), 0.03),
    ]
    return obstacles, tcp + np.array([0.3, 0.1, 0.0])


def calibration(collision: CollisionModel, repeats: int = 7) -> dict[str, float]:
    """The host's speed today: medians of a fixed pure-Python loop and of one Coal distance pass."""
    loop_s, coal_s = [], []
    q = Q0.copy()
    for _ in range(repeats):
        start = time.perf_counter()
        total = 0
        for i in range(1_000_000):
            total += i
        loop_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        for _ in range(1000):
            collision.min_distance(q)
        coal_s.append((time.perf_counter() - start) / 1000)
    return {
        "python_loop_1e6_ms": float(np.median(loop_s)) * 1e3,
        "coal_min_distance_us": float(np.median(coal_s)) * 1e6,
    }


def compare_solvers(problems: list) -> dict[str, dict[str, float]]:
    reference = [solve_qp(p, "daqp").x for p in problems]
    table = {}
    # The default daqp is called directly; "daqp via qpsolvers" is the same solver through qpsolvers' API.
    for name, solver, direct in [(s, s, True) for s in SOLVERS] + [("daqp via qpsolvers", "daqp", False)]:
        times, failures, deviation = [], 0, 0.0
        for p, ref in zip(problems, reference, strict=True):
            sol = solve_qp(p, solver, direct=direct)
            times.append(sol.solve_time_s)
            if sol.status != "optimal" or sol.x is None:
                failures += 1
            elif ref is not None:
                deviation = max(deviation, float(np.max(np.abs(sol.x - ref))))
        table[name] = {**percentiles(times), "failures": failures, "max_abs_diff_to_daqp": deviation}
    return table


def machine(collision: CollisionModel) -> dict[str, object]:
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_average_1_5_15": list(os.getloadavg()),
        "cpus": os.cpu_count(),
        "calibration": calibration(collision),
    }


class Seeker:
    """A stream of joint velocities at full speed that drive the TCP straight at ``goal`` (the shield's
    adversary in ``--robot``'s run)."""

    def __init__(self, robot: RobotModel, goal: np.ndarray) -> None:
        self.robot, self.goal = robot, goal

    def __call__(self, q: np.ndarray) -> np.ndarray:
        robot = self.robot
        jac = robot.frame_jacobian(q, robot.tcp_frame)[:3]
        qd = np.linalg.pinv(jac) @ (self.goal - robot.tcp_position(q))
        return qd / max(float(np.max(np.abs(qd) / robot.limits.velocity)), 1e-9)


def run_shield(robot: RobotModel, config: ControllerConfig, cycles: int) -> dict[str, object]:
    """Time ``Shield.step`` for ``cycles`` cycles of :class:`Seeker` commands into the first obstacle."""
    obstacles, _ = scene(robot)
    shield = Shield(robot, config)
    shield.set_obstacles(obstacles)
    shield.controller.warm_up()
    seeker, dt = Seeker(robot, obstacles[0].center), 1.0 / config.control_rate_hz
    q, qd = robot.home.copy(), np.zeros(robot.nq)
    step_s, statuses, clearance = [], {}, np.inf
    for k in range(cycles):
        velocity = seeker(q)  # the caller's work, outside the timed call
        start = time.perf_counter()
        out = shield.step(RobotState(q, qd, k * dt), velocity=velocity)
        step_s.append(time.perf_counter() - start)
        statuses[out.command.status] = statuses.get(out.command.status, 0) + 1
        clearance = min(clearance, out.command.diagnostics.min_clearance_m)
        q, qd = out.command.q, out.command.qd
    return {"step": percentiles(step_s), "statuses": statuses, "min_clearance_m": float(clearance)}


def compare_robots(names: list[str], cycles: int, out: Path) -> None:
    """``--robot``: the model-only controller (``mode="model"``) and the shield on each robot at its own rate,
    the UR5e beside it, in one run."""
    results = {}
    collision = None
    for name in names:
        robot = RobotModel.from_name(name)
        rate = RATES.get(name, 500.0)
        config = ControllerConfig(mode="model", control_rate_hz=rate, safety=SafetyConfig(dt_s=1.0 / rate))
        obstacles, target = scene(robot)
        c = Controller(None, robot, config)
        c.set_target(target)
        c.set_obstacles(obstacles)
        results[f"{name} model mode at {rate:g} Hz, among the 3 obstacles"] = run(c, cycles)
        shield_key = f"{name} shield at {rate:g} Hz, velocities driving into an obstacle"
        results[shield_key] = run_shield(robot, config, cycles)
        collision = collision or CollisionModel(robot, obstacles)
    report = {
        "benchmark": "Controller.step (model mode) and Shield.step on several arms, each at its own rate",
        "command": f"python benchmarks/bench_controller.py --robot {' '.join(n for n in names if n != 'ur5e')}",
        "machine": machine(collision),
        "cycles": cycles,
        "target": {"panda_step_p99_us": 500},
        "results": results,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cycles", type=int, default=10000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument(
        "--robot", nargs="+", default=None, help="time model mode and the shield on these robots (and the UR5e)"
    )
    args = parser.parse_args()
    if args.robot:
        names = ["ur5e", *[n for n in args.robot if n != "ur5e"]]
        compare_robots(names, args.cycles, args.out or RESULTS / "controller_robots.json")
        return
    args.out = args.out or RESULTS / "controller.json"

    robot = RobotModel.from_name("ur5e")
    obstacles, target = scene(robot)
    recorded: list = []
    original = filter_module.solve_qp

    def recording(qp, solver="daqp", initvals=None):
        recorded.append(qp)
        return original(qp, solver, initvals)

    with tempfile.TemporaryDirectory() as tmp:
        base = random_policy(Path(tmp) / "mlp", args.seed)
        seeker = SeekingPolicy(folder.read(Path(tmp) / "mlp")[0], base.meta)
        seeker.robot, seeker.goal = robot, obstacles[0].center.copy()
        results = {}
        filter_module.solve_qp = recording
        try:
            c = Controller(seeker, robot)
            c.set_target(target)
            c.set_obstacles(obstacles)
            results["adversarial (policy drives into an obstacle)"] = run(c, args.cycles)
        finally:
            filter_module.solve_qp = original
        c = Controller(base, RobotModel.from_name("ur5e"))
        c.set_target(target)
        c.set_obstacles(obstacles)
        results["random MLP 2 x 256"] = run(c, args.cycles)
    for name, with_obstacles in SHIPPED:
        c = Controller.from_pretrained(name)
        shipped_obstacles, shipped_target = scene(c.robot)
        c.set_target(shipped_target)
        c.set_obstacles(shipped_obstacles if with_obstacles else [])
        where = "among the 3 obstacles" if with_obstacles else "without obstacles"
        results[f"{name} on {c.policy.spec.observation.robot}, {where}"] = run(c, args.cycles)
    # The obstacle policy among the same three obstacles, each drifting at 0.1 m/s (the filter's moving-obstacle
    # rows: both velocities, the protective separation, the widened influence distance).
    c = Controller.from_pretrained("ur5e_reach_obstacles")
    shipped_obstacles, shipped_target = scene(c.robot)
    c.set_target(shipped_target)
    drift = [np.array([0.0, -0.1, 0.0]), np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, -0.1])]
    moving = [Sphere(o.center, o.radius, v) for o, v in zip(shipped_obstacles, drift, strict=True)]
    results["ur5e_reach_obstacles on ur5e_2f140, among the 3 obstacles moving at 0.1 m/s"] = run(c, args.cycles, moving)

    report = {
        "benchmark": "Controller.step latency with 3 obstacles; QP solver comparison",
        "command": "python benchmarks/bench_controller.py",
        "machine": machine(CollisionModel(robot, obstacles)),
        "cycles": args.cycles,
        "target": {"step_median_us": 150, "step_p99_us": 400, "qp_p99_us": 100},
        "default_solver": "daqp",
        "results": results,
        "solver_comparison": {"problems": len(recorded), "solvers": compare_solvers(recorded)},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
