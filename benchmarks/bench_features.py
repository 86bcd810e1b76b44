"""Time the observation pieces: the paper's d_obs feature, the whole 19-value observation (and the 37-value
geometry and gradient states), the all-pairs query.

Each figure is the median over ``--repeats`` blocks of ``--calls`` calls, at seeded random configurations and
scenes, on one core. Writes ``benchmarks/results/features.json``.

    python benchmarks/bench_features.py
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ippo_ctrl.policy.features import Features
from ippo_ctrl.robot import CollisionModel, RobotModel
from ippo_ctrl.scene.sampling import START_Q, sample_scene

RESULTS = Path(__file__).resolve().parent / "results"


def per_call_us(fn: Callable[[int], object], calls: int, repeats: int) -> dict[str, float]:
    """Median and spread of the per-call time [us] of ``fn(i)`` over ``repeats`` blocks of ``calls``."""
    blocks = []
    for _ in range(repeats):
        start = time.perf_counter()
        for i in range(calls):
            fn(i)
        blocks.append((time.perf_counter() - start) / calls * 1e6)
    return {"median_us": statistics.median(blocks), "min_us": min(blocks), "max_us": max(blocks)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS / "features.json")
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    robot = RobotModel.from_name("ur5e")
    scene = sample_scene(rng, robot=robot, n_obstacles=3)
    collision = CollisionModel(robot, scene.obstacles)
    features = Features(robot, collision)
    geometry = Features(robot, collision, "geometry")
    gradient = Features(robot, collision, "gradient")
    qs = np.asarray(START_Q) + rng.uniform(-0.5, 0.5, size=(args.calls, robot.nq))
    qs_list = list(qs)  # one ready float64 array per call, as a control loop would hand them over

    results = {
        "d_obs feature (FK + 3 obstacles x 5 links)": per_call_us(
            lambda i: collision.obstacle_distances(qs_list[i]), args.calls, args.repeats
        ),
        "observation, 19 values (FK + TCP + d_obs + assembly)": per_call_us(
            lambda i: features(qs_list[i], scene.target), args.calls, args.repeats
        ),
        "observation, 37 values, geometry state (19 values + 6 per obstacle)": per_call_us(
            lambda i: geometry(qs_list[i], scene.target), args.calls, args.repeats
        ),
        "observation, 37 values, gradient state (19 values + each d_obs's joint gradient)": per_call_us(
            lambda i: gradient(qs_list[i], scene.target), args.calls, args.repeats
        ),
        f"all pairs ({len(collision.pairs)} pairs: distance, witness points, normal)": per_call_us(
            lambda i: collision.all_distances(qs_list[i]), max(args.calls // 10, 1), args.repeats
        ),
        "minimum distance over all pairs": per_call_us(
            lambda i: collision.min_distance(qs_list[i]), args.calls, args.repeats
        ),
        "TCP position (FK + frame)": per_call_us(lambda i: robot.tcp_position(qs_list[i]), args.calls, args.repeats),
    }
    out = {
        "benchmark": "bench_features",
        "command": "python benchmarks/bench_features.py",
        "machine": f"{platform.machine()} {platform.processor() or ''} {platform.python_implementation()} "
        f"{platform.python_version()}".strip(),
        "calls_per_block": args.calls,
        "repeats": args.repeats,
        "target": {"d_obs feature (FK + 3 obstacles x 5 links)": "<= 10 us per call (issue 2)"},
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    width = max(len(k) for k in results)
    for name, r in results.items():
        print(f"{name:<{width}}  median {r['median_us']:8.2f} us  (min {r['min_us']:.2f}, max {r['max_us']:.2f})")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
