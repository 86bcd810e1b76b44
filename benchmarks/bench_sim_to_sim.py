"""Sim-to-Sim: the shipped obstacle policy through the Controller in PyBullet and in MuJoCo, scene by scene.

Scenes: seeds ``EVAL_SEED_BASE + k``, k = 0 .. ``--scenes`` - 1 (the evaluation protocol's seeds), each the scene
``gym.make("ippo_ctrl/UR5eReachObstacles-v0").reset(seed=...)`` draws, from the start pose ``START_Q``. Per mode
(``--modes``: ``hybrid`` and ``policy``, ``Controller.from_pretrained("ur5e_reach_obstacles",
ControllerConfig(mode=...))``) every scene runs ``--duration`` seconds (default 5) in

* PyBullet: :class:`~ippo_ctrl.sim.closed_loop.ClosedLoop` (velocity-level position motors, obstacles and table in
  the world, contacts checked);
* MuJoCo: :class:`~ippo_ctrl.sim.sim_to_sim.MuJoCoClosedLoop` (the robot alone, from the same URDF; PD servos with
  velocity feed-forward, gravity compensated, 0.1 kg m^2 armature).

Reported per mode: the mean final TCP error in each simulator [mm], the mean and largest absolute per-scene gap
``|e_pybullet - e_mujoco|`` [mm] with its distribution (the paper's Fig. 9 as numbers), and the share of scenes
whose TCP came within 2 mm / 50 mm of the target at some cycle in each simulator (MuJoCo has no contacts, so
this share ignores PyBullet's contacts too; PyBullet's contact-aware success is reported beside it).
Acceptance (issue 7): hybrid mean final-error gap <= 0.5 mm; the policy-mode gap is reported.

    python benchmarks/bench_sim_to_sim.py --scenes 5    # a check, ~15 s
    python benchmarks/bench_sim_to_sim.py               # 50 scenes per mode, ~2 minutes here
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _report import code_state, machine  # benchmarks/_report.py (this script's folder is on sys.path)

from ippo_ctrl.control import Controller, ControllerConfig
from ippo_ctrl.sim.closed_loop import THRESHOLDS_MM, ClosedLoop, ClosedLoopConfig, EpisodeResult, scene_for_seed
from ippo_ctrl.sim.sim_to_sim import MuJoCoClosedLoop
from ippo_ctrl.training.rl.evaluate import EVAL_SEED_BASE

RESULTS = Path(__file__).resolve().parent / "results"
POLICY = "ur5e_reach_obstacles"
MODES = ("hybrid", "policy")
#: Issue 7's acceptance: the hybrid controller's mean final-error gap between the simulators [mm].
HYBRID_GAP_TARGET_MM = 0.5


def _reached_share(results: list[EpisodeResult], threshold_mm: float) -> float:
    """Share of episodes whose TCP error fell below ``threshold_mm`` [mm] at some cycle (contacts ignored)."""
    return sum(r.min_error_m < threshold_mm / 1e3 for r in results) / len(results)


def mode_summary(pybullet: list[EpisodeResult], mujoco: list[EpisodeResult]) -> dict[str, Any]:
    """The per-mode figures of the module docstring from matched episode lists (same scenes, same order)."""
    e_pb = np.array([1e3 * r.final_error_m for r in pybullet])
    e_mj = np.array([1e3 * r.final_error_m for r in mujoco])
    gap = np.abs(e_pb - e_mj)
    return {
        "scenes": len(pybullet),
        "mean_final_error_mm": {"pybullet": float(e_pb.mean()), "mujoco": float(e_mj.mean())},
        "median_final_error_mm": {"pybullet": float(np.median(e_pb)), "mujoco": float(np.median(e_mj))},
        "mean_abs_gap_mm": float(gap.mean()),
        "gap_of_means_mm": float(abs(e_pb.mean() - e_mj.mean())),
        "gap_mm_quantiles": {q: float(np.quantile(gap, float(q))) for q in ("0.5", "0.9", "0.99", "1.0")},
        "worst_gap_seed": int(pybullet[int(np.argmax(gap))].seed or 0),
        "reached_share": {
            f"{t:g}mm": {"pybullet": _reached_share(pybullet, t), "mujoco": _reached_share(mujoco, t)}
            for t in THRESHOLDS_MM
        },
        "pybullet_success_without_contact": {
            f"{t:g}mm": sum(r.success[t] for r in pybullet) / len(pybullet) for t in THRESHOLDS_MM
        },
        "pybullet_contact_rate": sum(r.contact for r in pybullet) / len(pybullet),
        "max_tracking_gap_rad": {
            "pybullet": max(r.max_tracking_gap_rad for r in pybullet),
            "mujoco": max(r.max_tracking_gap_rad for r in mujoco),
        },
        "stopped_scenes": {
            "pybullet": [r.seed for r in pybullet if r.stop_reason],
            "mujoco": [r.seed for r in mujoco if r.stop_reason],
        },
        "per_scene_final_error_mm": {
            "seeds": [r.seed for r in pybullet],
            "pybullet": e_pb.round(6).tolist(),
            "mujoco": e_mj.round(6).tolist(),
        },
    }


def run_mode(mode: str, scenes: int, duration_s: float) -> tuple[list[EpisodeResult], list[EpisodeResult], float]:
    """Every scene in PyBullet then in MuJoCo, one controller per simulator; the results and the wall time [s]."""
    config = ClosedLoopConfig(duration_s=duration_s)
    started = time.perf_counter()
    pb_ctrl = Controller.from_pretrained(POLICY, config=ControllerConfig(mode=mode))
    mj_ctrl = Controller.from_pretrained(POLICY, config=ControllerConfig(mode=mode))
    pb_results, mj_results = [], []
    with ClosedLoop(pb_ctrl, config) as pb_loop, MuJoCoClosedLoop(mj_ctrl, config) as mj_loop:
        for k in range(scenes):
            seed = EVAL_SEED_BASE + k
            scene = scene_for_seed(seed, pb_loop.robot)
            pb_results.append(pb_loop.run(scene, seed=seed))
            mj_results.append(mj_loop.run(scene, seed=seed))
    return pb_results, mj_results, time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=50, help="scenes per mode (default 50)")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES), help="controller modes")
    parser.add_argument("--duration", type=float, default=5.0, help="episode length [s] (default 5)")
    parser.add_argument("--out", type=Path, default=RESULTS / "sim_to_sim.json", help="JSON report")
    args = parser.parse_args(argv)
    if args.scenes < 1:
        parser.error(f"--scenes must be >= 1. Got: {args.scenes}")
    report: dict[str, Any] = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "machine_before": machine(),
        "code": code_state(),
        "policy": POLICY,
        "scenes": args.scenes,
        "seeds": f"EVAL_SEED_BASE + 0..{args.scenes - 1} (EVAL_SEED_BASE = {EVAL_SEED_BASE})",
        "duration_s": args.duration,
        "modes": {},
    }
    for mode in args.modes:
        pb, mj, wall = run_mode(mode, args.scenes, args.duration)
        summary = mode_summary(pb, mj)
        summary["wall_s"] = round(wall, 1)
        report["modes"][mode] = summary
        print(
            f"{mode}: mean final error PyBullet {summary['mean_final_error_mm']['pybullet']:.4f} mm, "
            f"MuJoCo {summary['mean_final_error_mm']['mujoco']:.4f} mm, mean |gap| {summary['mean_abs_gap_mm']:.4f} mm "
            f"({wall:.0f} s)",
            flush=True,
        )
    if "hybrid" in report["modes"]:
        gap = report["modes"]["hybrid"]["mean_abs_gap_mm"]
        report["acceptance"] = {
            "hybrid_mean_abs_gap_mm": gap,
            "target_mm": HYBRID_GAP_TARGET_MM,
            "met": gap <= HYBRID_GAP_TARGET_MM,
        }
    if "policy" in report["modes"]:
        report.setdefault("acceptance", {})["policy_mean_abs_gap_mm"] = report["modes"]["policy"]["mean_abs_gap_mm"]
    report["machine_after"] = machine()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
