"""Time ``Policy.act`` on one observation (numpy, deterministic), for each shipped policy or a given folder.

Each call is timed on its own: median and 99th percentile over ``--repeats`` passes of ``--calls`` calls;
writes ``benchmarks/results/policy.json``. A policy with a clearance layer
(``ippo_ctrl.policy.clearance.ClearanceLayer``) is timed on the observations of its own rollouts (validation
seeds), since the layer's work depends on them: ``Policy.act`` (the network and the whole layer, whose table
and self rows come from its own collision query), the network alone (``act_network``), the layer as the
Controller applies it (``controller_layer``: the network and the obstacles' rows alone, which the observation
gives; the safety filter keeps the table and self pairs), and the calls where the layer changed the action.
``tcp_check`` times the check that an observation's TCP is the policy's robot's (forward kinematics of its
joints), which ``Policy.act`` runs on its first observation only.

    python benchmarks/bench_policy.py                      # every policy in policies/
    python benchmarks/bench_policy.py --policy runs/x/policy
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ippo_ctrl._resources import data_dir
from ippo_ctrl.policy import folder as policy_folder
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.training.rl.evaluate import VALIDATION_SEED_BASE

RESULTS = Path(__file__).resolve().parent / "results"


def time_act(policy: Policy, calls: int, repeats: int) -> dict[str, Any]:
    """:meth:`Policy.act` on the observations of the policy's own rollouts, and the TCP check."""
    observations = rollout_observations(policy, calls)
    return {**_time_calls(policy.act, observations, repeats), "tcp_check": _time_tcp_check(policy, observations)}


def _time_calls(act: Callable[[np.ndarray], object], observations: list[np.ndarray], repeats: int) -> dict:
    """Per-call times [us] of ``act`` over ``repeats`` passes of ``observations`` (after one untimed pass)."""
    for obs in observations:
        act(obs)
    times = []
    clock = time.perf_counter_ns
    for _ in range(repeats):
        for obs in observations:
            start = clock()
            act(obs)
            times.append(clock() - start)
    us = np.asarray(times) / 1e3
    return {
        "calls": int(us.size),
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "mean_us": float(us.mean()),
    }


def _time_tcp_check(policy: Policy, observations: list[np.ndarray]) -> dict:
    """The first-observation TCP check's cost per call, were it run on every call."""
    robot = RobotModel.from_name(policy.spec.observation.robot)
    spec = policy.spec.observation
    return _time_calls(lambda obs: spec.tcp_error_m(obs, robot), observations, 1)


def rollout_observations(policy: Policy, calls: int) -> list[np.ndarray]:
    """``calls`` observations the policy meets in its own episodes (validation seeds, kinematic mode)."""
    env = policy.make_env(mode="kinematic")
    observations: list[np.ndarray] = []
    episode = 0
    while len(observations) < calls:
        obs, _ = env.reset(seed=VALIDATION_SEED_BASE + episode)
        episode += 1
        done = False
        while not done and len(observations) < calls:
            observations.append(np.asarray(obs, dtype=np.float64))
            obs, _, terminated, truncated, _ = env.step(policy.act(observations[-1]))
            done = terminated or truncated
    env.close()
    return observations


def time_layered_act(policy: Policy, calls: int, repeats: int) -> dict[str, Any]:
    """:meth:`Policy.act` with its clearance layer, on its own rollouts' observations (see the module doc)."""
    observations = rollout_observations(policy, calls)
    changed = [obs for obs in observations if not np.array_equal(policy.act(obs), policy.act_network(obs))]
    layer = dataclasses.replace(policy.clearance_layer, robot="")  # Controller.clearance_layer

    def controller_layer(obs: np.ndarray) -> np.ndarray:
        return layer.apply(obs, policy.act_network(obs))

    return {
        **_time_calls(policy.act, observations, repeats),
        "network_alone": _time_calls(policy.act_network, observations, repeats),
        "controller_layer": _time_calls(controller_layer, observations, repeats),
        "changed_fraction": len(changed) / len(observations),
        "changed_calls": _time_calls(policy.act, changed, repeats) if changed else None,
        "tcp_check": _time_tcp_check(policy, observations),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path, action="append", default=[], help="policy folder (repeatable)")
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--out", type=Path, default=RESULTS / "policy.json")
    args = parser.parse_args()
    folders = args.policy or sorted(p for p in data_dir("policies").iterdir() if policy_folder.is_policy_folder(p))
    if not folders:
        parser.error("no policy folders found; pass --policy")
    results = {}
    for folder in folders:
        policy = Policy.load(folder)
        results[folder.name if folder.parent.name == "policies" else str(folder)] = {
            "observation_size": policy.observation_size,
            **(
                time_act(policy, args.calls, args.repeats)
                if policy.clearance_layer is None
                else time_layered_act(policy, args.calls, args.repeats)
            ),
        }
    out = {
        "benchmark": "bench_policy",
        "command": "python benchmarks/bench_policy.py",
        "machine": f"{platform.machine()} {platform.python_implementation()} {platform.python_version()}",
        "target": "Policy.act <= 30 us per observation, <= 150 us with a clearance layer (issue 19)",
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    for name, r in results.items():
        print(f"{name}: act median {r['median_us']:.1f} us, p99 {r['p99_us']:.1f} us")
        if "network_alone" in r:
            changed = r["changed_calls"]
            print(
                f"  network alone {r['network_alone']['median_us']:.1f} us (p99 {r['network_alone']['p99_us']:.1f}); "
                f"as the Controller applies the layer {r['controller_layer']['median_us']:.1f} us "
                f"(p99 {r['controller_layer']['p99_us']:.1f}); the layer changed "
                f"{100 * r['changed_fraction']:.1f} % of the actions"
                + (f", those calls {changed['median_us']:.1f} us (p99 {changed['p99_us']:.1f})" if changed else "")
            )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
