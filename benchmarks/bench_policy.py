"""Time ``Policy.act`` on one observation (numpy, deterministic), for each shipped policy or a given folder.

Median over ``--repeats`` blocks of ``--calls`` calls; writes ``benchmarks/results/policy.json``. A policy with
a clearance layer (``ippo_ctrl.policy.clearance.ClearanceLayer``) is timed on the observations of its own
rollouts (validation seeds), since the layer's work depends on them: with the layer, the network alone
(``act_network``), and the calls where the layer changed the action.

    python benchmarks/bench_policy.py                      # every policy in policies/
    python benchmarks/bench_policy.py --policy runs/x/policy
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ippo_ctrl._resources import data_dir
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.training.rl.evaluate import VALIDATION_SEED_BASE, EvalConfig, eval_env_kwargs

RESULTS = Path(__file__).resolve().parent / "results"


def time_act(policy: Policy, calls: int, repeats: int, seed: int = 0) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    observations = list(rng.normal(size=(calls, policy.observation_size)))
    return _time_blocks(policy.act, observations, repeats)


def _time_blocks(act: Callable[[np.ndarray], np.ndarray], observations: list[np.ndarray], repeats: int) -> dict:
    blocks = []
    for _ in range(repeats):
        start = time.perf_counter()
        for obs in observations:
            act(obs)
        blocks.append((time.perf_counter() - start) / len(observations) * 1e6)
    return {"median_us": statistics.median(blocks), "min_us": min(blocks), "max_us": max(blocks)}


def rollout_observations(policy: Policy, calls: int) -> list[np.ndarray]:
    """``calls`` observations the policy meets in its own episodes (validation seeds, kinematic mode)."""
    import gymnasium as gym

    import ippo_ctrl  # noqa: F401  (registers the env ids)

    kwargs = eval_env_kwargs(policy, EvalConfig(seed=VALIDATION_SEED_BASE, env_kwargs={"mode": "kinematic"}))
    env = gym.make(policy.env_id, **kwargs)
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
    return {
        **_time_blocks(policy.act, observations, repeats),
        "network_alone": _time_blocks(policy.act_network, observations, repeats),
        "changed_fraction": len(changed) / len(observations),
        "changed_calls": _time_blocks(policy.act, changed, repeats) if changed else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path, action="append", default=[], help="policy folder (repeatable)")
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--out", type=Path, default=RESULTS / "policy.json")
    args = parser.parse_args()
    folders = args.policy or sorted(p for p in data_dir("policies").iterdir() if (p / "config.json").is_file())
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
        "target": "Policy.act <= 30 us per observation (issue 4)",
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    for name, r in results.items():
        print(f"{name}: act median {r['median_us']:.1f} us (min {r['min_us']:.1f}, max {r['max_us']:.1f})")
        if "network_alone" in r:
            changed = r["changed_calls"]
            print(
                f"  network alone {r['network_alone']['median_us']:.1f} us; the layer changed "
                f"{100 * r['changed_fraction']:.1f} % of the actions"
                + (f", those calls {changed['median_us']:.1f} us" if changed else "")
            )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
