"""The shipped obstacle policy in closed loop in PyBullet, with and without the Controller, on the evaluation seeds.

Scenes: seeds ``EVAL_SEED_BASE + k``, k = 0 .. ``--scenes`` - 1 (the evaluation protocol's seeds, never used in
training); each is the scene ``gym.make("ippo_ctrl/UR5eReachObstacles-v0").reset(seed=...)`` draws (target +
three spheres), from the start pose ``START_Q``. Modes (``--modes``):

* ``hybrid``: :class:`~ippo_ctrl.sim.closed_loop.ClosedLoop` with ``Controller.from_pretrained("ur5e_reach_obstacles",
  ControllerConfig(mode="hybrid"))``: PyBullet at the 2 ms control cycle, position control on the command.
  Episodes last ``--hybrid-duration`` (default 10 s) so that one run answers both "within 5 s" (the env's 100
  steps of 50 ms; the first 5 s of a longer episode are the same deterministic run) and "within 10 s" (and
  "within 20 s" with ``--hybrid-duration 20``).
* ``policy``: the same with ``mode="policy"`` (the policy's joint targets, smoothed and filtered), ``--duration``
  (default 5 s).
* ``model``: no policy at all, ``Controller(None, robot, ControllerConfig(mode="model"))`` on the policy's own
  robot (``ur5e_2f140``): the model-based task term leads the whole reach through the same smoother, filter and
  guard; ``--hybrid-duration`` long, as hybrid.
* ``env``: the unfiltered policy in the gym env in physics mode with the policy's env kwargs (what ``ippo-ctrl
  eval --mode physics`` runs: :func:`ippo_ctrl.training.rl.evaluate.run_episodes`), 100 steps of 50 ms.

Success at a threshold: the TCP error falls below it at some cycle (env: step) with no contact at or before it.
Contacts: PyBullet's robot-obstacle, robot-table and self contacts. The acceptance targets are reported next to
what was measured (``acceptance``): hybrid >= 99 % within 2 mm with no contact; policy mode through the filter
loses <= 2 points of success at 50 mm against the unfiltered policy while its contacts drop to zero.

Writes ``--out`` (default ``benchmarks/results/closed_loop.json``) after every scene, so a partial run keeps
what it measured (``complete`` says whether every mode finished). The load average is recorded: the machine is
shared, and latencies are only comparable within one run.

    python benchmarks/bench_closed_loop.py --scenes 10      # a check, about a minute
    python benchmarks/bench_closed_loop.py                  # 200 scenes per mode, about 15 minutes here
    python benchmarks/bench_closed_loop.py --hybrid-duration 20   # the committed results, about 25 minutes
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from _report import code_state, load_average, machine, write_json  # benchmarks/_report.py, on sys.path
from tqdm import tqdm

from ippo_ctrl.control import Controller, ControllerConfig
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.sim.closed_loop import ClosedLoop, ClosedLoopConfig, EpisodeResult, first_success, scene_for_seed
from ippo_ctrl.training.rl.evaluate import EVAL_SEED_BASE, EvalConfig, run_episodes

RESULTS = Path(__file__).resolve().parent / "results"
POLICY = "ur5e_reach_obstacles"
MODES = ("hybrid", "policy", "model", "env")
TARGETS = {
    "hybrid": "share within 2 mm >= 99 % with zero contacts",
    "policy": "success at 50 mm >= the unfiltered policy's - 2 points, with zero contacts",
}


def _reason_kind(reason: str) -> str:
    """A stop reason without its numbers: ``"final guard: elbow_joint-obstacle_1 at ..."`` -> ``"final guard"``."""
    return reason.split(":")[0] if reason else ""


def _within(result: EpisodeResult, threshold_mm: float, budget_s: float) -> bool:
    reach = result.reach_time_s[threshold_mm]
    return reach is not None and reach <= budget_s + 1e-9


def controller_summary(results: list[EpisodeResult], budgets_s: tuple[float, ...]) -> dict[str, Any]:
    """Success shares per threshold and time budget, contacts, stops, latency, tracking and clearance figures."""
    n = len(results)
    if n == 0:
        return {"scenes": 0}
    latency = np.concatenate([r.trace.latency_s for r in results]) * 1e6
    success = {
        f"{t:g}mm_within_{b:g}s": sum(_within(r, t, b) for r in results) / n
        for t in results[0].success
        for b in budgets_s
    }
    statuses: Counter[str] = Counter()
    for r in results:
        statuses.update(r.statuses)
    return {
        "scenes": n,
        "success_rate": success,
        "contact_rate": sum(r.contact for r in results) / n,
        "scenes_with_contact": [r.seed for r in results if r.contact],
        "stopped_scenes": dict(Counter(_reason_kind(r.stop_reason) for r in results if r.stop_reason)),
        "final_error_mm": {
            "median": float(np.median([1e3 * r.final_error_m for r in results])),
            "p90": float(np.quantile([1e3 * r.final_error_m for r in results], 0.9)),
        },
        "min_clearance_mm": float(1e3 * min(r.min_clearance_m for r in results)),
        "sim_min_obstacle_clearance_mm": float(1e3 * min(r.sim_min_obstacle_clearance_m for r in results)),
        "sim_min_table_clearance_mm": float(1e3 * min(r.sim_min_table_clearance_m for r in results)),
        "max_tracking_gap_rad": max(r.max_tracking_gap_rad for r in results),
        "tracking_within_tolerance": all(r.tracking_ok for r in results),
        "statuses_cycles": dict(statuses),
        "step_latency_us": {
            "median": float(np.median(latency)),
            "p99": float(np.percentile(latency, 99)),
            "max": float(latency.max()),
            "cycles": int(latency.size),
        },
    }


def env_row(episode: dict[str, Any], thresholds_mm: tuple[float, ...]) -> dict[str, Any]:
    """One env episode as a row: success per threshold (evaluation rule), contact, errors [mm]."""
    errors = np.asarray(episode["errors"])
    step = episode["collision_step"]
    contact = np.zeros(errors.size, dtype=bool)
    if step is not None:
        contact[step:] = True
    return {
        "seed": episode["seed"],
        "success": {f"{t:g}mm": first_success(errors, contact, t / 1000.0) is not None for t in thresholds_mm},
        "contact": step is not None,
        "collision_step": step,
        "steps": int(errors.size),
        "final_error_mm": 1e3 * float(errors[-1]),
        "min_error_mm": 1e3 * float(errors.min()),
        "wall_s": episode["wall_s"],
    }


def env_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(rows)
    if n == 0:
        return {"scenes": 0}
    keys = rows[0]["success"].keys()
    return {
        "scenes": n,
        "success_rate": {k: sum(r["success"][k] for r in rows) / n for k in keys},
        "contact_rate": sum(r["contact"] for r in rows) / n,
        "final_error_mm": {
            "median": float(np.median([r["final_error_mm"] for r in rows])),
            "p90": float(np.quantile([r["final_error_mm"] for r in rows], 0.9)),
        },
    }


def acceptance(modes: dict[str, Any]) -> dict[str, Any]:
    """The targets against what was measured (only for the modes that ran, on the scenes they finished)."""
    out: dict[str, Any] = {}
    hybrid = modes.get("hybrid", {}).get("summary", {})
    if hybrid.get("scenes"):
        for budget in ("5", "10", "20"):
            key = f"2mm_within_{budget}s"
            if key in hybrid["success_rate"]:
                share = hybrid["success_rate"][key]
                out[f"hybrid_within_{budget}s"] = {
                    "target": TARGETS["hybrid"],
                    "measured_within_2mm": share,
                    "contact_rate": hybrid["contact_rate"],
                    "met": share >= 0.99 and hybrid["contact_rate"] == 0.0,
                }
    policy = modes.get("policy", {}).get("summary", {})
    env = modes.get("env", {}).get("summary", {})
    if policy.get("scenes") and env.get("scenes"):
        filtered = policy["success_rate"]["50mm_within_5s"]
        unfiltered = env["success_rate"]["50mm"]
        out["policy_filter"] = {
            "target": TARGETS["policy"],
            "filtered_success_50mm": filtered,
            "unfiltered_success_50mm": unfiltered,
            "loss_points": 100 * (unfiltered - filtered),
            "filtered_contact_rate": policy["contact_rate"],
            "unfiltered_contact_rate": env["contact_rate"],
            "same_scenes": policy["scenes"] == env["scenes"],
            "met": filtered >= unfiltered - 0.02 and policy["contact_rate"] == 0.0,
        }
    return out


class Report:
    """The JSON report, rewritten after every scene."""

    def __init__(self, path: Path, args: argparse.Namespace, command: str) -> None:
        self.path = path
        self.data: dict[str, Any] = {
            "benchmark": "closed loop in PyBullet: Controller (hybrid, policy) vs the unfiltered policy (env)",
            "command": command,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "machine": machine(),
            "code": code_state(),
            "policy": POLICY,
            "seeds": [EVAL_SEED_BASE, EVAL_SEED_BASE + args.scenes - 1],
            "config": {
                "scenes": args.scenes,
                "modes": list(args.modes),
                "duration_s": args.duration,
                "hybrid_duration_s": args.hybrid_duration,
                "control_cycle_s": 0.002,
                "physics": "PyBullet POSITION_CONTROL on the commanded q, gains 1, effort limits as forces, "
                "one 2 ms physics step per control cycle",
                "thresholds_mm": list(args.thresholds),
            },
            "targets": TARGETS,
            "modes": {},
            "complete": False,
        }

    def update(self, mode: str, summary: dict[str, Any], rows: list[dict[str, Any]], wall_s: float) -> None:
        self.data["modes"][mode] = {"summary": summary, "wall_s": wall_s, "scenes": rows}
        self.data["acceptance"] = acceptance(self.data["modes"])
        self.write()

    def write(self) -> None:
        self.data["machine"]["load_average_1_5_15_now"] = load_average()
        write_json(self.path, self.data)


def run_controller_mode(mode: str, args: argparse.Namespace, report: Report) -> None:
    duration = args.hybrid_duration if mode in ("hybrid", "model") else args.duration
    budgets = tuple(sorted({args.duration, duration} | {b for b in (10.0, 20.0) if b <= duration}))
    if mode == "model":
        robot = RobotModel.from_name(Policy.from_pretrained(POLICY).spec.observation.robot)
        controller = Controller(None, robot, ControllerConfig(mode="model"))
    else:
        controller = Controller.from_pretrained(POLICY, config=ControllerConfig(mode=mode))
    config = ClosedLoopConfig(duration_s=duration, thresholds_mm=tuple(args.thresholds))
    results: list[EpisodeResult] = []
    rows: list[dict[str, Any]] = []
    started = time.perf_counter()
    with ClosedLoop(controller, config) as loop:
        bar = tqdm(range(args.scenes), desc=f"{mode} ({duration:g} s)", unit="scene", disable=args.no_progress)
        for k in bar:
            seed = EVAL_SEED_BASE + k
            result = loop.run(scene_for_seed(seed, controller.robot), seed=seed)
            results.append(result)
            row = result.to_dict()
            row["success_within"] = {f"{t:g}mm_{b:g}s": _within(result, t, b) for t in result.success for b in budgets}
            rows.append(row)
            summary = controller_summary(results, budgets)
            summary["first_step_ms_before_warm_up"] = 1e3 * loop.first_step_s  # numba kernels load or compile
            bar.set_postfix_str(
                f"2mm {100 * summary['success_rate'][f'2mm_within_{args.duration:g}s']:.0f} %, "
                f"50mm {100 * summary['success_rate'][f'50mm_within_{args.duration:g}s']:.0f} %, "
                f"contacts {sum(r.contact for r in results)}"
            )
            report.update(mode, summary, rows, time.perf_counter() - started)


def run_env_mode(args: argparse.Namespace, report: Report, chunk: int = 10) -> None:
    policy = Policy.from_pretrained(POLICY)
    rows: list[dict[str, Any]] = []
    started = time.perf_counter()
    bar = tqdm(total=args.scenes, desc="env (unfiltered, physics)", unit="scene", disable=args.no_progress)
    for first in range(0, args.scenes, chunk):
        count = min(chunk, args.scenes - first)
        config = EvalConfig(episodes=count, seed=EVAL_SEED_BASE + first, env_kwargs={"mode": "physics"})
        rows.extend(env_row(ep, tuple(args.thresholds)) for ep in run_episodes(policy, config))
        bar.update(count)
        report.update("env", env_summary(rows), rows, time.perf_counter() - started)
    bar.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=200, help="scenes per mode (default 200)")
    parser.add_argument(
        "--modes", default=",".join(MODES), help=f"comma-separated, from {', '.join(MODES)} (default all)"
    )
    parser.add_argument("--duration", type=float, default=5.0, help="episode length [s] (default 5)")
    parser.add_argument("--hybrid-duration", type=float, default=10.0, help="hybrid episode length [s] (10)")
    parser.add_argument("--out", type=Path, default=RESULTS / "closed_loop.json", help="JSON report")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    args.modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    unknown = [m for m in args.modes if m not in MODES]
    if unknown or not args.modes:
        parser.error(f"--modes must name some of {', '.join(MODES)}. Got: {args.modes}")
    if args.scenes < 1:
        parser.error(f"--scenes must be >= 1. Got: {args.scenes}")
    if args.hybrid_duration < args.duration:
        parser.error(f"--hybrid-duration must be >= --duration. Got: {args.hybrid_duration} < {args.duration}")
    args.thresholds = (2.0, 50.0)
    words = sys.argv[1:] if argv is None else argv
    command = "python benchmarks/bench_closed_loop.py " + " ".join(shlex.quote(w) for w in words)
    report = Report(args.out, args, command.strip())
    report.write()
    for mode in args.modes:
        if mode == "env":
            run_env_mode(args, report)
        else:
            run_controller_mode(mode, args, report)
    report.data["complete"] = True
    report.data["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    report.write()
    print(json.dumps({"acceptance": report.data.get("acceptance", {}), "out": str(args.out)}, indent=2))
    for mode, entry in report.data["modes"].items():
        print(mode, json.dumps({k: entry["summary"].get(k) for k in ("scenes", "success_rate", "contact_rate")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
