"""What the slim install saves: disk size and import time of a core-only venv against the full development venv.

Creates a fresh venv, times ``pip install <repo>`` (the core alone, non-editable; pip uses its cache as it
finds it), then measures, for that venv and for the full one (``.venv``, all extras, editable):

* the size of ``site-packages`` on disk (``du``) and the number of installed distributions;
* the wall time of ``import ippo_ctrl`` in a fresh interpreter (median of ``--repeats`` runs after one
  warm-up round, the two venvs taking turns), and ``python -X importtime``'s cumulative figure for ``ippo_ctrl``;
* in the full venv also the import of the training layer (torch, Gymnasium), which the core never pays for.

Writes ``benchmarks/results/install.json``.

    python benchmarks/bench_install.py [--repeats 15] [--full-venv .venv]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _report import code_state, load_average, machine  # benchmarks/_report.py (this script's folder is on sys.path)

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
TIMED_IMPORT = "import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
#: The packages a robot PC does without; the core venv must have none of them.
UPPER_PACKAGES = ("torch", "pybullet", "mujoco", "gymnasium", "stable_baselines3", "ray", "matplotlib")


def site_packages(python: Path) -> Path:
    code = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    return Path(subprocess.run([python, "-c", code], check=True, capture_output=True, text=True).stdout.strip())


def du_mib(path: Path) -> float:
    """Disk use of ``path`` [MiB], as ``du -sk`` counts it."""
    out = subprocess.run(["du", "-sk", str(path)], check=True, capture_output=True, text=True).stdout
    return round(int(out.split()[0]) / 1024, 1)


def distributions(python: Path) -> list[str]:
    code = "import importlib.metadata as m; print('\\n'.join(sorted({d.metadata['Name'] for d in m.distributions()})))"
    return subprocess.run([python, "-c", code], check=True, capture_output=True, text=True).stdout.split()


def _timed_import(python: Path, module: str, cwd: Path) -> float:
    done = subprocess.run(
        [python, "-c", TIMED_IMPORT.format(module=module)], cwd=cwd, check=True, capture_output=True, text=True
    )
    return float(done.stdout.strip().splitlines()[-1])


def import_seconds(pythons: dict[str, Path], module: str, repeats: int, cwd: Path) -> dict[str, dict[str, float]]:
    """Wall time [s] of ``import module`` in a fresh interpreter of each venv: median, min and max of ``repeats``
    runs, the venvs taking turns (so that a change in the machine's load falls on both alike)."""
    runs: dict[str, list[float]] = {name: [] for name in pythons}
    for k in range(repeats + 1):
        for name, python in pythons.items():
            seconds = _timed_import(python, module, cwd)
            if k:  # the first round warms the disk cache
                runs[name].append(seconds)
    return {
        name: {"median": round(statistics.median(r), 4), "min": round(min(r), 4), "max": round(max(r), 4)}
        for name, r in runs.items()
    }


def importtime_ms(python: Path, module: str, cwd: Path) -> float:
    """``python -X importtime -c "import module"``: the cumulative time [ms] of ``module``'s own line."""
    done = subprocess.run(
        [python, "-X", "importtime", "-c", f"import {module}"], cwd=cwd, check=True, capture_output=True, text=True
    )
    for line in done.stderr.splitlines():
        parts = [p.strip() for p in line.removeprefix("import time:").split("|")]
        if len(parts) == 3 and parts[2] == module:
            return round(int(parts[1]) / 1000, 1)
    raise RuntimeError(f"no importtime line for {module}:\n{done.stderr[-2000:]}")


def measure(python: Path, cwd: Path) -> dict[str, Any]:
    site = site_packages(python)
    names = distributions(python)
    present = [n for n in UPPER_PACKAGES if any(d.lower().replace("-", "_") == n for d in names)]
    return {
        "site_packages_mib": du_mib(site),
        "distributions": len(names),
        "upper_packages_installed": present,
        "importtime_ippo_ctrl_ms": importtime_ms(python, "ippo_ctrl", cwd),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=15, help="timed imports per venv (default 15)")
    parser.add_argument("--full-venv", type=Path, default=REPO / ".venv", help="the full venv (default .venv)")
    parser.add_argument("--out", type=Path, default=RESULTS / "install.json")
    args = parser.parse_args()
    full_python = args.full_venv.resolve() / "bin" / "python"
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    host = machine(cpu_model=True)  # with the load average before the run
    with tempfile.TemporaryDirectory(prefix="ippo-core-") as tmp:
        work = Path(tmp)
        venv = work / "venv"
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        core_python = venv / "bin" / "python"
        start = time.perf_counter()
        pip = [core_python, "-m", "pip", "install", "-q", "--disable-pip-version-check", str(REPO)]
        subprocess.run(pip, check=True, capture_output=True, text=True)
        install_s = round(time.perf_counter() - start, 1)
        core = {"pip_install_s": install_s, **measure(core_python, work)}
        full = measure(full_python, work)
        timed = import_seconds({"core": core_python, "full": full_python}, "ippo_ctrl", args.repeats, work)
        core["import_ippo_ctrl_s"], full["import_ippo_ctrl_s"] = timed["core"], timed["full"]
        training = "ippo_ctrl.training.envs, ippo_ctrl.training.rl.trainer"
        full["import_training_layer_s"] = import_seconds({"full": full_python}, training, args.repeats, work)["full"]
    record = {
        "benchmark": "bench_install",
        "command": "python benchmarks/bench_install.py" + (f" --repeats {args.repeats}" if args.repeats != 15 else ""),
        "started": started,
        "machine": host,
        "load_average_after": load_average(),
        "code": code_state(),
        "target": "the core venv holds none of " + ", ".join(UPPER_PACKAGES),
        "meets_target": not core["upper_packages_installed"],
        "what": "core: a fresh venv with `pip install <repo>` (no extras, non-editable); full: the development "
        "venv from scripts/setup.sh (all extras, editable)",
        "core": core,
        "full": full,
        "size_ratio_full_over_core": round(full["site_packages_mib"] / core["site_packages_mib"], 2),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"core: {core['site_packages_mib']} MiB, {core['distributions']} distributions, pip install {install_s} s")
    print(f"full: {full['site_packages_mib']} MiB, {full['distributions']} distributions")
    for name, r in (("core", core), ("full", full)):
        t = r["import_ippo_ctrl_s"]
        print(f"{name}: import ippo_ctrl median {t['median']:.3f} s (min {t['min']:.3f}), "
              f"-X importtime {r['importtime_ippo_ctrl_ms']} ms")  # fmt: skip
    print(f"full: import of the training layer median {full['import_training_layer_s']['median']:.3f} s")
    print(f"wrote {args.out}")
    return 1 if core["upper_packages_installed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
