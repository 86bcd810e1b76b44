"""The paper's evaluation protocol (Sec. IV-A, Fig. 6 b/e, Fig. 9, Fig. 11), on our envs.

The paper tests 20 success thresholds from 5 to 100 mm with 100 random targets each; an episode succeeds at a
threshold when the end-effector gets within it during the episode (100 steps) and, with obstacles, without a
collision before. A deterministic policy from the same start and scene follows the same path whatever the
threshold, so one episode answers every threshold: success at tau if some step t has error < tau and no
collision happened at or before t. We therefore run ``episodes`` (default 500, all seeded from
``EVAL_SEED_BASE`` upward, a range the trainer never uses) and score each against all 20 thresholds: every
threshold sees at least 100 targets, as the paper asks.

Reported per threshold: success rate, mean steps to reach (successful episodes); overall: final error (the
error when the episode ends: at the env's own 1 mm termination, a collision, or after 100 steps) mean, std and
median, and the collision rate.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.policy import folder as policy_folder
from ippo_ctrl.training.envs.policy_env import env_settings, make_env

#: The paper's 20 thresholds [mm]: 5, 10, ..., 100.
THRESHOLDS_MM = tuple(float(t) for t in np.linspace(5.0, 100.0, 20))
#: Training resets use the seeds below this (``ippo_ctrl.training.rl.trainer._reset_seeds``); evaluation the
#: ones from it.
TRAINING_SEEDS_END = 2**31
#: First evaluation seed of the protocol.
EVAL_SEED_BASE = TRAINING_SEEDS_END + 12_345
#: Episodes of the protocol's evaluation (its seeds: ``EVAL_SEED_BASE`` and the next ``PROTOCOL_EPISODES - 1``).
PROTOCOL_EPISODES = 500
#: First seed of the validation range on which :func:`rank_snapshots` chooses among a run's snapshots: neither
#: training nor protocol seeds, so the policy finally scored on the protocol's seeds was not chosen on them.
VALIDATION_SEED_BASE = 2_147_600_000


class Evaluable(Protocol):
    """What the protocol needs of a policy: our :class:`Policy`, or a baseline's adapter."""

    env_id: str
    env_kwargs: dict[str, Any]
    observation_size: int

    def act(self, obs: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class EvalConfig:
    """How to evaluate.

    Attributes:
        episodes: Episodes (targets) scored against every threshold; >= 100 as the paper asks.
        thresholds_mm: Success thresholds [mm].
        seed: Seed of the first episode; episode k uses ``seed + k``; >= :data:`TRAINING_SEEDS_END` (never a
            training seed). Another range than the default validates, e.g. to choose among a run's snapshots.
        env_id: Gymnasium id; default: the one the policy was trained on.
        env_kwargs: Overrides of the policy's env settings (e.g. ``{"mode": "physics"}``).
        allow_mismatch: Run a policy in an env whose robot, TCP, observation or actions differ from the
            policy's own (:func:`~ippo_ctrl.training.envs.policy_env.check_env`) with a warning, instead
            of raising.
    """

    episodes: int = PROTOCOL_EPISODES
    thresholds_mm: tuple[float, ...] = THRESHOLDS_MM
    seed: int = EVAL_SEED_BASE
    env_id: str | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    allow_mismatch: bool = False

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigurationError(f"EvalConfig.episodes must be >= 1. Got: {self.episodes}")
        if self.seed < TRAINING_SEEDS_END:
            raise ConfigurationError(
                f"EvalConfig.seed must be >= {TRAINING_SEEDS_END} (training resets use the seeds below). "
                f"Got: {self.seed}"
            )
        if not self.thresholds_mm or min(self.thresholds_mm) <= 0:
            raise ConfigurationError(f"EvalConfig.thresholds_mm must be positive. Got: {self.thresholds_mm}")


def eval_env_kwargs(policy: Evaluable, config: EvalConfig) -> dict[str, Any]:
    """The env settings the protocol runs with (:func:`ippo_ctrl.training.envs.policy_env.env_settings`)."""
    return env_settings(policy, config.env_id, config.env_kwargs)


def run_episodes(policy: Evaluable, config: EvalConfig) -> list[dict[str, Any]]:
    """Roll the deterministic policy out; per episode the error trace [m] and the step of the first collision."""
    env = make_env(policy, config.env_id, config.allow_mismatch, **config.env_kwargs)
    episodes = []
    try:
        for k in range(config.episodes):
            obs, info = env.reset(seed=config.seed + k)
            errors, collision_step = [], None
            start = time.perf_counter()
            done = False
            while not done:
                obs, _, terminated, truncated, info = env.step(policy.act(np.asarray(obs, dtype=np.float64)))
                errors.append(float(info["error"]))
                if info.get("collision") and collision_step is None:
                    collision_step = len(errors) - 1
                done = terminated or truncated
            episodes.append(
                {
                    "seed": config.seed + k,
                    "errors": errors,
                    "collision_step": collision_step,
                    "wall_s": time.perf_counter() - start,
                }
            )
    finally:
        env.close()
    return episodes


def score(episodes: list[dict[str, Any]], thresholds_mm: tuple[float, ...]) -> dict[str, Any]:
    """Success, steps to reach and final errors from episode traces (see the module docstring)."""
    per_threshold = []
    for tau_mm in thresholds_mm:
        tau = tau_mm / 1000.0
        successes, steps = 0, []
        for ep in episodes:
            errors = np.asarray(ep["errors"])
            hits = np.flatnonzero(errors < tau)
            if hits.size == 0:
                continue
            first = int(hits[0])
            if ep["collision_step"] is not None and ep["collision_step"] <= first:
                continue
            successes += 1
            steps.append(first + 1)
        per_threshold.append(
            {
                "threshold_mm": tau_mm,
                "success_rate": successes / len(episodes),
                "mean_steps_to_reach": float(np.mean(steps)) if steps else math.nan,
            }
        )
    final = np.array([ep["errors"][-1] for ep in episodes]) * 1000.0
    collided = [ep for ep in episodes if ep["collision_step"] is not None]
    return {
        "episodes": len(episodes),
        "thresholds": per_threshold,
        "final_error_mm": {
            "mean": float(final.mean()),
            "std": float(final.std()),
            "median": float(np.median(final)),
            "p90": float(np.quantile(final, 0.9)),
        },
        "collision_rate": len(collided) / len(episodes),
    }


def success_at(result: dict[str, Any], threshold_mm: float) -> float:
    """The success rate at one of the evaluated thresholds."""
    for row in result["thresholds"]:
        if abs(row["threshold_mm"] - threshold_mm) < 1e-9:
            return float(row["success_rate"])
    raise ConfigurationError(f"threshold {threshold_mm} mm was not evaluated")


def plot(result: dict[str, Any], episodes: list[dict[str, Any]], path: Path, title: str) -> None:
    """Success vs threshold (paper Fig. 6 b/e), steps to reach (Fig. 11) and the final-error histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    th = [r["threshold_mm"] for r in result["thresholds"]]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    axes[0].plot(th, [100 * r["success_rate"] for r in result["thresholds"]], "o-")
    axes[0].set(xlabel="threshold [mm]", ylabel="success rate [%]", ylim=(0, 105), title="success vs threshold")
    axes[0].grid(alpha=0.3)
    axes[1].plot(th, [r["mean_steps_to_reach"] for r in result["thresholds"]], "s-", color="tab:orange")
    axes[1].set(xlabel="threshold [mm]", ylabel="mean steps to reach", title="steps to reach")
    axes[1].grid(alpha=0.3)
    final = np.array([ep["errors"][-1] for ep in episodes]) * 1000.0
    axes[2].hist(np.clip(final, 0, 100), bins=50, color="tab:green")
    fe = result["final_error_mm"]
    axes[2].set(
        xlabel="final error [mm] (clipped at 100)",
        ylabel="episodes",
        title=f"final error: mean {fe['mean']:.1f}, median {fe['median']:.1f} mm",
    )
    fig.suptitle(f"{title}: {result['episodes']} episodes, collisions {100 * result['collision_rate']:.1f} %")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate(
    policy: Evaluable, config: EvalConfig = EvalConfig(), out: Path | None = None, plot_name: str | None = None
) -> dict[str, Any]:
    """Run the protocol; with ``out`` write ``eval.json`` (and ``eval.png`` when ``plot_name`` is given)."""
    start = time.perf_counter()
    episodes = run_episodes(policy, config)
    result = score(episodes, config.thresholds_mm)
    result["env_id"] = config.env_id or policy.env_id
    result["env_kwargs"] = eval_env_kwargs(policy, config)
    result["seeds"] = [config.seed, config.seed + config.episodes - 1]
    result["wall_time_s"] = time.perf_counter() - start
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.json").write_text(json.dumps(result, indent=2) + "\n")
        if plot_name is not None:
            plot(result, episodes, out / "eval.png", plot_name)
    return result


def rank_snapshots(
    run: Path,
    config: EvalConfig = EvalConfig(seed=VALIDATION_SEED_BASE),
    threshold_mm: float = 50.0,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    min_steps: int = 0,
) -> list[dict[str, Any]]:
    """Score every snapshot of a training run (``run/snapshots/*``, and ``run/policy`` if there) with ``config``.

    Returns one row per policy, best first: higher success at ``threshold_mm`` (where a collision before the
    threshold is a failure), then fewer collisions, then a lower mean final error. Each row holds ``name``
    (``snapshots/<steps>`` or ``policy``), ``path``, ``steps``, ``success_at_threshold``, ``success_at_10mm``,
    ``collision_rate`` and ``final_error_mean_mm``. ``on_result`` is called with each row as it is scored (a
    progress report). Snapshots trained for fewer than ``min_steps`` env steps are left out (e.g. 1e6, the
    paper's budget). ``config``'s seeds must not overlap the protocol's (the default validates on
    :data:`VALIDATION_SEED_BASE` onward): the chosen policy is then scored once on the protocol's seeds.
    """
    from ippo_ctrl.policy.policy import Policy

    protocol = range(EVAL_SEED_BASE, EVAL_SEED_BASE + PROTOCOL_EPISODES)
    seeds = range(config.seed, config.seed + config.episodes)
    if seeds.start < protocol.stop and protocol.start < seeds.stop:
        raise ConfigurationError(
            f"validation seeds {seeds.start}-{seeds.stop - 1} overlap the protocol's "
            f"{protocol.start}-{protocol.stop - 1}: choose on other seeds (e.g. from {VALIDATION_SEED_BASE})"
        )
    candidates = [*sorted((run / "snapshots").glob("*")), run / "policy"]
    folders = [path for path in candidates if policy_folder.is_policy_folder(path)]
    if not folders:
        raise ConfigurationError(f"no snapshots in {run} (expected {run}/snapshots/<steps>/config.json)")
    snapshots = [(path, policy_folder.read_meta(path)) for path in folders]
    snapshots = [(folder, meta) for folder, meta in snapshots if int(meta.get("steps", 0)) >= min_steps]
    if not snapshots:
        raise ConfigurationError(f"no snapshot in {run} was trained for >= {min_steps} steps")
    thresholds = tuple(sorted({*config.thresholds_mm, float(threshold_mm), 10.0}))
    config = dataclasses.replace(config, thresholds_mm=thresholds)
    rows = []
    for folder, meta in snapshots:
        result = score(run_episodes(Policy.load(folder), config), thresholds)
        row = {
            "name": str(folder.relative_to(run)),
            "path": str(folder),
            "steps": int(meta.get("steps", -1)),
            "success_at_threshold": success_at(result, threshold_mm),
            "success_at_10mm": success_at(result, 10.0),
            "collision_rate": result["collision_rate"],
            "final_error_mean_mm": result["final_error_mm"]["mean"],
        }
        rows.append(row)
        if on_result is not None:
            on_result(row)
    return sorted(rows, key=lambda r: (-r["success_at_threshold"], r["collision_rate"], r["final_error_mean_mm"]))
