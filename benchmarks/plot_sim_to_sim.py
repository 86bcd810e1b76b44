"""Draw the Sim-to-Sim figure (after the paper's Fig. 9) from ``benchmarks/results/sim_to_sim.json``.

Per mode: each scene's final TCP error in PyBullet against MuJoCo (log axes), and the histogram of the
per-scene gap. Writes ``docs/sim_to_sim.png``.

    python benchmarks/plot_sim_to_sim.py [--results PATH] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: Errors below this [mm] are drawn at it (log axes; the reached scenes end at 1e-4 mm and below).
FLOOR_MM = 1e-7


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "sim_to_sim.json")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "sim_to_sim.png")
    args = parser.parse_args()
    report = json.loads(args.results.read_text())
    modes = report["modes"]
    fig, axes = plt.subplots(2, len(modes), figsize=(6 * len(modes), 9), squeeze=False)
    for col, (mode, data) in enumerate(modes.items()):
        errors = data["per_scene_final_error_mm"]
        pb = np.maximum(np.asarray(errors["pybullet"], dtype=float), FLOOR_MM)
        mj = np.maximum(np.asarray(errors["mujoco"], dtype=float), FLOOR_MM)
        top, bottom = axes[0, col], axes[1, col]
        top.loglog(pb, mj, "o", alpha=0.7)
        span = [FLOOR_MM, max(pb.max(), mj.max()) * 2]
        top.plot(span, span, "k:", lw=1)
        top.set(
            xlabel="final TCP error in PyBullet [mm]",
            ylabel="final TCP error in MuJoCo [mm]",
            title=f"{mode}: {data['scenes']} scenes, mean gap {data['mean_abs_gap_mm']:.4f} mm",
        )
        top.grid(alpha=0.3, which="both")
        gap = np.abs(np.asarray(errors["pybullet"], dtype=float) - np.asarray(errors["mujoco"], dtype=float))
        bottom.hist(gap, bins=30, color="tab:orange")
        bottom.axvline(0.5, color="k", ls=":", lw=1, label="0.5 mm (the target for hybrid mode)")
        bottom.set(xlabel="|PyBullet - MuJoCo| final error per scene [mm]", ylabel="scenes", title=f"{mode}: gap")
        bottom.legend()
    fig.suptitle(f"Sim-to-Sim, {report['policy']} through the Controller ({report['duration_s']} s per scene)")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
