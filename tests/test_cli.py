"""The command line: ``ippo-ctrl demo`` writes what it says."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ippo_ctrl.cli import main
from ippo_ctrl.training.rl.evaluate import EVAL_SEED_BASE, VALIDATION_SEED_BASE, success_at


def test_demo_writes_table_json_and_figure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One static scene and the moving-obstacle scene, hybrid mode, in closed loop in PyBullet."""
    args = ["demo", "--scenes", "1", "--seed", "1002", "--duration", "2.5", "--out", str(tmp_path)]
    assert main([*args, "--gif", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "final err [mm]" in printed and "step med/p99 [us]" in printed
    assert "2 scenes (hybrid mode): " in printed and "0 with contact" in printed
    report = json.loads((tmp_path / "demo.json").read_text())
    assert report["mode"] == "hybrid" and report["policy"] == "ur5e_reach_obstacles"
    rows = report["scenes"]
    assert [r["seed"] for r in rows] == [1002, 1003]
    assert [r["moving_obstacle"] for r in rows] == [False, True]
    assert len(rows[0]["obstacles"]) == 3 and len(rows[1]["obstacles"]) == 4
    static = rows[0]
    assert static["success"] == {"2mm": True, "50mm": True} and static["final_error_mm"] < 2.0
    for r in rows:
        assert not r["contact"] and r["tracking_ok"] and r["max_tracking_gap_rad"] < 1e-3
        assert r["min_clearance_mm"] >= 10.0 - 1e-3  # the table's clearance; obstacles keep 20 mm
        assert 0 < r["latency_us"]["median"] <= r["latency_us"]["p99"] <= r["latency_us"]["max"]
        assert sum(r["statuses"].values()) == 1250  # 2.5 s of 2 ms cycles
        assert 0 < r["max_joint_speed_rad_s"] <= 3.15
    png = (tmp_path / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000
    assert (tmp_path / "demo.gif").read_bytes()[:6] == b"GIF89a"


def test_help_and_bad_arguments() -> None:
    ok = subprocess.run([sys.executable, "-m", "ippo_ctrl.cli", "demo", "--help"], capture_output=True, text=True)
    assert ok.returncode == 0 and "--scenes" in ok.stdout and "--mode" in ok.stdout and "--gif" in ok.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "ippo_ctrl.cli", "demo", "--scenes", "0"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "must be >= 1" in bad.stderr


def test_train_then_eval_from_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    args = ["train", "--mode", "kinematic", "--steps", "2048", "--workers", "1", "--num-envs", "8", "--seed", "1"]
    args += ["--set", "rollout_steps=64", "--set", "minibatch_size=256", "--set", "checkpoint_every=2048"]
    args += ["--env-set", 'reward={"w_clearance": 1.0}', "--out", str(run), "--no-progress"]
    assert main(args) == 0
    record = json.loads((run / "train_result.json").read_text())
    assert record["steps"] == 2048 and record["config"]["seed"] == 1
    assert record["config"]["env_kwargs"] == {"reward": {"w_clearance": 1.0}, "mode": "kinematic"}
    assert record["command"].startswith("ippo-ctrl train --mode kinematic")
    assert main(["eval", "--policy", str(run / "policy"), "--episodes", "3", "--plot"]) == 0
    printed = capsys.readouterr().out
    assert "threshold [mm]  success [%]" in printed and "final error: mean" in printed
    result = json.loads((run / "policy" / "eval.json").read_text())
    assert result["episodes"] == 3 and len(result["thresholds"]) == 20
    assert (run / "policy" / "eval.png").is_file()
    assert main(["eval", "--policy", "no_such_policy"]) == 2  # a clear error, not a traceback
    # The snapshot of the last checkpoint is the exported policy; validation seeds are a flag away.
    snapshot = run / "snapshots" / "0000002048"
    assert (snapshot / "config.json").is_file() and (snapshot / "weights.npz").is_file()
    validation = tmp_path / "validation"
    args = ["eval", "--policy", str(snapshot), "--episodes", "2", "--seed", "2147600000", "--out", str(validation)]
    assert main(args) == 0
    assert json.loads((validation / "eval.json").read_text())["seeds"] == [2147600000, 2147600001]
    assert main(["eval", "--policy", str(snapshot), "--seed", "5"]) == 2  # a training seed: refused


def test_select_ranks_a_runs_snapshots_on_validation_seeds(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    args = ["train", "--mode", "kinematic", "--steps", "2048", "--workers", "1", "--num-envs", "8", "--seed", "2"]
    args += ["--set", "rollout_steps=64", "--set", "minibatch_size=256", "--set", "checkpoint_every=1024"]
    assert main([*args, "--out", str(run), "--no-progress"]) == 0
    assert main(["select", str(run), "--episodes", "3", "--threshold", "100"]) == 0
    assert "best: " in capsys.readouterr().out
    record = json.loads((run / "selection.json").read_text())
    assert sorted(r["name"] for r in record["ranked"]) == ["policy", "snapshots/0000001024", "snapshots/0000002048"]
    assert record["seeds"] == [VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + 2]
    keys = [(-r["success_at_threshold"], r["collision_rate"], r["final_error_mean_mm"]) for r in record["ranked"]]
    assert keys == sorted(keys)
    # Each row is what `ippo-ctrl eval` gives that policy on the same seeds.
    for row in record["ranked"]:
        out = tmp_path / "check" / row["name"]
        args = ["eval", "--policy", row["path"], "--episodes", "3", "--seed", str(VALIDATION_SEED_BASE)]
        assert main([*args, "--out", str(out)]) == 0
        result = json.loads((out / "eval.json").read_text())
        assert success_at(result, 100.0) == row["success_at_threshold"]
        assert success_at(result, 10.0) == row["success_at_10mm"]
        assert result["collision_rate"] == row["collision_rate"]
        assert result["final_error_mm"]["mean"] == pytest.approx(row["final_error_mean_mm"], rel=1e-12)
    # --min-steps leaves out the snapshots trained for less.
    assert main(["select", str(run), "--episodes", "2", "--min-steps", "1500"]) == 0
    kept = json.loads((run / "selection.json").read_text())
    assert sorted(r["name"] for r in kept["ranked"]) == ["policy", "snapshots/0000002048"]
    assert kept["min_steps"] == 1500
    assert main(["select", str(run), "--min-steps", "1e4"]) == 2
    assert "no snapshot" in capsys.readouterr().err
    # Choosing on the protocol's seeds is refused, and so is a folder without snapshots, each with a clear error.
    assert main(["select", str(run), "--seed", str(EVAL_SEED_BASE + 100)]) == 2
    assert "overlap the protocol's" in capsys.readouterr().err
    assert main(["select", str(tmp_path / "check")]) == 2
    assert "no snapshots" in capsys.readouterr().err


def test_eval_scores_a_layered_policy_with_and_without_its_layer(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--network-alone`` leaves the clearance layer out (and is refused for a policy without one)."""
    assert main(["eval", "--policy", "ur5e_reach", "--episodes", "1", "--network-alone"]) == 2
    assert "has no clearance layer" in capsys.readouterr().err
    out = tmp_path / "eval"
    args = ["eval", "--policy", "ur5e_reach_obstacles", "--episodes", "3", "--mode", "kinematic"]
    assert main([*args, "--out", str(out / "layered")]) == 0
    assert main([*args, "--out", str(out / "alone"), "--network-alone"]) == 0
    assert "(network alone)" in capsys.readouterr().out
    layered = json.loads((out / "layered" / "eval.json").read_text())
    alone = json.loads((out / "alone" / "eval.json").read_text())
    assert layered["episodes"] == alone["episodes"] == 3
    assert layered["final_error_mm"] != alone["final_error_mm"]  # the layer changes some of the steps


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    """``ippo-ctrl --version`` and ``python -m ippo_ctrl --version`` print the package's version and exit 0."""
    import ippo_ctrl

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"ippo-ctrl {ippo_ctrl.__version__}"
    result = subprocess.run([sys.executable, "-m", "ippo_ctrl", "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip() == f"ippo-ctrl {ippo_ctrl.__version__}"


def test_a_command_without_its_extra_names_the_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from ippo_ctrl import cli

    def missing(args: object) -> int:
        raise ModuleNotFoundError("No module named 'pybullet'", name="pybullet")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    parser._subparsers._group_actions[0].choices["demo"].set_defaults(func=missing)  # type: ignore[union-attr]
    assert cli.main(["demo"]) == 2
    err = capsys.readouterr().err
    assert "pybullet is not installed" in err and "pip install 'ippo-ctrl[sim]'" in err
