"""The controller's safety property over many seeded examples, without Hypothesis (issue 20, issue 25).

``tests/test_controller_properties.py`` draws its examples with Hypothesis, stops at the first broken
invariant and shrinks it; CI runs 20 examples. This runs the same examples (``run_example``: the adversaries,
the moving obstacles aimed at the arm, the independent clearance oracle and the motion-consistency checks of
that module) for every combination with moving obstacles, ``--seeds`` seeds each, and records every broken
invariant instead of stopping: the share of examples that break one, per combination and per obstacle speed,
and each failure's seed, mode and message (rerun one with ``run_example`` and that seed). Example ``i`` of a
combination uses seed ``(i * 7919 + 1_000_003 * index of the combination) mod 2^31`` and mode ``hybrid`` for
odd ``i``, ``policy`` for even. Writes ``--out`` (default ``benchmarks/results/property_sweep.json``).

    python benchmarks/property_sweep.py --seeds 5      # 30 examples, a check
    python benchmarks/property_sweep.py                # 60 seeds: 300 examples, about an hour here
"""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from _report import code_state, load_average, machine, write_json  # benchmarks/_report.py, on sys.path
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
import test_controller_properties as properties  # noqa: E402  (the tests' own examples and oracle)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=60, help="examples per combination")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "property_sweep.json")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    policy = properties.Adversary.make(Path(tempfile.mkdtemp()), observation_size=19)
    combos = [c for c in properties.COMBOS if c[1] == "moving"]
    loads = [load_average()]
    started = time.perf_counter()
    rows: list[dict[str, Any]] = []
    jobs = [(i, kind, obstacles) for i in range(args.seeds) for kind, obstacles in combos]
    for i, kind, obstacles in tqdm(jobs, disable=args.no_progress, desc="examples"):
        seed = (i * 7919 + 1_000_003 * properties.COMBOS.index((kind, obstacles))) % 2**31
        mode = "hybrid" if i % 2 else "policy"
        speed = float(np.random.default_rng(seed).choice(properties.OBSTACLE_SPEEDS_M_S))  # run_example's draw
        outcome = properties.run_example(policy, seed, kind, obstacles, mode)
        rows.append({"seed": seed, "adversary": kind, "mode": mode, "speed_m_s": speed, "problem": outcome.problem})
    loads.append(load_average())

    def share(selected: list[dict[str, Any]]) -> dict[str, Any]:
        broken = sum(1 for r in selected if r["problem"])
        return {"examples": len(selected), "broken": broken, "share": round(broken / max(len(selected), 1), 4)}

    report = {
        "what": "the safety property of tests/test_controller_properties.py over seeded examples with moving "
        "obstacles; an example is broken when a command breaks a limit, a clearance while moving, or the "
        "motion's consistency (see benchmarks/property_sweep.py)",
        "command": shlex.join(["python", *sys.argv]),
        "machine": machine(),
        "load_average_1_5_15": loads,
        "code": code_state(),
        "wall_s": round(time.perf_counter() - started, 1),
        "all": share(rows),
        "by_adversary": {k: share([r for r in rows if r["adversary"] == k]) for k, _ in combos},
        "by_speed_m_s": {
            str(v): share([r for r in rows if r["speed_m_s"] == v]) for v in properties.OBSTACLE_SPEEDS_M_S
        },
        "failures": [r for r in rows if r["problem"]],
    }
    write_json(args.out, report)
    print(f"{report['all']['broken']} of {report['all']['examples']} examples broke an invariant; wrote {args.out}")


if __name__ == "__main__":
    main()
