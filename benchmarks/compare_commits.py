"""Time ``Controller.step`` and ``Policy.act`` of this tree and of another commit, side by side in one run.

The other commit is checked out into a temporary git worktree; each round runs the same timing code (below,
public API only, so it runs on both trees) in a fresh process per tree, alternating, and on one core each:

* ``shipped_obstacles``: ``Controller.from_pretrained("ur5e_reach_obstacles")`` on its own robot among three
  obstacles near its path (``step_running`` of the ``ok``/``limited`` cycles; the policy-query cycles apart);
* ``random_mlp``: a random 2 x 256 actor (``Policy.random``) on the bare ``ur5e`` among the same obstacles;
* ``policy_act``: ``Policy.act`` of each shipped policy on observations of its own controller run.

Writes medians over rounds of each round's median and p99 to ``benchmarks/results/compare_commits.json``.

    python benchmarks/compare_commits.py --base HEAD~1 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"

TIMING = r"""
import json, sys, time
import numpy as np
from ippo_ctrl import Controller, RobotState, Sphere
try:
    from ippo_ctrl.scene.sampling import START_Q
except ImportError:
    from ippo_ctrl.scene import START_Q
try:
    from ippo_ctrl import Policy
except ImportError:
    from ippo_ctrl.rl.policy import Policy

cycles = int(sys.argv[1])
out = {}

def run(controller, offsets, name):
    q, qd = np.array(START_Q), np.zeros(6)
    tcp = controller.robot.tcp_position(q)
    controller.set_target(tcp + np.array([0.25, -0.35, -0.15]))
    controller.set_obstacles([Sphere(tcp + np.array(o), 0.05) for o in offsets])
    controller.warm_up()
    running, query, acts, observations = [], [], [], []
    for k in range(cycles):
        start = time.perf_counter()
        cmd = controller.step(RobotState(q, qd, k * 0.002))
        elapsed = time.perf_counter() - start
        if cmd.status in ("ok", "limited"):
            running.append(elapsed)
            if cmd.diagnostics.policy_queried:
                query.append(elapsed)
        q, qd = cmd.q, cmd.qd
    stats = lambda xs: [float(np.median(xs)) * 1e6, float(np.percentile(xs, 99)) * 1e6] if xs else [None, None]
    out[name] = {"running": len(running), "step_running_us": stats(running), "policy_query_us": stats(query)}

offsets = [[0.12, -0.18, -0.05], [0.05, -0.3, -0.2], [0.3, -0.1, 0.05]]
run(Controller.from_pretrained("ur5e_reach_obstacles"), offsets, "shipped_obstacles")
run(Controller(Policy.random(19, seed=3)), offsets, "random_mlp")
for name in ("ur5e_reach", "ur5e_reach_obstacles"):
    policy = Policy.from_pretrained(name)
    controller = Controller(policy)
    q = np.array(START_Q)
    tcp = controller.robot.tcp_position(q)
    controller.set_target(tcp + np.array([0.2, -0.3, -0.1]))
    if policy.observation_size > 16:
        controller.set_obstacles([Sphere(tcp + np.array(o), 0.05) for o in offsets])
    try:  # the controller's own observation (its signature differs between commits)
        obs = [controller._observation(q, controller.target)]
    except TypeError:
        obs = [controller._observation(q)]
    policy.act(obs[0])
    times = []
    for _ in range(3000):
        start = time.perf_counter()
        policy.act(obs[0])
        times.append(time.perf_counter() - start)
    out["policy_act_" + name] = {"us": [float(np.median(times)) * 1e6, float(np.percentile(times, 99)) * 1e6]}
print(json.dumps(out))
"""


def run_tree(root: Path, cycles: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-c", TIMING, str(cycles)], cwd=root, env=env, capture_output=True, text=True, check=False
    )
    if result.returncode != 0:
        raise SystemExit(f"timing failed in {root}:\n{result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def summarize(rounds: list[dict]) -> dict:
    """Per scene and figure, the median over rounds."""
    out: dict = {}
    for scene in rounds[0]:
        out[scene] = {}
        for key, value in rounds[0][scene].items():
            if isinstance(value, list):
                columns = [[r[scene][key][i] for r in rounds if r[scene][key][i] is not None] for i in range(2)]
                out[scene][key] = {
                    "median": float(np.median(columns[0])) if columns[0] else None,
                    "p99": float(np.median(columns[1])) if columns[1] else None,
                }
            else:
                out[scene][key] = value
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", default="HEAD~1", help="the commit to compare with (default HEAD~1)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--cycles", type=int, default=3000)
    parser.add_argument("--out", type=Path, default=RESULTS / "compare_commits.json")
    args = parser.parse_args()
    base_rev = subprocess.run(
        ["git", "rev-parse", args.base], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.strip()
    head_rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(base), base_rev], cwd=REPO, check=True)
        try:
            runs: dict[str, list[dict]] = {"base": [], "this_tree": []}
            for k in range(args.rounds):
                for name, root in (
                    (("base", base), ("this_tree", REPO))
                    if k % 2 == 0
                    else (
                        ("this_tree", REPO),
                        ("base", base),
                    )
                ):
                    runs[name].append(run_tree(root, args.cycles))
                    print(f"round {k + 1}/{args.rounds}: {name} done", file=sys.stderr)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=REPO, check=False)
    result = {
        "base": base_rev,
        "this_tree_head": head_rev.stdout.strip(),
        "rounds": args.rounds,
        "cycles": args.cycles,
        "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores",
        "load_average": os.getloadavg(),
        "base_summary": summarize(runs["base"]),
        "this_tree_summary": summarize(runs["this_tree"]),
        "raw": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({"base": result["base_summary"], "this_tree": result["this_tree_summary"]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
