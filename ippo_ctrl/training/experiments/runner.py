"""One run of a grid: train a method on a task, evaluate it with the paper's protocol, write ``result.json``.

A run's folder is ``<grid out>/runs/<run id>/``. ``result.json`` is written last, atomically (written to a
temporary name, then renamed), so its presence means the run finished: the sweep never redoes such a run. A run
killed before that starts again when the sweep resumes, from its last checkpoint: our trainer's
(``train/checkpoint.pt``, every 50,000 steps here) or a baseline's (``train/checkpoint.json``, every 20,000
steps). ``attempts.jsonl`` gets one line per start, so a resumed sweep can be checked for redone work.
``train.wall_time_s`` sums every attempt (it is carried in the checkpoints); ``train.cpu_time_s`` is the process
CPU time of the attempt that finished.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

from ippo_ctrl.training.experiments.grid import OWN_METHODS, RunSpec

RESULT = "result.json"
#: Our trainer checkpoints this often in a grid run (about every 20-40 s of training on this machine).
CHECKPOINT_EVERY = 50_000


def result_path(out: Path, run_id: str) -> Path:
    return out / "runs" / run_id / RESULT


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON so that a reader (or a crash) never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def _read_curve(path: Path) -> list[dict[str, float]]:
    keys = ("step", "wall_time_s", "mean_return", "success_rate", "mean_error_m", "collision_rate")
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [{k: row.get(k) for k in keys} for row in rows]


def _train_own(spec: RunSpec, folder: Path) -> tuple[Any, dict[str, Any]]:
    from ippo_ctrl.policy.policy import Policy
    from ippo_ctrl.training.rl.config import TrainConfig
    from ippo_ctrl.training.rl.trainer import CHECKPOINT, Trainer

    preset, overrides = OWN_METHODS[spec.method]
    settings = {"num_workers": 1, "checkpoint_every": CHECKPOINT_EVERY, **spec.ppo, **overrides}
    config = TrainConfig.preset(
        preset,
        env_id=spec.task.env_id,
        env_kwargs=spec.task.env_kwargs,
        total_steps=spec.budget,
        seed=spec.seed,
        **settings,
    )
    train_dir = folder / "train"
    result = Trainer(config, train_dir, resume=(train_dir / CHECKPOINT).is_file()).train(progress=False)
    stats = {"steps": result.steps, "wall_time_s": result.wall_time_s, "steps_per_s": result.steps_per_s}
    return Policy.load(train_dir / "policy"), {**stats, "config": config.to_dict()}


def run_one(spec: RunSpec, out: Path) -> dict[str, Any]:
    """Train and evaluate one cell; returns (and writes) its result."""
    from ippo_ctrl.training.rl.evaluate import EvalConfig, evaluate

    folder = out / "runs" / spec.run_id
    folder.mkdir(parents=True, exist_ok=True)
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    with (folder / "attempts.jsonl").open("a") as f:
        f.write(json.dumps({"started": started, "pid": os.getpid(), "host": platform.node()}) + "\n")
    cpu_start = time.process_time()
    if spec.method in OWN_METHODS:
        policy, train = _train_own(spec, folder)
    else:
        from ippo_ctrl.training.experiments.baselines import train_sb3

        policy, train = train_sb3(
            spec.method, spec.task.env_id, spec.task.env_kwargs, spec.budget, spec.seed, folder / "train", spec.sb3
        )
    train["cpu_time_s"] = time.process_time() - cpu_start
    evaluation = evaluate(policy, EvalConfig(episodes=spec.eval_episodes))
    result = {
        **spec.to_dict(),
        "started": started,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}",
        "train": train,
        "curve": _read_curve(folder / "train" / "metrics.jsonl"),
        "eval": evaluation,
    }
    write_json_atomic(folder / RESULT, result)
    return result
