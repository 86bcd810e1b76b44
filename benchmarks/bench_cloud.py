"""Point-cloud obstacles at camera rate (issue 21, build item 2): build, scene-update and step time, and memory.

**Scene.** The UR5e with the 2F-140 in model mode (``Controller(None, robot, ControllerConfig(mode="model"))``: the
safety filter, the final guard and the task term, no policy) reaching from ``START_Q`` to ``TARGET`` on an ideal
robot (the state is the command) at 500 Hz, past a shelf a camera sees: ``--points`` points (10,000 and
100,000) drawn uniformly on its back, its two sides, a middle board and its top (0.9 m wide, 0.35 m deep, 0.8 m
high, its open front 0.6 m from the base on the -y side, where the arm swings past it within the filter's
influence distance), with 3 mm of Gaussian noise, as a :class:`~ippo_ctrl.scene.shapes.PointCloud` of
``--resolution-m`` (0.02) and no inflation. A ``none`` row runs the same reach without obstacles, in the same
run: compare the step times side by side, not with other runs.

**Measured**, each row in a fresh Python process (so that its peak memory, ``ru_maxrss``, is its own):

* ``build_ms``: ``PointCloud(points)``, median of ``--builds`` clouds (fresh noise each); the voxel, cell and block
  counts of the first.
* ``set_obstacles_first_ms``: the first ``Controller.set_obstacles([cloud])`` (the cloud's group is made), and
  ``set_obstacles_swap_ms``: median and max of handing it a new cloud of the same scene (the arrays swapped in).
* ``step``: ``Controller.step`` median and p99 [us] over ``--cycles`` cycles (the first 100 left out: caches warm)
  with one cloud throughout, and again (``step_refresh``) with a new cloud (built beforehand, off the timed path)
  handed to ``set_obstacles`` every 17th cycle, as a 30 Hz camera would; its ``set_obstacles`` time is reported on
  its own, and is not in the step's.
* the statuses, the final TCP error [mm], the smallest ``d_obs`` along the reach [m] (how near the arm came), peak
  RSS [MB]; and the step median's excess over the ``none`` row's of the same run.

The reach takes about 2,300 of the 3,000 cycles (it ends within 1 mm of the target); the rest hold it there.

The issue's targets: with a 10,000-point cloud, step median <= 200 us and p99 <= 500 us; the report says
whether they are met on this machine, under the load it records.

    nice python benchmarks/bench_cloud.py                    # none, 10,000 and 100,000 points
    nice python benchmarks/bench_cloud.py --points 0,10000 --cycles 1000
"""

from __future__ import annotations

import argparse
import json
import resource
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
POINTS = (0, 10_000, 100_000)
START_Q = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
TARGET = (0.45, -0.35, 0.35)
#: The shelf [m]: x from X0 to X1, y from Y0 (back) to Y1 (open front), z from 0 to TOP, a board at MIDDLE.
X0, X1, Y0, Y1, TOP, MIDDLE = -0.45, 0.45, -0.95, -0.6, 0.8, 0.4
REFRESH_EVERY = 17  # cycles between camera frames at 500 Hz: 29.4 Hz
#: The issue's targets for a 10,000-point cloud [us].
TARGET_MEDIAN_US, TARGET_P99_US = 200.0, 500.0


def shelf_points(n: int, rng: np.random.Generator, noise_m: float = 0.003) -> np.ndarray:
    """``n`` points [m] uniform on the shelf's back, sides, middle board and top, with Gaussian noise."""
    xm, ym, hx, hy, hz = (X0 + X1) / 2, (Y0 + Y1) / 2, (X1 - X0) / 2, (Y1 - Y0) / 2, TOP / 2
    boards = [  # (centre, half-extent along one edge, along the other)
        ((xm, Y0, hz), (hx, 0.0, 0.0), (0.0, 0.0, hz)),  # back
        ((X0, ym, hz), (0.0, hy, 0.0), (0.0, 0.0, hz)),  # left side
        ((X1, ym, hz), (0.0, hy, 0.0), (0.0, 0.0, hz)),  # right side
        ((xm, ym, MIDDLE), (hx, 0.0, 0.0), (0.0, hy, 0.0)),  # middle board
        ((xm, ym, TOP), (hx, 0.0, 0.0), (0.0, hy, 0.0)),  # top
    ]
    c, u, v = (np.array([b[i] for b in boards], dtype=float) for i in range(3))
    area = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
    pick = rng.choice(len(boards), n, p=area / area.sum())
    s, t = rng.uniform(-1.0, 1.0, (2, n))
    return c[pick] + s[:, None] * u[pick] + t[:, None] * v[pick] + rng.normal(0.0, noise_m, (n, 3))


def _stats_us(seconds: list[float]) -> dict[str, float]:
    us = np.array(seconds) * 1e6
    return {"median_us": round(float(np.median(us)), 1), "p99_us": round(float(np.percentile(us, 99)), 1)}


