"""Pose targets (issue 21): the share of seeded scenes whose TCP ends within 1 mm and 1 degree of a target pose.

Scenes: the evaluation seeds ``EVAL_SEED_BASE + k``, k = 0 .. ``--scenes`` - 1. Each keeps the three spheres
of ``scene_for_seed`` (the obstacle task's scene) and takes its target pose from a configuration of the arm
drawn from the seed (the start pose plus up to +-1 rad per joint, redrawn until it is 2.5 cm clear of the
spheres, 5 cm above the table and 3 cm from the arm itself (the base and shoulder, which no goal moves, keep
only the controller's clearance), and its TCP 0.3-0.9 m from the base): every target
is reachable, in position and orientation, and none is inside an obstacle. From the start pose on an ideal
robot (the state is the command) at 500 Hz for ``--duration`` seconds, in each mode of ``--modes``:

* ``model``: ``Controller(None, robot, ControllerConfig(mode="model"))``, the task term all the way;
* ``hybrid``: the shipped ``ur5e_reach_obstacles`` leads on position, the task term finishes the pose.

Reported per mode: the share within 1 mm and 1 degree (and within 1 mm alone, 1 degree alone) at the end and
at any cycle, the final errors' median and worst, the smallest clearance to the spheres (a separate
``CollisionModel``, every cycle) and the statuses. Writes ``--out`` (default ``benchmarks/results/poses.json``).

    python benchmarks/bench_poses.py --scenes 20     # a check
    python benchmarks/bench_poses.py                 # 200 scenes, both modes
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _report import code_state, load_average, machine, write_json  # benchmarks/_report.py, on sys.path
from tqdm import tqdm

from ippo_ctrl.control import Controller, ControllerConfig, RobotState
from ippo_ctrl.control.task import pose_errors
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.sim.closed_loop import scene_for_seed
from ippo_ctrl.training.rl.evaluate import EVAL_SEED_BASE

RESULTS = Path(__file__).resolve().parent / "results"
POLICY = "ur5e_reach_obstacles"
#: How far a goal configuration keeps from each kind of pair [m] (the controller's clearances plus a margin).
GOAL_MARGINS_M = {"obstacle": 0.025, "table": 0.05, "self": 0.03}


def draw_goal(robot: RobotModel, checker: CollisionModel, seed: int) -> np.ndarray:
    """A goal configuration for ``seed``: clear of the spheres, the table and the arm itself (module docstring);
    among the draws that meet every margin of :data:`GOAL_MARGINS_M`, the first."""
    rng = np.random.default_rng([seed, 7])
    q0 = np.array(START_Q)
    fixed = robot.collision_layout.table_exempt  # the base and shoulder: no goal moves them away from a sphere
    for _ in range(20_000):
        q = np.clip(q0 + rng.uniform(-1.0, 1.0, robot.nq), robot.limits.lower, robot.limits.upper)
        if not 0.3 <= float(np.linalg.norm(robot.tcp_position(q))) <= 0.9:
            continue
        every = checker.all_distances(q)
        if all(
            d >= GOAL_MARGINS_M[p.kind] for d, p in zip(every.distance, every.pairs, strict=True) if p.link not in fixed
        ):
            return q
    raise RuntimeError(f"no goal configuration found for seed {seed}")


def run_scene(mode: str, robot: RobotModel, seed: int, duration_s: float) -> dict[str, Any]:
    """One reach of ``mode`` in the scene of ``seed``."""
    scene = scene_for_seed(seed, robot)
    checker = CollisionModel(robot, scene.obstacles)
    goal = draw_goal(robot, checker, seed)
    pose = robot.tcp_pose(goal)
    config = ControllerConfig(mode=mode)
    controller = (
        Controller(None, robot, config) if mode == "model" else Controller.from_pretrained(POLICY, config=config)
    )
    controller.set_obstacles(scene.obstacles)
    controller.set_target(pose[:3, 3], orientation=pose[:3, :3])
    target = controller.target_pose
    q, qd = np.array(START_Q), np.zeros(robot.nq)
    dt = 1.0 / config.control_rate_hz
    statuses: dict[str, int] = {}
    first_both, smallest = None, np.inf
    for k in range(round(duration_s / dt)):
        cmd = controller.step(RobotState(q, qd, k * dt))
        q, qd = cmd.q, cmd.qd
        statuses[cmd.status] = statuses.get(cmd.status, 0) + 1
        obstacle = checker.obstacle_distances(q)
        smallest = min(smallest, float(obstacle.min()) if obstacle.size else np.inf)
        if first_both is None and k % 5 == 0:
            position, angle = pose_errors(robot, q, target)
            if position < 1e-3 and np.degrees(angle) < 1.0:
                first_both = (k + 1) * dt
    position, angle = pose_errors(robot, q, target)
    return {
        "seed": seed,
        "final_position_mm": round(1e3 * position, 4),
        "final_angle_deg": round(float(np.degrees(angle)), 4),
        "within_1mm_1deg": bool(position < 1e-3 and np.degrees(angle) < 1.0),
        "first_within_s": first_both,
        "min_obstacle_clearance_m": round(smallest, 5),
        "contact": bool(smallest <= 0.0),
        "statuses": statuses,
    }


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    position = np.array([r["final_position_mm"] for r in rows])
    angle = np.array([r["final_angle_deg"] for r in rows])
    return {
        "scenes": len(rows),
        "within_1mm_1deg": float(np.mean([r["within_1mm_1deg"] for r in rows])),
        "within_1mm": float(np.mean(position < 1.0)),
        "within_1deg": float(np.mean(angle < 1.0)),
        "reached_at_some_cycle": float(np.mean([r["first_within_s"] is not None for r in rows])),
        "final_position_mm": {"median": float(np.median(position)), "max": float(position.max())},
        "final_angle_deg": {"median": float(np.median(angle)), "max": float(angle.max())},
        "contacts": int(sum(r["contact"] for r in rows)),
        "min_obstacle_clearance_m": float(min(r["min_obstacle_clearance_m"] for r in rows)),
        "misses": [r["seed"] for r in rows if not r["within_1mm_1deg"]],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--modes", default="model,hybrid")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per reach")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--out", default=str(RESULTS / "poses.json"))
    args = parser.parse_args(argv)
    robot = RobotModel.from_name("ur5e_2f140")
    modes = args.modes.split(",")
    report: dict[str, Any] = {
        "benchmark": "pose targets: within 1 mm and 1 degree (issue 21)",
        "command": "python benchmarks/bench_poses.py " + shlex.join(argv if argv is not None else sys.argv[1:]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine(cpu_model=True),
        "code": code_state(),
        "config": {"robot": "ur5e_2f140", "policy": POLICY, "duration_s": args.duration, "rate_hz": 500},
        "target": ">= 99 % of 200 scenes within 1 mm and 1 degree",
        "modes": {},
        "complete": False,
    }
    seeds = [EVAL_SEED_BASE + k for k in range(args.scenes)]
    for mode in modes:
        rows: list[dict[str, Any]] = []
        for seed in tqdm(seeds, desc=mode, unit="scene", disable=args.no_progress):
            rows.append(run_scene(mode, robot, seed, args.duration))
            report["modes"][mode] = {"summary": summary(rows), "rows": rows}
            report["load_average_now"] = load_average()
            write_json(Path(args.out), report)
    report["complete"] = True
    write_json(Path(args.out), report)
    for mode in modes:
        s = report["modes"][mode]["summary"]
        print(f"{mode}: {100 * s['within_1mm_1deg']:.1f} % within 1 mm and 1 degree, {s['contacts']} contacts")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
