"""What every benchmark records about the code it measured (shared by the scripts in this folder)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages, rounded to 0.01."""
    return [round(v, 2) for v in os.getloadavg()]


def machine(cpu_model: bool = False) -> dict[str, Any]:
    """Platform, Python, (with ``cpu_model`` the CPU's model name from /proc/cpuinfo,) CPU count, load average."""
    out: dict[str, Any] = {"platform": platform.platform(), "python": platform.python_version()}
    if cpu_model:
        out["cpu"] = ""
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    out["cpu"] = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
    return {**out, "cpus": os.cpu_count(), "load_average_1_5_15": load_average()}


def code_state() -> dict[str, Any]:
    """The commit and the files changed on top of it (a benchmark may measure work in progress)."""
    root = Path(__file__).resolve().parents[1]

    def git(*words: str) -> str:
        try:
            done = subprocess.run(["git", *words], cwd=root, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return ""
        return done.stdout.strip() if done.returncode == 0 else ""

    return {"commit": git("rev-parse", "HEAD"), "changed_files": git("status", "--porcelain").splitlines()}


def write_json(path: Path, data: dict[str, Any], indent: int = 1) -> None:
    """Write ``data`` to ``path`` whole or not at all (a temporary file, then a rename): a run stopped while
    writing leaves the previous report."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=indent) + "\n")
    tmp.replace(path)


def run_fresh(call: str, tree: Path, timeout_s: float, failed: dict[str, Any], tail: int = 1) -> dict[str, Any]:
    """``call``, a Python expression of this folder's modules (``"bench_cloud.child(100, ...)"``) whose value is
    JSON data, evaluated in a fresh interpreter that imports ``ippo_ctrl`` from ``tree`` (its own peak memory,
    no compiled state carried over); its value, or ``failed`` with an ``"error"``: the timeout, or the last
    ``tail`` lines of its standard error."""
    here = Path(__file__).resolve().parent
    module = call.split(".", 1)[0]
    code = (
        f"import sys, json; sys.path.insert(0, {str(tree)!r}); sys.path.insert(1, {str(here)!r}); "
        f"import {module}; print(json.dumps({call}))"
    )
    try:
        done = subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            cwd=str(tree),
        )
    except subprocess.TimeoutExpired:
        return {**failed, "error": f"timed out after {timeout_s} s"}
    if done.returncode != 0:
        return {**failed, "error": (done.stderr or "").strip().splitlines()[-tail:] or [f"exit {done.returncode}"]}
    return json.loads(done.stdout.strip().splitlines()[-1])
