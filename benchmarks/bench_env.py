"""Env steps per second of both reaching envs, physics and kinematic mode, one process and two processes.

For each env and mode:

* single: one ``gymnasium.make`` env stepped in this process (a reaching env's step is its batched step,
  ``UR5eReachEnv.step_batch``, of one env);
* two independent processes: this process and a helper each step one env at the same time, without talking to
  each other: what two processes can get on this machine at that moment at all (its two virtual cores do not
  always give twice one core's speed), measured in the same rounds as the rest;
* vectorised: for each ``--num-envs-*`` value, that many envs in two processes, this one and one worker
  (:class:`ippo_ctrl.training.envs.BatchedVectorEnv`), counted as env steps (``num_envs`` per vector
  step), and its ratio to single; ``vectorised_2_processes`` repeats the best of them;
* the same ``BatchedVectorEnv`` with every env in this process (``num_processes=1``), and the two-process
  ratio to it: what the second process adds to the same envs. Its ratio to single is what the batched step
  alone gives (a group of reaching envs steps in one ``UR5eReachEnv.step_batch`` call; more envs per call
  share more of the arithmetic, while their data outgrows the core's caches);
* for reference, Gymnasium's ``AsyncVectorEnv`` with two processes (one env each).

Actions are seeded uniform random (delta mode); episodes that end are reset, and resets count in the time,
as in training. Each figure is the median over ``--repeats`` timed blocks after a warm-up block; the blocks
take turns (short blocks, many rounds: this host's speed swings by up to 1.6x within seconds), and each
speed-up is the median of the per-round ratios. Writes ``benchmarks/results/env.json``. The machine is
shared: before each env's measurements the script waits (up to ``--wait-quiet`` s) until no other process
uses the CPU, and it records any that did around them.

    python benchmarks/bench_env.py            # about four minutes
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
from ippo_ctrl.training.envs.vector import BatchedVectorEnv, limit_threads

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


#: (run one block, env steps per block, close). A block whose run returns a number reports that as its rate.
Block = tuple[Callable[[], float | None], int, Callable[[], None]]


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
            rate = run()
            rates[name].append(steps / (time.perf_counter() - start) if rate is None else rate)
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


def _helper(conn: Any, env_id: str, mode: str, steps: int, seed: int) -> None:
    """Step a single env one block per request and answer with its rate, until asked to stop (None)."""
    limit_threads()
    run, n, close = single_block(env_id, mode, steps, seed)
    try:
        while conn.recv() is not None:
            start = time.perf_counter()
            run()
            conn.send(n / (time.perf_counter() - start))
    finally:
        close()


def two_independent_block(env_id: str, mode: str, steps: int, seed: int) -> Block:
    """A helper process and this one each step their own env for one block at the same time; the rate is the
    sum of the two."""
    ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_helper, args=(child, env_id, mode, steps, seed + 1), daemon=True)
    proc.start()
    mine, n, close_mine = single_block(env_id, mode, steps, seed)

    def run() -> float:
        parent.send(True)
        start = time.perf_counter()
        mine()
        rate = n / (time.perf_counter() - start)
        return rate + float(parent.recv())

    def close() -> None:
        parent.send(None)
        proc.join(timeout=10)
        close_mine()

    return run, 2 * n, close


def measure(env_id: str, mode: str, steps: int, counts: list[int], repeats: int, seed: int, with_async: bool) -> dict:
    """Every figure of one env and mode (see the module docstring), from one interleaved run."""
    blocks = {
        "single": single_block(env_id, mode, steps, seed),
        "two_independent_processes": two_independent_block(env_id, mode, steps, seed),
    }
    pairs = {}
    for n in counts:
        vector_steps = max(steps // n, 5)
        blocks[f"vectorised_2_processes_{n}"] = vector_block(
            BatchedVectorEnv(env_id, n, num_processes=2, env_kwargs={"mode": mode}), vector_steps, seed
        )
        blocks[f"vectorised_1_process_{n}"] = vector_block(
            BatchedVectorEnv(env_id, n, num_processes=1, env_kwargs={"mode": mode}), vector_steps, seed
        )
        pairs[f"vectorised_2_processes_{n}"] = f"vectorised_1_process_{n}"
    if with_async:
        async_env = gym.vector.AsyncVectorEnv([lambda e=env_id, m=mode: gym.make(e, mode=m) for _ in range(2)])
        blocks["gymnasium_async_vector_env_2_processes"] = vector_block(async_env, max(steps // 20, 20), seed)
    raw = interleaved(blocks, repeats, pairs)
    entry: dict[str, Any] = {"single": raw["single"], "two_independent_processes": raw["two_independent_processes"]}
    two: dict[str, Any] = {}
    one: dict[str, Any] = {}
    for n in counts:
        two[str(n)] = {**raw[f"vectorised_2_processes_{n}"], "layout": f"this process + 1 worker, {n // 2} envs each"}
        speedup = two[str(n)].pop(f"speedup_vs_vectorised_1_process_{n}")
        two[str(n)]["speedup_vs_vectorised_1_process"] = speedup
        one[str(n)] = {**raw[f"vectorised_1_process_{n}"], "layout": f"all {n} envs in this process"}
    best = max(two, key=lambda n: two[n]["speedup_vs_single"])
    entry["vectorised_2_processes"] = {"num_envs": int(best), **two[best]}
    entry["vectorised_2_processes_by_num_envs"] = two
    entry["vectorised_1_process_by_num_envs"] = one
    if with_async:
        ref = raw["gymnasium_async_vector_env_2_processes"]
        entry["gymnasium_async_vector_env_2_processes"] = {**ref, "num_envs": 2, "layout": "2 workers, 1 env each"}
    return entry


def _counts(text: str) -> list[int]:
    counts = [int(x) for x in text.split(",") if x.strip()]
    if not counts or any(n < 2 or n % 2 for n in counts):
        raise argparse.ArgumentTypeError(f"expected even env counts >= 2, comma-separated. Got: {text!r}")
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--physics-steps", type=int, default=960, help="steps per timed block, single env")
    parser.add_argument("--kinematic-steps", type=int, default=3840, help="steps per timed block, single env")
    parser.add_argument("--num-envs-physics", type=_counts, default=[8, 16, 32], help="env counts of the 2-process "
                        "vector env, comma-separated")  # fmt: skip
    parser.add_argument("--num-envs-kinematic", type=_counts, default=[16, 32, 64], help="the same, kinematic mode")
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
            counts = args.num_envs_physics if mode == "physics" else args.num_envs_kinematic
            name = f"{env_id.split('/')[1]} {mode}"
            busy_before = wait_until_quiet(args.wait_quiet)
            entry = measure(env_id, mode, steps, counts, args.repeats, args.seed, not args.skip_async)
            one, vec = entry["single"], entry["vectorised_2_processes"]
            ceiling = entry["two_independent_processes"]
            line = (
                f"{name:<32} single {one['median_steps_per_s']:9.0f}/s   "
                f"2 processes x {vec['num_envs'] // 2} envs {vec['median_steps_per_s']:7.0f}/s "
                f"({vec['speedup_vs_single']:.2f}x; {vec['speedup_vs_vectorised_1_process']:.2f}x the same envs in one "
                f"process; two independent processes {ceiling['speedup_vs_single']:.2f}x)"
            )
            others = ", ".join(
                f"{n}: {v['speedup_vs_single']:.2f}x" for n, v in entry["vectorised_2_processes_by_num_envs"].items()
            )
            line += f"   by num_envs {others}"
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
