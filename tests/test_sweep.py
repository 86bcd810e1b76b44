"""The sweep runner: grid files, run order, statistics, and resuming a killed sweep on Ray."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.training.experiments.grid import load_grid
from ippo_ctrl.training.experiments.report import binomial_half_width, comparison_markdown, mean_ci, summarize, verdict

TINY = """
out = "out"
methods = {methods}
tasks = ["reach"]
seeds = {seeds}
budgets = [1024]
eval_episodes = 2

[ppo]
num_envs = 8
rollout_steps = 64
minibatch_size = 128
"""


def _grid_file(tmp_path: Path, methods: str = '["ppo", "a2c"]', seeds: str = "[0]", extra: str = "") -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(methods=methods, seeds=seeds) + extra)
    return path


def test_grid_parses_and_orders_seed_by_seed_cheapest_first(tmp_path: Path) -> None:
    grid = load_grid(_grid_file(tmp_path, methods='["sac", "ppo", "a2c"]', seeds="[1, 0]"))
    ids = [s.run_id for s in grid.runs()]
    assert ids == [f"reach-{m}-s{seed}-1024" for seed in (0, 1) for m in ("ppo", "a2c", "sac")]
    assert grid.out == (tmp_path / "out").resolve()
    spec = grid.runs()[0]
    shipped = json.loads((Path(__file__).parents[1] / "policies/ur5e_reach/config.json").read_text())
    assert spec.task.env_id == shipped["env_id"] and spec.task.env_kwargs == shipped["env_kwargs"]
    assert spec.ppo == {"num_envs": 8, "rollout_steps": 64, "minibatch_size": 128}


def test_a_method_can_have_budgets_of_its_own(tmp_path: Path) -> None:
    extra = "\n[method_budgets]\nsac = [512]\n"
    grid = load_grid(_grid_file(tmp_path, methods='["sac", "ppo"]', extra=extra))
    assert [s.run_id for s in grid.runs()] == ["reach-ppo-s0-1024", "reach-sac-s0-512"]
    assert grid.budgets_of("sac") == (512,) and grid.budgets_of("ppo") == (1024,)
    with pytest.raises(ConfigurationError, match="not in 'methods'"):
        load_grid(_grid_file(tmp_path, methods='["ppo"]', extra=extra))
    with pytest.raises(ConfigurationError, match="'sac'"):
        load_grid(_grid_file(tmp_path, methods='["sac"]', extra="\n[method_budgets]\nsac = [0]\n"))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('methods = ["ppo", "dqn"]\ntasks = ["reach"]\nseeds = [0]\nbudgets = [10]', "unknown methods"),
        ('methods = ["ppo"]\ntasks = ["walk"]\nseeds = [0]\nbudgets = [10]', "unknown task"),
        ('methods = ["ppo"]\ntasks = ["reach"]\nseeds = [0, 0]\nbudgets = [10]', "repeated"),
        ('methods = ["ppo"]\ntasks = ["reach"]\nseeds = []\nbudgets = [10]', "'seeds'"),
        ('methods = ["ppo"]\ntasks = ["reach"]\nseeds = [0]\nbudgets = [0]', "'budgets'"),
        ('methods = ["ppo"]\ntasks = ["reach"]\nseeds = [0]\nbudgets = [10]\nsteps = 3', "unknown grid keys"),
        ('methods = ["ppo"]\ntasks = ["reach"]\nseeds = [0]\nbudgets = [10]\n[task_settings.obstacles]', "not in"),
        ("methods = [", "cannot read"),
    ],
)
def test_grid_errors_name_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigurationError, match=message):
        load_grid(path)


def test_confidence_interval_and_verdicts() -> None:
    mean, half = mean_ci([1.0, 2.0, 3.0])
    # t(0.975, 2) = 4.3027; sd = 1; half-width = 4.3027 / sqrt(3)
    assert mean == pytest.approx(2.0) and half == pytest.approx(4.302653 / math.sqrt(3), rel=1e-5)
    assert math.isnan(mean_ci([5.0])[1])
    assert verdict((90.0, 2.0), (80.0, 3.0)) == "IPPO better"
    assert verdict((70.0, 2.0), (80.0, 3.0)) == "IPPO worse"
    assert verdict((80.0, 6.0), (75.0, 3.0)) == "within spread"
    assert verdict((80.0, math.nan), (75.0, 3.0)) == "n/a"
    assert binomial_half_width(0.5, 100) == pytest.approx(9.8) and binomial_half_width(0.0, 100) == 0.0


def _fake_run(method: str, seed: int, success: list[float]) -> dict:
    thresholds = [
        {"threshold_mm": t, "success_rate": s, "mean_steps_to_reach": 10.0 + seed}
        for t, s in zip((10.0, 20.0, 50.0), success, strict=True)
    ]
    final_error = {"mean": 5.0 + seed, "median": 1.0}
    return {
        "task": "reach",
        "method": method,
        "budget": 100,
        "seed": seed,
        "eval": {"episodes": 100, "thresholds": thresholds, "final_error_mm": final_error, "collision_rate": 0.0},
        "train": {"wall_time_s": 60.0, "steps_per_s": 100.0},
        "curve": [],
    }


def test_summary_and_table_from_hand_made_runs() -> None:
    runs = [_fake_run("ippo", s, [0.9, 0.95, 1.0]) for s in range(3)]
    runs += [_fake_run("ppo", s, [0.1 * s, 0.5, 1.0]) for s in range(3)]
    summary = summarize(runs)
    ppo = next(e for e in summary if e["method"] == "ppo")
    assert ppo["seeds"] == [0, 1, 2]
    assert ppo["thresholds"][0]["success_per_seed"] == pytest.approx([0.0, 10.0, 20.0])
    assert ppo["thresholds"][0]["success_percent"] == pytest.approx(10.0)
    # seeds that score alike: the interval is the pooled binomial one (300 episodes at 95 %), not zero
    ippo = next(e for e in summary if e["method"] == "ippo")
    assert ippo["thresholds"][1]["success_ci95"] == pytest.approx(100 * 1.96 * math.sqrt(0.95 * 0.05 / 300))
    assert ppo["final_error_mm"]["mean"] == pytest.approx(6.0)
    table = comparison_markdown({"grid": "g.toml", "finished": 6, "cells": 6, "missing": [], "summary": summary})
    row = next(line for line in table.splitlines() if line.startswith("| PPO |"))
    # IPPO 90/95/100 +- 0 against PPO 10 +- 24.8 / 50 +- 0 / 100 +- 0
    assert row.endswith("| IPPO better / IPPO better / within spread |")
    assert "- at 10 mm IPPO beats PPO; is within the spread of none; is beaten by none." in table
    assert "- at 50 mm IPPO beats none; is within the spread of PPO; is beaten by none." in table


def test_sweep_help_lists_its_options() -> None:
    done = subprocess.run([sys.executable, "-m", "ippo_ctrl.cli", "sweep", "--help"], capture_output=True, text=True)
    assert done.returncode == 0
    for option in ("--address", "--num-cpus", "--plot", "--report-only", "--dry-run"):
        assert option in done.stdout


def test_sweep_reports_a_bad_grid_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('methods = ["ppo"]\ntasks = ["reach"]\nseeds = [0]\nbudgets = [-5]')
    done = subprocess.run([sys.executable, "-m", "ippo_ctrl.cli", "sweep", str(path)], capture_output=True, text=True)
    assert done.returncode == 2 and "'budgets'" in done.stderr


def _wait_for(predicate, timeout: float) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.1)
    return False


def _sweep(grid: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ippo_ctrl.cli", "sweep", str(grid), "--num-cpus", "1", "--no-progress"]
    return subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_sweep_resumes_after_kill_without_redoing_finished_runs(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    pytest.importorskip("stable_baselines3")
    grid_path = _grid_file(tmp_path)
    runs = tmp_path / "out" / "runs"
    first, second = runs / "reach-ppo-s0-1024", runs / "reach-a2c-s0-1024"

    proc = _sweep(grid_path)
    try:
        assert _wait_for(lambda: (first / "result.json").is_file(), 180), "the first run did not finish"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver, its Ray instance and the worker running the next run
        proc.wait(30)
    assert not (second / "result.json").is_file(), "killed too late: the second run had finished"
    finished_before = (first / "result.json").read_bytes()
    mtime_before = (first / "result.json").stat().st_mtime_ns

    proc = _sweep(grid_path)
    output, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, output
    assert "1 finished, 1 to run" in output
    # the finished run was not redone: one attempt, the same result file
    assert len((first / "attempts.jsonl").read_text().splitlines()) == 1
    assert (first / "result.json").read_bytes() == finished_before
    assert (first / "result.json").stat().st_mtime_ns == mtime_before
    # the interrupted run was run (again) to the end
    assert (second / "result.json").is_file()
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    assert results["finished"] == 2 and results["missing"] == [] and results["failures"] == {}
    for run in results["runs"]:
        assert run["train"]["steps"] >= 1024
        assert run["train"]["cpu_time_s"] > 0  # the finishing attempt's process CPU time
        assert run["curve"] and run["curve"][-1]["step"] >= 1024  # learning curves from both trainers
        assert len(run["eval"]["thresholds"]) == 20 and run["eval"]["episodes"] == 2
    # a third start has nothing to do and says so
    again = subprocess.run(
        [sys.executable, "-m", "ippo_ctrl.cli", "sweep", str(grid_path), "--dry-run"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert "2 finished, 0 to run" in again.stdout


def test_a_run_that_fails_is_retried_and_each_error_recorded(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    pytest.importorskip("stable_baselines3")
    grid_path = _grid_file(tmp_path, methods='["a2c"]', extra="\n[sb3]\nno_such_setting = 1\n")
    cmd = [sys.executable, "-m", "ippo_ctrl.cli", "sweep", str(grid_path), "--num-cpus", "1", "--no-progress"]
    done = subprocess.run([*cmd, "--retries", "1"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 1, done.stdout + done.stderr
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    errors = results["retried"]["reach-a2c-s0-1024"]
    assert len(errors) == 2 and all("no_such_setting" in e for e in errors)  # the first try and one retry
    assert results["failures"]["reach-a2c-s0-1024"] == errors[-1]
    attempts = (tmp_path / "out" / "runs" / "reach-a2c-s0-1024" / "attempts.jsonl").read_text().splitlines()
    assert len(attempts) == 2


def test_a_baseline_continues_from_its_checkpoint(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    from ippo_ctrl.training.experiments.baselines import train_sb3

    grid = load_grid(_grid_file(tmp_path))
    task = grid.tasks[0]
    settings = {"net_arch": [32, 32], "learning_starts": 50, "batch_size": 32}
    out = tmp_path / "sac"
    _, first = train_sb3(
        "sac", task.env_id, task.env_kwargs, 300, 0, out, settings, log_every=100, checkpoint_every=100
    )
    assert first["steps"] == 300 and first["resumed_from"] == 0
    assert json.loads((out / "checkpoint.json").read_text())["steps"] == 300
    assert (out / "replay_buffer.pkl").is_file() and (out / "checkpoint.zip").is_file()
    policy, second = train_sb3(
        "sac", task.env_id, task.env_kwargs, 500, 0, out, settings, log_every=100, checkpoint_every=100
    )
    assert second["steps"] == 500 and second["resumed_from"] == 300
    assert second["wall_time_s"] > first["wall_time_s"]  # summed over both attempts
    assert policy.model.replay_buffer.size() == 500  # the buffer came back: 300 old + 200 new transitions
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [100, 200, 300, 400, 500]  # one curve, continued, no row twice
