"""The trainer end to end on the kinematic env: it learns, it resumes exactly, it exports a usable policy."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ippo_ctrl import ConfigurationError, InvalidInputError
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.training.rl.config import TrainConfig
from ippo_ctrl.training.rl.evaluate import THRESHOLDS_MM, VALIDATION_SEED_BASE, EvalConfig, evaluate, run_episodes
from ippo_ctrl.training.rl.trainer import CHECKPOINT, Trainer

KINEMATIC = {"mode": "kinematic"}


def small_config(**overrides: object) -> TrainConfig:
    base = {
        "env_kwargs": KINEMATIC,
        "num_envs": 8,
        "num_workers": 1,
        "rollout_steps": 64,
        "minibatch_size": 256,
        "update_epochs": 4,
        "total_steps": 8192,
        "checkpoint_every": 2048,
        "seed": 7,
    }
    base.update(overrides)
    return TrainConfig.preset("ippo", **base)


def test_short_seeded_run_improves_the_mean_episode_return(tmp_path: Path) -> None:
    # 16 envs x 128 steps per update, ~25k steps: the paper's reward rises as the TCP closes in on the target
    cfg = TrainConfig.preset(
        "ippo", env_kwargs=KINEMATIC, num_envs=16, num_workers=1, total_steps=24_576, checkpoint_every=24_576, seed=3
    )
    trainer = Trainer(cfg, tmp_path)
    trainer.train(progress=False)
    returns = [e["return"] for e in trainer.episodes]
    first, last = float(np.mean(returns[:50])), float(np.mean(returns[-50:]))
    # stated margin: the last 50 episodes' mean return is at least 1.5 times the first 50's
    assert last >= 1.5 * first, (first, last)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 24_576 and rows[-1]["mean_error_m"] < rows[0]["mean_error_m"]
    assert (tmp_path / "metrics.csv").is_file()


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    state = torch.load(folder / CHECKPOINT, weights_only=False)
    return {
        **{f"actor.{k}": v for k, v in state["actor"].items()},
        **{f"critic.{k}": v for k, v in state["critic"].items()},
    }


def test_killed_and_resumed_run_ends_with_the_same_parameters(tmp_path: Path) -> None:
    cfg = small_config(total_steps=16_384)
    straight = tmp_path / "straight"
    Trainer(cfg, straight).train(progress=False)

    killed = tmp_path / "killed"
    script = (
        "import sys; from pathlib import Path\n"
        "from ippo_ctrl.training.rl.config import TrainConfig\n"
        "from ippo_ctrl.training.rl.trainer import Trainer\n"
        f"cfg = TrainConfig.from_dict({cfg.to_dict()!r})\n"
        f"Trainer(cfg, Path({str(killed)!r})).train(progress=False)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not (killed / CHECKPOINT).exists():
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        assert time.monotonic() < deadline
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    saved = torch.load(killed / CHECKPOINT, weights_only=False)["global_step"]
    assert saved < cfg.total_steps  # it really died mid-run

    Trainer(cfg, killed, resume=True).train(progress=False)
    a, b = _weights(straight), _weights(killed)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    steps = [json.loads(line)["step"] for line in (killed / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps))  # no update logged twice
    # Every checkpoint left its policy snapshot, the same in both runs; the last is the exported policy.
    snaps = sorted(p.name for p in (straight / "snapshots").iterdir())
    assert snaps == sorted(p.name for p in (killed / "snapshots").iterdir()) and len(snaps) >= 2
    for name in snaps:
        a_w, b_w = (
            np.load(straight / "snapshots" / name / "weights.npz"),
            np.load(killed / "snapshots" / name / "weights.npz"),
        )
        assert all(np.array_equal(a_w[k], b_w[k]) for k in a_w.files), name
        assert json.loads((straight / "snapshots" / name / "config.json").read_text())["steps"] == int(name)
    final, last = (
        np.load(straight / "policy" / "weights.npz"),
        np.load(straight / "snapshots" / snaps[-1] / "weights.npz"),
    )
    assert all(np.array_equal(final[k], last[k]) for k in final.files)


def test_resume_guards(tmp_path: Path) -> None:
    cfg = small_config(total_steps=2048)
    with pytest.raises(ConfigurationError, match="no checkpoint"):
        Trainer(cfg, tmp_path / "none", resume=True)
    Trainer(cfg, tmp_path / "run").train(progress=False)
    with pytest.raises(ConfigurationError, match="already holds a run"):
        Trainer(cfg, tmp_path / "run")
    with pytest.raises(ConfigurationError, match="config differs"):
        Trainer(small_config(total_steps=4096, seed=8), tmp_path / "run", resume=True)


def test_exported_policy_matches_the_actor_and_checks_its_input(tmp_path: Path) -> None:
    cfg = small_config(total_steps=2048)
    trainer = Trainer(cfg, tmp_path)
    trainer.train(progress=False)
    policy = Policy.load(tmp_path / "policy")
    assert policy.observation_size == 16 and policy.action_size == 6 and policy.action_mode == "delta"
    rng = np.random.default_rng(0)
    for _ in range(50):
        obs = rng.normal(size=16) * 0.5
        norm = trainer.obs_norm(obs[None], update=False)
        with torch.no_grad():
            expected = trainer.actor(torch.as_tensor(norm, dtype=torch.float32)).numpy()[0]
        np.testing.assert_allclose(policy.act_reference(obs), expected, atol=1e-5)
        np.testing.assert_allclose(policy.act(obs), expected, atol=1e-5)  # the fused float32 form
    far = np.full(16, 1e3)  # beyond the clip: the fused form clips as the reference does
    np.testing.assert_allclose(policy.act(far), policy.act_reference(far), atol=1e-5)
    with pytest.raises(InvalidInputError, match=r"observation must have shape \(16,\)\. Got: \(19,\)"):
        policy.act(np.zeros(19))
    with pytest.raises(InvalidInputError, match="observation must be finite"):
        policy.act(np.full(16, np.nan))

    config = EvalConfig(episodes=4, seed=VALIDATION_SEED_BASE)
    result = evaluate(policy, config, out=tmp_path / "eval", plot_name="tiny")
    assert [row["threshold_mm"] for row in result["thresholds"]] == list(THRESHOLDS_MM)
    assert result["episodes"] == 4 and (tmp_path / "eval" / "eval.png").is_file()
    assert json.loads((tmp_path / "eval" / "eval.json").read_text())["seeds"] == [config.seed, config.seed + 3]
    # What the figures mean, on thresholds that split these (deterministic) episodes: each episode's closest
    # approach before any contact, read off its own trace, and a threshold below the closest of all, between
    # each two and above the farthest; the success rates must then step 0, 1/4, ..., 1. (A 2048-step policy
    # gets within 100 mm of no target, so on the protocol's thresholds every rate is 0 and says nothing.)
    episodes = run_episodes(policy, config)
    assert [ep["seed"] for ep in episodes] == list(range(config.seed, config.seed + 4))
    closest = sorted(min(ep["errors"][: ep["collision_step"]], default=math.inf) for ep in episodes)
    assert np.all(np.isfinite(closest)) and np.all(np.diff(closest) > 0), closest
    cuts = [0.99 * closest[0], *((a + b) / 2 for a, b in itertools.pairwise(closest)), 1.01 * closest[-1]]
    split = evaluate(policy, dataclasses.replace(config, thresholds_mm=tuple(1000.0 * c for c in cuts)))
    assert [row["success_rate"] for row in split["thresholds"]] == [0.0, 0.25, 0.5, 0.75, 1.0]
    final_mm = [1000.0 * ep["errors"][-1] for ep in episodes]
    assert split["final_error_mm"]["mean"] == pytest.approx(sum(final_mm) / 4, rel=1e-12)
    assert split["collision_rate"] == sum(ep["collision_step"] is not None for ep in episodes) / 4


def test_the_number_of_env_processes_does_not_change_what_is_learned(tmp_path: Path) -> None:
    """Env i gets seed i wherever it is stepped, so one process and two (this one and a worker, through the
    vector env's shared memory) train to the same parameters."""
    for workers in (1, 2):
        Trainer(small_config(total_steps=4096, num_workers=workers), tmp_path / f"w{workers}").train(progress=False)
    a, b = _weights(tmp_path / "w1"), _weights(tmp_path / "w2")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


PROJECTED = {"mode": "kinematic", "n_obstacles": 3, "projection_m": 0.03}


def test_imitate_projection_needs_an_env_that_projects(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="imitate_projection must be >= 0"):
        small_config(imitate_projection=-1.0)
    cfg = small_config(
        imitate_projection=1.0, env_id="ippo_ctrl/UR5eReachObstacles-v0", env_kwargs={"mode": "kinematic"}
    )
    with pytest.raises(ConfigurationError, match="projection_m > 0"):
        Trainer(cfg, tmp_path)


def test_the_imitated_step_is_the_step_the_projection_made(tmp_path: Path) -> None:
    cfg = small_config(imitate_projection=1.0, env_id="ippo_ctrl/UR5eReachObstacles-v0", env_kwargs=PROJECTED)
    trainer = Trainer(cfg, tmp_path)
    try:
        obs, _ = trainer.envs.reset(seed=list(range(cfg.num_envs)))
        rng = np.random.default_rng(0)
        seen = {"projected": 0, "ended": 0}
        for _ in range(150):
            actions = rng.uniform(-1.0, 1.0, (cfg.num_envs, 6))
            q_before = obs[:, :6].astype(np.float64)
            next_obs, _, terminated, truncated, infos = trainer.envs.step(actions)
            done = terminated | truncated
            made, projected = trainer._projected_steps(obs, next_obs, infos, done)
            for i in range(cfg.num_envs):
                after = infos["final_obs"][i][:6] if done[i] else next_obs[i, :6]
                expected = np.clip((after - q_before[i]) / 0.1, -1.0, 1.0)
                np.testing.assert_allclose(made[i], expected, atol=1e-5)
                info_shielded = infos["final_info"]["shielded"][i] if done[i] else infos["shielded"][i]
                assert projected[i] == info_shielded
                if not projected[i]:  # an unchanged step is the action itself (within float32)
                    np.testing.assert_allclose(made[i], actions[i], atol=2e-5)
            seen["projected"] += int(projected.sum())
            seen["ended"] += int(done.sum())
            obs = next_obs
        assert seen["projected"] > 0 and seen["ended"] > 0
    finally:
        trainer.envs.close()


def test_a_short_run_learns_to_ask_for_the_projected_step(tmp_path: Path) -> None:
    cfg = small_config(
        imitate_projection=1.0,
        env_id="ippo_ctrl/UR5eReachObstacles-v0",
        env_kwargs=PROJECTED,
        total_steps=16_384,
        checkpoint_every=16_384,
    )
    Trainer(cfg, tmp_path).train(progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    first, last = rows[0]["imitation_loss"], rows[-1]["imitation_loss"]
    # stated margin: the squared gap to the projected step falls to at most half of the first update's
    assert last <= 0.5 * first, (first, last)


def test_a_policy_trained_with_the_clearance_layer_is_exported_with_it(tmp_path: Path) -> None:
    env_kwargs = {**PROJECTED, "obstacle_features": "gradient", "projection_rows": "observation"}
    cfg = small_config(
        env_id="ippo_ctrl/UR5eReachObstacles-v0", env_kwargs=env_kwargs, total_steps=1024, checkpoint_every=1024
    )
    Trainer(cfg, tmp_path).train(progress=False)
    policy = Policy.load(tmp_path / "policy")
    layer = policy.clearance_layer
    assert layer is not None and layer.clearance_m == 0.03 and layer.n_obstacles == 3
    plain = small_config(env_id="ippo_ctrl/UR5eReachObstacles-v0", env_kwargs=PROJECTED, total_steps=512)
    Trainer(plain, tmp_path / "plain").train(progress=False)
    assert Policy.load(tmp_path / "plain" / "policy").clearance_layer is None  # the pair rows stay in training


def test_a_run_fine_tunes_a_policy_from_its_weights_and_statistics(tmp_path: Path) -> None:
    Trainer(small_config(total_steps=2048), tmp_path / "base").train(progress=False)
    base = Policy.load(tmp_path / "base" / "policy").weights()

    # the critic alone learns during the warm-up: the actor and the statistics leave as they came
    warm = small_config(total_steps=2048, init_policy=str(tmp_path / "base" / "policy"), critic_warmup_steps=2048)
    Trainer(warm, tmp_path / "warm").train(progress=False)
    kept = Policy.load(tmp_path / "warm" / "policy").weights()
    for name in base:
        if name != "log_std":  # log_std_init sets the fine-tuning's exploration
            np.testing.assert_array_equal(kept[name], base[name], err_msg=name)

    # afterwards the actor learns from where the policy was, with the policy's statistics
    tuned_cfg = small_config(total_steps=4096, init_policy=str(tmp_path / "base" / "policy"), critic_warmup_steps=1024)
    Trainer(tuned_cfg, tmp_path / "tuned").train(progress=False)
    tuned = Policy.load(tmp_path / "tuned" / "policy").weights()
    np.testing.assert_array_equal(tuned["obs_mean"], base["obs_mean"])
    np.testing.assert_array_equal(tuned["obs_var"], base["obs_var"])
    change = max(float(np.max(np.abs(tuned[f"w{i}"] - base[f"w{i}"]))) for i in range(3))
    assert 0.0 < change < 0.05, change  # a few small steps from the base, not a fresh network


def test_fine_tuning_refuses_a_policy_of_another_shape(tmp_path: Path) -> None:
    Policy.random(observation_size=16, hidden=(32, 32)).save(tmp_path / "small")
    with pytest.raises(ConfigurationError, match=r"init_policy .*layers .* do not match"):
        Trainer(small_config(init_policy=str(tmp_path / "small")), tmp_path / "run")
    with pytest.raises(ConfigurationError, match="critic_warmup_steps must be >= 0"):
        small_config(critic_warmup_steps=-1)