def child(n: int, cycles: int, builds: int, resolution_m: float, seed: int) -> dict[str, Any]:
    """One cloud size in this process (0: no obstacles): build, time, measure."""
    from ippo_ctrl import Controller, ControllerConfig, PointCloud, RobotModel
    from ippo_ctrl.control import RobotState

    robot = RobotModel.from_name("ur5e_2f140")
    controller = Controller(None, robot, ControllerConfig(mode="model"))
    controller.warm_up()
    rng = np.random.default_rng(seed)
    row: dict[str, Any] = {"points": n}
    frames: list[Any] = []
    if n:
        times = []
        for _ in range(builds):
            pts = shelf_points(n, rng)
            t0 = time.perf_counter()
            frames.append(PointCloud(pts, resolution_m))
            times.append(time.perf_counter() - t0)
        first = frames[0]
        row.update(
            voxels=first.voxel_count,
            cells=len(first.cell_radii),
            blocks=len(first.block_radii),
            sphere_radius_m=round(first.sphere_radius, 5),
            build_ms=round(float(np.median(times)) * 1e3, 2),
            build_max_ms=round(float(np.max(times)) * 1e3, 2),
        )
        controller.collision.min_distance(np.array(START_Q))  # the cloud kernels compile (or load) on first use
        t0 = time.perf_counter()
        controller.set_obstacles([first])
        row["set_obstacles_first_ms"] = round((time.perf_counter() - t0) * 1e3, 3)
        controller.collision.min_distance(np.array(START_Q))
        swaps = []
        for cloud in frames[1:] + frames[:1]:
            t0 = time.perf_counter()
            controller.set_obstacles([cloud])
            swaps.append(time.perf_counter() - t0)
        row["set_obstacles_swap_ms"] = round(float(np.median(swaps)) * 1e3, 3)
        row["set_obstacles_swap_max_ms"] = round(float(np.max(swaps)) * 1e3, 3)
    for label, refresh in (("step", False), ("step_refresh", True)):
        if refresh and not n:
            continue
        if n:
            controller.set_obstacles([frames[0]])
        controller.reset()
        controller.set_target(np.array(TARGET))
        q, qd, dt = np.array(START_Q), np.zeros(robot.nq), 0.002
        steps, updates, statuses, nearest = [], [], {}, np.inf
        for k in range(cycles):
            if refresh and k % REFRESH_EVERY == REFRESH_EVERY - 1:
                t0 = time.perf_counter()
                controller.set_obstacles([frames[(k // REFRESH_EVERY) % len(frames)]])
                updates.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            cmd = controller.step(RobotState(q, qd, k * dt))
            steps.append(time.perf_counter() - t0)
            statuses[cmd.status] = statuses.get(cmd.status, 0) + 1
            q, qd = cmd.q, cmd.qd
            if n and k % 10 == 0:
                nearest = min(nearest, float(controller.collision.obstacle_distances(q).min()))
        row[label] = {
            **_stats_us(steps[100:]),
            "statuses": statuses,
            "final_error_mm": round(1e3 * float(np.linalg.norm(robot.tcp_position(q) - np.array(TARGET))), 3),
        }
        if n:
            row[label]["nearest_d_obs_m"] = round(nearest, 4)
        if updates:
            row[label]["set_obstacles_ms"] = {
                "median": round(float(np.median(updates)) * 1e3, 3),
                "max": round(float(np.max(updates)) * 1e3, 3),
                "count": len(updates),
            }
    row["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return row


def run_child(n: int, args: argparse.Namespace) -> dict[str, Any]:
    """:func:`child` in a fresh interpreter."""
    from _report import run_fresh  # benchmarks/, on sys.path from main

    call = f"bench_cloud.child({n}, {args.cycles}, {args.builds}, {args.resolution_m}, {args.seed})"
    return run_fresh(call, REPO, args.timeout_s, {"points": n}, tail=3)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", default=",".join(map(str, POINTS)), help="cloud sizes, comma-separated (0: none)")
    parser.add_argument("--cycles", type=int, default=3000)
    parser.add_argument("--builds", type=int, default=20, help="clouds built per size (each a camera frame)")
    parser.add_argument("--resolution-m", type=float, default=0.02)
    parser.add_argument("--seed", type=int, default=2102)
    parser.add_argument("--timeout-s", type=float, default=900.0)
    parser.add_argument("--out", type=Path, default=RESULTS / "cloud.json")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(HERE))
    from _report import code_state, load_average, machine, write_json

    report: dict[str, Any] = {
        "benchmark": "point-cloud obstacles: build, set_obstacles and Controller.step time, peak memory (issue 21)",
        "command": "python benchmarks/bench_cloud.py " + shlex.join(argv if argv is not None else sys.argv[1:]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine(cpu_model=True),
        "code": code_state(),
        "config": {
            "cycles": args.cycles,
            "builds": args.builds,
            "resolution_m": args.resolution_m,
            "inflation_m": 0.0,
            "seed": args.seed,
            "robot": "ur5e_2f140",
            "mode": "model",
            "rate_hz": 500,
            "refresh_every_cycles": REFRESH_EVERY,
            "shelf_m": {"x": [X0, X1], "y": [Y0, Y1], "z": [0.0, TOP], "middle_board_z": MIDDLE},
        },
        "rows": [],
        "targets": {"points": 10_000, "step_median_us": TARGET_MEDIAN_US, "step_p99_us": TARGET_P99_US},
    }
    for n in (int(s) for s in args.points.split(",")):
        row = run_child(n, args)
        report["rows"].append(row)
        print(json.dumps(row), flush=True)
        if n == 10_000 and "step" in row:
            report["targets"]["met"] = {
                "median": row["step"]["median_us"] <= TARGET_MEDIAN_US,
                "p99": row["step"]["p99_us"] <= TARGET_P99_US,
            }
        none = next((r for r in report["rows"] if r.get("points") == 0 and "step" in r), None)
        if n and none is not None and "step" in row:  # measured side by side in this run
            row["step"]["median_over_none_us"] = round(row["step"]["median_us"] - none["step"]["median_us"], 1)
        report["load_average_now"] = load_average()
        write_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
