"""Env steps per second of both reaching envs, physics and kinematic mode, one process and two processes.

For each env and mode:

* single: one ``gymnasium.make`` env stepped in this process;
* vectorised: ``--num-envs`` envs in two processes, this one and one worker (:class:`ippo_ctrl.envs.BatchedVectorEnv`),
  counted as env steps (``num_envs`` per vector step), and its ratio to single;
* the same ``BatchedVectorEnv`` with every env in this process (``num_processes=1``), and the two-process
  ratio to it: what the second process adds to the same envs (many env copies in one process step a little
  slower than one env alone, which keeps its data in the core's caches);
* for reference, Gymnasium's ``AsyncVectorEnv`` with two processes (one env each), and two single-env
  processes running at once without talking to each other: what two processes can get on this machine at
  all (its two virtual cores do not give twice one core's speed).

Actions are seeded uniform random (delta mode); episodes that end are reset, and resets count in the time,
as in training. Each figure is the median over ``--repeats`` timed blocks after a warm-up block; single and
vectorised blocks take turns, and each speed-up is the median of the per-round ratios. Writes
``benchmarks/results/env.json``. The machine is shared: before each env's measurements the script waits (up
to ``--wait-quiet`` s) until no other process uses the CPU, and it records any that did around them.

    python benchmarks/bench_env.py            # about a minute
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import ippo_ctrl  # noqa: F401  (registers the ids)
from ippo_ctrl.envs.vector import BatchedVectorEnv, limit_threads

RESULTS = Path(__file__).resolve().parent / "results"
IDS = ("ippo_ctrl/UR5eReach-v0", "ippo_ctrl/UR5eReachObstacles-v0")
MODES = ("physics", "kinematic")
TARGETS = {
    "physics single": ">= 1800 env steps/s (the authors' env: 179/s on this machine)",
    "kinematic single": ">= 5000 env steps/s",
    "vectorised, 2 processes": ">= 1.6 x single",
}


def _process_cpu_ticks() -> dict[int, tuple[str, int]]:
    """CPU time (clock ticks) and command of every process, from /proc (Linux; empty elsewhere)."""
    out = {}
    for entry in Path("/proc").iterdir() if Path("/proc/stat").exists() else ():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        out[int(entry.name)] = (cmd or stat.split("(", 1)[1].split(")")[0], int(fields[11]) + int(fields[12]))
    return out


def other_load(interval_s: float = 1.0) -> list[dict[str, Any]]:
    """Processes outside this benchmark that used more than 10 % of a core over ``interval_s``."""
    mine = {os.getpid(), *(int(p) for p in _children())}
    before = _process_cpu_ticks()
    time.sleep(interval_s)
    after = _process_cpu_ticks()
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    busy = []
    for pid, (cmd, ticks) in after.items():
        if pid in mine or pid not in before:
            continue
        share = (ticks - before[pid][1]) / tick / interval_s
        if share > 0.1:
            busy.append({"pid": pid, "command": cmd[:80], "cpu_share": round(share, 2)})
    return busy


def _children() -> list[str]:
    path = Path(f"/proc/{os.getpid()}/task/{os.getpid()}/children")
    return path.read_text().split() if path.exists() else []


def wait_until_quiet(max_wait_s: float) -> list[dict[str, Any]]:
    """Wait (up to ``max_wait_s``) until no other process uses the CPU; return what was still busy."""
    deadline = time.monotonic() + max_wait_s
    busy = other_load()
    while busy and time.monotonic() < deadline:
        print(f"waiting for a quiet machine: {[(b['command'][:40], b['cpu_share']) for b in busy]}", flush=True)
        time.sleep(10.0)
        busy = other_load()
    return busy


Block = tuple[Callable[[], None], int, Callable[[], None]]  # (run one block, env steps per block, close)


def _stats(rates: list[float], block_steps: int) -> dict[str, Any]:
    return {
        "median_steps_per_s": round(statistics.median(rates), 1),
        "min_steps_per_s": round(min(rates), 1),
        "max_steps_per_s": round(max(rates), 1),
        "repeats": len(rates),
        "steps_per_block": block_steps,
    }


def interleaved(
    blocks: dict[str, Block], repeats: int, also_vs: dict[str, str] | None = None
) -> dict[str, dict[str, Any]]:
    """Warm each block up once, then time them in turn, ``repeats`` rounds (so that a change in the machine's
    speed during the run affects all alike); per block the env steps/s statistics and, from the second on,
    the median over rounds of its rate divided by the first block's rate in the same round. ``also_vs``
    maps a block to another reference block: ``speedup_vs_<reference>`` is computed the same way."""
    for run, _, _ in blocks.values():
        run()
    rates: dict[str, list[float]] = {name: [] for name in blocks}
    for _ in range(repeats):
        for name, (run, steps, _) in blocks.items():
            start = time.perf_counter()
            run()
            rates[name].append(steps / (time.perf_counter() - start))
    first = next(iter(blocks))
    out = {}
    for name, (_, steps, close) in blocks.items():
        close()
        out[name] = _stats(rates[name], steps)
        if name != first:
            ratios = [r / base for r, base in zip(rates[name], rates[first], strict=True)]
            out[name]["speedup_vs_single"] = round(statistics.median(ratios), 2)
    for name, reference in (also_vs or {}).items():
        ratios = [r / base for r, base in zip(rates[name], rates[reference], strict=True)]
        out[name][f"speedup_vs_{reference}"] = round(statistics.median(ratios), 2)
    return out


def single_block(env_id: str, mode: str, steps: int, seed: int) -> Block:
    env = gym.make(env_id, mode=mode)
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-1, 1, size=(steps, 6)).astype(np.float32)

    def run() -> None:
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()

    return run, steps, env.close


def vector_block(venv: gym.vector.VectorEnv, vector_steps: int, seed: int) -> Block:
    venv.reset(seed=seed)
    n = venv.num_envs
    actions = np.random.default_rng(seed).uniform(-1, 1, size=(vector_steps, n, 6)).astype(np.float32)

    def run() -> None:
        for batch in actions:
            venv.step(batch)

    return run, vector_steps * n, venv.close


def single(env_id: str, mode: str, steps: int, repeats: int, seed: int) -> dict[str, Any]:
    """One env alone (used by :func:`two_independent`)."""
    return interleaved({"single": single_block(env_id, mode, steps, seed)}, repeats)["single"]


def _single_in_child(args: tuple[str, str, int, int, int]) -> float:
    limit_threads()
    return single(*args)["median_steps_per_s"]


def two_independent(env_id: str, mode: str, steps: int, repeats: int, seed: int) -> dict[str, Any]:
    """Two single-env processes at once, no communication: the most two processes get on this machine."""
    ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
    with ctx.Pool(2) as pool:
        rates = pool.map(_single_in_child, [(env_id, mode, steps, repeats, seed + i) for i in range(2)])
    return {"sum_of_medians_steps_per_s": round(sum(rates), 1), "per_process": [round(r, 1) for r in rates]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--physics-steps", type=int, default=2000, help="steps per timed block, single env")
    parser.add_argument("--kinematic-steps", type=int, default=5000, help="steps per timed block, single env")
    parser.add_argument("--num-envs-physics", type=int, default=32, help="envs in the 2-process vector env")
    parser.add_argument("--num-envs-kinematic", type=int, default=64, help="envs in the 2-process vector env")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-async", action="store_true", help="leave out Gymnasium's AsyncVectorEnv")
    parser.add_argument("--wait-quiet", type=float, default=600.0, help="wait up to this long [s] for other "
                        "processes to leave the CPU, before each env's measurements")  # fmt: skip
    parser.add_argument("--out", type=Path, default=RESULTS / "env.json")
    args = parser.parse_args()
    limit_threads()

    load_before = os.getloadavg()
    disturbed: dict[str, Any] = {}
    results: dict[str, Any] = {}
    for env_id in IDS:
        for mode in MODES:
            steps = args.physics_steps if mode == "physics" else args.kinematic_steps
            num_envs = args.num_envs_physics if mode == "physics" else args.num_envs_kinematic
            vector_steps = max(steps // num_envs, 10)
            name = f"{env_id.split('/')[1]} {mode}"
            busy_before = wait_until_quiet(args.wait_quiet)
            blocks = {
                "single": single_block(env_id, mode, steps, args.seed),
                "vectorised_2_processes": vector_block(
                    BatchedVectorEnv(env_id, num_envs, num_processes=2, env_kwargs={"mode": mode}),
                    vector_steps,
                    args.seed,
                ),
                "vectorised_1_process": vector_block(
                    BatchedVectorEnv(env_id, num_envs, num_processes=1, env_kwargs={"mode": mode}),
                    vector_steps,
                    args.seed,
                ),
            }
            if not args.skip_async:
                async_env = gym.vector.AsyncVectorEnv([lambda e=env_id, m=mode: gym.make(e, mode=m) for _ in range(2)])
                blocks["gymnasium_async_vector_env_2_processes"] = vector_block(
                    async_env, max(steps // 20, 20), args.seed
                )
            pairs = {"vectorised_2_processes": "vectorised_1_process"}
            entry: dict[str, Any] = interleaved(blocks, args.repeats, pairs)
            entry["vectorised_2_processes"].update(num_envs=num_envs, layout="this process + 1 worker process")
            entry["vectorised_1_process"].update(num_envs=num_envs, layout="every env in this process")
            if "gymnasium_async_vector_env_2_processes" in entry:
                entry["gymnasium_async_vector_env_2_processes"].update(num_envs=2, layout="2 workers, 1 env each")
            one, vec = entry["single"], entry["vectorised_2_processes"]
            ceiling = two_independent(env_id, mode, steps, args.repeats, args.seed)
            ceiling["speedup_vs_single"] = round(ceiling["sum_of_medians_steps_per_s"] / one["median_steps_per_s"], 2)
            entry["two_independent_processes"] = ceiling
            line = (
                f"{name:<32} single {one['median_steps_per_s']:9.0f}/s   "
                f"2 processes x {num_envs // 2} envs {vec['median_steps_per_s']:7.0f}/s "
                f"({vec['speedup_vs_single']:.2f}x; {vec['speedup_vs_vectorised_1_process']:.2f}x the same envs in one "
                f"process; two independent processes {ceiling['speedup_vs_single']:.2f}x)"
            )
            if "gymnasium_async_vector_env_2_processes" in entry:
                ref = entry["gymnasium_async_vector_env_2_processes"]
                line += f"   AsyncVectorEnv {ref['median_steps_per_s']:7.0f}/s ({ref['speedup_vs_single']:.2f}x)"
            print(line, flush=True)
            busy_after = other_load()
            if busy_before or busy_after:
                entry["other_processes_on_the_cpu"] = {"before": busy_before, "after": busy_after}
                disturbed[name] = entry["other_processes_on_the_cpu"]
            results[name] = entry
    load_after = os.getloadavg()

    out = {
        "benchmark": "bench_env",
        "command": "python benchmarks/bench_env.py",
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_implementation()} "
        f"{platform.python_version()}",
        "load_average_1min_before_after": [round(load_before[0], 2), round(load_after[0], 2)],
        "undisturbed": not disturbed,
        "env_step": {"dt_s": 0.05, "physics_substeps": 4, "physics_step_s": 0.0125, "solver_iterations": 50},
        "actions": "uniform random in [-1, 1]^6 (delta mode), seeded; episodes reset when they end",
        "targets": TARGETS,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    if disturbed:
        print(f"note: other processes used the CPU around these measurements: {sorted(disturbed)}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
