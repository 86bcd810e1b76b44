"""Step time, scene-update time and memory as the scene grows (issue 21): 3 to 1,000 spheres around the arm.

Each scene size runs in a fresh Python process (so that its peak memory, ``ru_maxrss``, is its own): the
UR5e with the 2F-140, ``Controller(None, robot, ControllerConfig(mode="model"))`` (the safety filter, the
final guard and the task term; no policy, whose query is a separate cost) reaching from the start pose to a
target, on an ideal robot (the state is the command) for ``--cycles`` cycles at 500 Hz. The spheres (radius
2.5 cm, seeded) fill the box ``[-1, 1] x [-1, 1] x [0.05, 1.2]`` m around the base, none within 10 cm of the
arm's capsules at the start or 15 cm of the straight TCP path to the target, so that the step's work is the
scene's and not a stop's. Reported per size: ``set_obstacles`` time (first build, then a pose-only update),
step median and p99 [us], the statuses, and the process's peak RSS [MB].

``--base REV`` runs the same child code on another commit, checked out into a temporary git worktree, in the
same run, sizes up to ``--base-max`` (the per-pair layout of the commits before the broadphase grows with
the square of the count: 1.56 GB at 100 spheres, 11.9 GB at 300).

    python benchmarks/bench_scaling.py                            # 3 .. 1000 spheres, this tree
    python benchmarks/bench_scaling.py --base cda7eca --base-max 100   # and the previous layout beside it
"""

from __future__ import annotations

import argparse
import json
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
SIZES = (3, 30, 100, 300, 1000)
START_Q = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
TARGET = (0.45, -0.35, 0.35)


def child(n: int, cycles: int, seed: int) -> dict[str, Any]:
    """One scene size in this process: build, time, measure (imports the ``ippo_ctrl`` on ``sys.path``)."""
    import ippo_ctrl
    from ippo_ctrl.control import Controller, ControllerConfig, RobotState
    from ippo_ctrl.robot.collision import CollisionModel
    from ippo_ctrl.robot.model import RobotModel
    from ippo_ctrl.scene.shapes import Sphere

    robot = RobotModel.from_name("ur5e_2f140")
    controller = Controller(None, robot, ControllerConfig(mode="model"))
    q0 = np.array(START_Q)
    rng = np.random.default_rng(seed)
    start_tcp, target = robot.tcp_position(q0), np.array(TARGET)
    path = np.linspace(start_tcp, target, 40)
    spheres: list[Sphere] = []
    while len(spheres) < n:
        c = rng.uniform([-1.0, -1.0, 0.05], [1.0, 1.0, 1.2], size=(min(4 * n, 200), 3))  # small checker
        candidates = [Sphere(center, 0.025) for center in c]
        to_arm = CollisionModel(robot, candidates, table=None, self_collision=False).all_distances(q0)
        per_sphere = np.full(len(candidates), np.inf)
        np.minimum.at(per_sphere, [p.obstacle for p in to_arm.pairs], to_arm.distance)
        to_path = np.min(np.linalg.norm(c[:, None, :] - path[None], axis=2), axis=1)
        for sphere, keep in zip(candidates, (per_sphere > 0.1) & (to_path > 0.15), strict=True):
            if keep:
                spheres.append(sphere)
                if len(spheres) == n:
                    break
    controller.warm_up()
    t0 = time.perf_counter()
    controller.set_obstacles(spheres)
    build_s = time.perf_counter() - t0
    moved = [s.moved_to(s.center + 1e-4) for s in spheres]
    t0 = time.perf_counter()
    controller.set_obstacles(moved)
    update_s = time.perf_counter() - t0
    controller.set_target(target)
    q, qd, dt = q0.copy(), np.zeros(robot.nq), 0.002
    times, statuses = [], {}
    for k in range(cycles):
        t0 = time.perf_counter()
        cmd = controller.step(RobotState(q, qd, k * dt))
        times.append(time.perf_counter() - t0)
        statuses[cmd.status] = statuses.get(cmd.status, 0) + 1
        q, qd = cmd.q, cmd.qd
    us = np.array(times[100:]) * 1e6  # the first cycles warm caches
    return {
        "spheres": n,
        "set_obstacles_build_ms": round(build_s * 1e3, 3),
        "set_obstacles_pose_update_ms": round(update_s * 1e3, 3),
        "step_median_us": round(float(np.median(us)), 1),
        "step_p99_us": round(float(np.percentile(us, 99)), 1),
        "statuses": statuses,
        "final_error_mm": round(1e3 * float(np.linalg.norm(robot.tcp_position(q) - target)), 2),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "rss_after_mb": round(int(Path("/proc/self/statm").read_text().split()[1]) * resource.getpagesize() / 2**20, 1),
        "ippo_ctrl_from": str(Path(ippo_ctrl.__file__).parent),
    }


def run_child(tree: Path, n: int, cycles: int, seed: int, timeout_s: float) -> dict[str, Any]:
    """:func:`child` in a fresh interpreter that imports ``ippo_ctrl`` from ``tree``."""
    from _report import run_fresh  # benchmarks/, on sys.path from main

    return run_fresh(f"bench_scaling.child({n}, {cycles}, {seed})", tree, timeout_s, {"spheres": n})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)), help="sphere counts, comma-separated")
    parser.add_argument("--cycles", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=2121)
    parser.add_argument("--base", default="", help="another commit to run beside this tree")
    parser.add_argument("--base-max", type=int, default=100, help="largest size run on --base")
    parser.add_argument("--timeout-s", type=float, default=900.0)
    parser.add_argument("--out", type=Path, default=RESULTS / "scaling.json")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(HERE))
    from _report import code_state, load_average, machine, write_json

    sizes = [int(s) for s in args.sizes.split(",")]
    report: dict[str, Any] = {
        "benchmark": "step time, scene-update time and peak memory against the number of spheres (issue 21)",
        "command": "python benchmarks/bench_scaling.py " + shlex.join(argv if argv is not None else sys.argv[1:]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine(cpu_model=True),
        "code": code_state(),
        "config": {"cycles": args.cycles, "seed": args.seed, "robot": "ur5e_2f140", "mode": "model", "rate_hz": 500},
        "this": [],
        "base": {"commit": args.base, "rows": []} if args.base else None,
    }
    base_tree = None
    with tempfile.TemporaryDirectory() as scratch:
        if args.base:
            base_tree = Path(scratch) / "base"
            subprocess.run(
                ["git", "worktree", "add", "-q", "--detach", str(base_tree), args.base], cwd=REPO, check=True
            )
        try:
            for n in sizes:  # side by side: each size on both trees before the next size
                row = run_child(REPO, n, args.cycles, args.seed, args.timeout_s)
                report["this"].append(row)
                print(json.dumps(row), flush=True)
                if base_tree is not None and n <= args.base_max:
                    base_row = run_child(base_tree, n, args.cycles, args.seed, args.timeout_s)
                    report["base"]["rows"].append(base_row)
                    print("base", json.dumps(base_row), flush=True)
                report["load_average_now"] = load_average()
                write_json(args.out, report)
        finally:
            if base_tree is not None:
                subprocess.run(["git", "worktree", "remove", "--force", str(base_tree)], cwd=REPO, check=False)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
