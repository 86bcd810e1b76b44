"""``ippo-ctrl sweep GRID.toml``: run a grid on Ray, resumably, and aggregate it into one JSON.

Each run is one Ray task asking for one CPU (a run is single-threaded: one torch thread, its envs in-process),
so Ray runs as many at once as the cluster has CPUs: a local instance by default (``num_cpus`` caps it), a
cluster with ``address`` (``"auto"`` or ``"ray://host:10001"``; every node needs ippo-ctrl installed and the
grid's output folder on a shared file system).

Resuming: a run whose ``result.json`` exists is finished and never redone; everything else is submitted. Kill
the sweep at any point (Ctrl-C, SIGKILL, a crashed node) and start it again with the same file: finished runs
stay, an interrupted run continues from its last checkpoint (our trainer's every 50,000 steps, a
baseline's every 20,000).
A run that raises, or whose worker dies, is started again (from its checkpoint) up to ``retries`` times; each
error is kept under ``retried`` in the results. A run that fails every try is reported under ``failures``, and
the others go on.

Output, in the grid's ``out`` folder: ``runs/<run id>/`` per run, ``results.json`` (every finished run, the
missing and failed ones, the per-(task, method, budget) summary over seeds) rewritten after every finished
run, and with ``plot`` the figures and the comparison table (``ippo_ctrl.training.experiments.report``).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.training.experiments.grid import Grid, RunSpec
from ippo_ctrl.training.experiments.runner import RESULT, result_path, run_one, write_json_atomic

RESULTS = "results.json"


def _load(path: Path) -> dict[str, Any]:
    import json

    return json.loads(path.read_text())


def aggregate(
    grid: Grid, failures: dict[str, str] | None = None, retried: dict[str, list[str]] | None = None
) -> dict[str, Any]:
    """Collect the finished runs of ``grid`` into ``<out>/results.json``; returns what it wrote."""
    from ippo_ctrl.training.experiments.report import summarize

    runs, missing = [], []
    for spec in grid.runs():
        path = result_path(grid.out, spec.run_id)
        if path.is_file():
            runs.append(_load(path))
        else:
            missing.append(spec.run_id)
    data = {
        "grid": str(grid.path),
        "generated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "cells": len(runs) + len(missing),
        "finished": len(runs),
        "missing": missing,
        "failures": dict(failures or {}),
        "retried": dict(retried or {}),
        "summary": summarize(runs),
        "runs": runs,
    }
    write_json_atomic(grid.out / RESULTS, data)
    return data


def _run_task(spec: RunSpec, out: str) -> str:
    """The Ray task: one run; returns its id (the result is on disk)."""
    run_one(spec, Path(out))
    return spec.run_id


def pending_runs(grid: Grid) -> list[RunSpec]:
    """The runs without a ``result.json``, in the grid's order."""
    return [s for s in grid.runs() if not (grid.out / "runs" / s.run_id / RESULT).is_file()]


def run_sweep(
    grid: Grid,
    address: str | None = None,
    num_cpus: int | None = None,
    progress: bool = True,
    retries: int = 2,
) -> dict[str, Any]:
    """Run every unfinished cell of ``grid`` on Ray; returns the aggregate (also in ``results.json``)."""
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the extra
        raise ConfigurationError("the sweep runs on Ray: pip install 'ippo-ctrl[sweep]'") from exc
    if num_cpus is not None and num_cpus < 1:
        raise ConfigurationError(f"num_cpus must be >= 1. Got: {num_cpus}")
    if retries < 0:
        raise ConfigurationError(f"retries must be >= 0. Got: {retries}")
    grid.out.mkdir(parents=True, exist_ok=True)
    todo = pending_runs(grid)
    total = len(grid.runs())
    failures: dict[str, str] = {}
    retried: dict[str, list[str]] = {}
    if not todo:
        return aggregate(grid)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=total - len(todo), unit="run", dynamic_ncols=True)
    init: dict[str, Any] = {"address": address, "include_dashboard": False, "logging_level": "warning"}
    if address is None:
        init["num_cpus"] = num_cpus
    ray.init(**init)
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(_run_task)
        refs = {task.remote(spec, str(grid.out)): spec for spec in todo}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            spec = refs.pop(done[0])
            run_id = spec.run_id
            try:
                ray.get(done[0])
            except Exception as exc:  # retried from its checkpoint, then reported; the others go on
                errors = retried.setdefault(run_id, [])
                errors.append(f"{type(exc).__name__}: {exc}")
                if len(errors) <= retries:
                    refs[task.remote(spec, str(grid.out))] = spec
                    continue
                failures[run_id] = errors[-1]
            aggregate(grid, failures, retried)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{run_id}{' FAILED' if run_id in failures else ''}")
    finally:
        if bar is not None:
            bar.close()
        ray.shutdown()
    return aggregate(grid, failures, retried)
