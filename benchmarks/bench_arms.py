"""The model-only controller (``ControllerConfig(mode="model")``, no policy) on any arm: seeded sphere scenes.

Each scene is a target and three obstacle spheres (0.05 m diameter) drawn by the paper's sampler
(:class:`~ippo_ctrl.scene.sampling.SceneSampler`: obstacles between the arm and the target) in a workspace sized
to the arm, from the arm's home pose (``RobotModel.home``). The arm is an ideal kinematic robot (the measured
state is the command): a Panda has no physics model here, and the figure measured is the controller's. A
scene ends after ``--seconds`` or once the arm has rested within 1 mm of the target for 0.5 s. Per robot:

* ``within_1mm``: the share of scenes whose final TCP error is below 1 mm (the target: 99 %), and the errors;
* ``contacts``: scenes in which any capsule touched an obstacle, the table or the arm itself (a signed distance
  below zero from Coal's exact distances, every cycle);
* the statuses, the time to reach, and ``Controller.step``'s median and p99 [us].

Writes ``benchmarks/results/arms.json``.

    python benchmarks/bench_arms.py --robot panda ur5e --scenes 100
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from _report import code_state, machine
from tqdm import tqdm

from ippo_ctrl.control import Controller, ControllerConfig, RobotState
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import SafetyConfig
from ippo_ctrl.scene.sampling import SceneSampler, Workspace

RESULTS = Path(__file__).resolve().parent / "results"
#: Each arm's control rate [Hz] and target workspace (radii from the base [m]): the paper's for the UR5e, the
#: same share of the Panda's 0.855 m reach for it.
ARMS = {
    "ur5e": (500.0, Workspace()),
    "panda": (1000.0, Workspace(r_min=0.35, r_max=0.75)),
}
#: The seeds of the scenes (held out: no test uses them).
SEED_BASE = 710_000


def run_scene(controller: Controller, robot: RobotModel, scene, seconds: float) -> dict[str, object]:
    """One reach from the home pose; returns its figures."""
    controller.reset()
    controller.set_target(scene.target)
    controller.set_obstacles(scene.obstacles)
    check = CollisionModel(robot, scene.obstacles)
    dt = controller.dt_s
    q, qd = robot.home.copy(), np.zeros(robot.nq)
    statuses: dict[str, int] = {}
    step_s: list[float] = []
    nearest, settled, reached_s = np.inf, 0, None
    for k in range(int(seconds / dt)):
        start = time.perf_counter()
        out = controller.step(RobotState(q, qd, k * dt))
        step_s.append(time.perf_counter() - start)
        q, qd = out.q, out.qd
        statuses[out.status] = statuses.get(out.status, 0) + 1
        nearest = min(nearest, check.min_distance(q))
        error = float(np.linalg.norm(robot.tcp_position(q) - scene.target))
        if error < 1e-3:
            reached_s = k * dt if reached_s is None else reached_s
            settled += 1
            if settled * dt >= 0.5 and not np.any(np.abs(qd) > 1e-6):
                break
        else:
            settled, reached_s = 0, None
    return {
        "final_error_mm": error * 1e3,
        "min_distance_m": float(nearest),
        "contact": bool(nearest < 0.0),
        "reached_s": reached_s,
        "statuses": statuses,
        "step_s": step_s,
    }


def run_robot(name: str, scenes: int, seconds: float, progress: bool) -> dict[str, object]:
    rate, workspace = ARMS[name]
    robot = RobotModel.from_name(name)
    config = ControllerConfig(mode="model", control_rate_hz=rate, safety=SafetyConfig(dt_s=1.0 / rate))
    controller = Controller(None, robot, config)
    controller.warm_up()
    sampler = SceneSampler(robot, n_obstacles=3, workspace=workspace, q_start=robot.home)
    rows, steps = [], []
    for i in tqdm(range(scenes), desc=name, disable=not progress):
        scene = sampler.sample(np.random.default_rng(SEED_BASE + i))
        row = run_scene(controller, robot, scene, seconds)
        steps += row.pop("step_s")
        rows.append({"seed": SEED_BASE + i, **row})
    errors = np.array([r["final_error_mm"] for r in rows])
    reached = [r["reached_s"] for r in rows if r["reached_s"] is not None]
    statuses: dict[str, int] = {}
    for r in rows:
        for k, v in r["statuses"].items():
            statuses[k] = statuses.get(k, 0) + v
    step_us = np.array(steps) * 1e6
    return {
        "control_rate_hz": rate,
        "workspace": {"r_min": workspace.r_min, "r_max": workspace.r_max, "z_min": workspace.z_min},
        "scenes": scenes,
        "within_1mm_percent": float(100.0 * np.mean(errors < 1.0)),
        "final_error_mm": {"median": float(np.median(errors)), "max": float(errors.max())},
        "contacts": int(sum(r["contact"] for r in rows)),
        "reach_time_s_median": float(np.median(reached)) if reached else None,
        "statuses": statuses,
        "step_us": {"median": float(np.median(step_us)), "p99": float(np.percentile(step_us, 99))},
        "misses": [r for r in rows if r["final_error_mm"] >= 1.0 or r["contact"]],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robot", nargs="+", default=["panda", "ur5e"], choices=sorted(ARMS))
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=RESULTS / "arms.json")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    started = time.time()
    results = {name: run_robot(name, args.scenes, args.seconds, not args.no_progress) for name in args.robot}
    report = {
        "benchmark": "model-only controller on seeded sphere scenes, ideal kinematic robot",
        "command": f"python benchmarks/bench_arms.py --robot {' '.join(args.robot)} --scenes {args.scenes}",
        "code": code_state(),
        "machine": machine(),
        "wall_time_s": time.time() - started,
        "target": {"within_1mm_percent": 99.0, "contacts": 0},
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for name, r in results.items():
        print(
            f"{name}: {r['within_1mm_percent']:.0f} % within 1 mm, {r['contacts']} contacts, "
            f"step median {r['step_us']['median']:.0f} us, p99 {r['step_us']['p99']:.0f} us"
        )


if __name__ == "__main__":
    main()
