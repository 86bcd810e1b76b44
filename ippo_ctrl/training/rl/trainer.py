"""The IPPO trainer: PPO with action ensembles and policy feedback, readable top to bottom.

One update, in the order of the code below:

1. Rollout: ``rollout_steps`` steps of every env. Observations are normalised with running statistics; the
   actor's mean ``mu(s)`` and std ``sigma`` give the action, with AEP the mean of ``n ~ clip(Poisson(beta), 1,
   beta)`` samples (eq. 13-14); the log-density of the action is stored per joint under the chosen AEP
   likelihood. Rewards are divided by the running std of the discounted return.
2. Advantages: GAE (eq. 2-3) with, under policy feedback, a discount per sample clip(pi(s, a), eta, gamma)
   computed from the stored log-densities (eq. 15).
3. Update: ``update_epochs`` passes of shuffled minibatches; clipped surrogate (eq. 1/16) plus an entropy bonus
   for the actor, mean squared error to the GAE targets for the critic (eq. 6/17), each with its own Adam and a
   gradient-norm clip; learning rates decay linearly.

Not in the paper: with ``imitate_projection`` (and an env whose ``projection_m`` moves each step to the nearest
one that keeps the robot clear), the actor's loss also pulls ``mu(s)`` toward the step the projection made,
on the steps it changed. That step is read from the observations (the joint positions before and after,
divided by the env's ``max_delta_rad``), so it needs nothing but the env's ``shielded`` flag.

Checkpoints. Every ``checkpoint_every`` env steps (at the end of an update) the trainer saves the networks,
optimisers, normaliser statistics and RNG states, then resets every env with seeds derived from the run seed
and the checkpoint index. A run resumed from a checkpoint therefore continues exactly as the uninterrupted
run does (``tests/test_rl_trainer.py`` kills one and compares the final weights). The cost is one early
truncation per env per checkpoint. Each checkpoint also exports the deployable policy of that moment to
``snapshots/<steps>/`` (about 0.3 MB for 2 x 256): a run's best policy need not be its last (a 6e6-step
reach run here was best near 2.3e6 steps), and ``ippo-ctrl eval --seed`` on a validation range picks it
without touching the protocol's seeds.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.training.rl import aep, feedback
from ippo_ctrl.training.rl.config import TrainConfig
from ippo_ctrl.training.rl.evaluate import TRAINING_SEEDS_END
from ippo_ctrl.training.rl.export import export_policy
from ippo_ctrl.training.rl.gae import gae
from ippo_ctrl.training.rl.networks import Actor, Critic
from ippo_ctrl.training.rl.normalization import ObservationNormalizer, RewardScaler

if TYPE_CHECKING:
    from ippo_ctrl.policy.clearance import ClearanceLayer
    from ippo_ctrl.training.envs.vector import BatchedVectorEnv

CHECKPOINT = "checkpoint.pt"
#: Folder of the deployable policy at every checkpoint, ``<out>/snapshots/<env steps, 10 digits>/``.
SNAPSHOTS = "snapshots"


@dataclass(frozen=True)
class TrainResult:
    """What a finished run reports."""

    steps: int
    wall_time_s: float
    steps_per_s: float
    final_mean_return: float
    final_success_rate: float
    final_mean_error_m: float
    out_dir: Path


def _clearance_layer(envs: BatchedVectorEnv) -> ClearanceLayer | None:
    """The envs' clearance layer (a reaching env's ``clearance_layer``), or None for an env without one."""
    from ippo_ctrl.training.envs.vector import WorkerError

    try:
        return envs.get_attr("clearance_layer")[0]
    except (AttributeError, WorkerError):  # not one of the reaching envs
        return None


def _reset_seeds(seed: int, checkpoint_index: int, num_envs: int) -> list[int]:
    """Env seeds after checkpoint ``checkpoint_index`` (0 = start); never the evaluation seeds
    (>= ``TRAINING_SEEDS_END``)."""
    base = (seed * 1_000_003 + checkpoint_index * 10_007) % (TRAINING_SEEDS_END - num_envs)
    return [base + i for i in range(num_envs)]


class Trainer:
    """Trains a policy as configured; writes metrics, checkpoints and the final policy to ``out_dir``.

    Args:
        config: The run.
        out_dir: Folder for ``metrics.jsonl``, ``metrics.csv``, ``checkpoint.pt`` and ``policy/``.
        resume: Continue from ``out_dir/checkpoint.pt`` (the config must match the one saved there).
    """

    def __init__(self, config: TrainConfig, out_dir: Path, resume: bool = False) -> None:
        self.config = config
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(config.torch_threads)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)

        from ippo_ctrl.training.envs.vector import make_vector_env

        self.envs = make_vector_env(config.env_id, config.num_envs, config.num_workers, **config.env_kwargs)
        obs_size = int(np.prod(self.envs.single_observation_space.shape))
        act_size = int(np.prod(self.envs.single_action_space.shape))
        #: The envs' clearance layer (``projection_rows="observation"``), exported with the policy; else None.
        self.clearance_layer = _clearance_layer(self.envs)
        self.observation_size, self.action_size = obs_size, act_size
        self.action_low = np.asarray(self.envs.single_action_space.low, dtype=np.float64)
        self.action_high = np.asarray(self.envs.single_action_space.high, dtype=np.float64)
        action_max = float(np.max(np.abs(np.concatenate([self.action_low, self.action_high]))))
        self._imitation_scale = self._projection_scale() if config.imitate_projection else 0.0
        self.actor = Actor(obs_size, act_size, action_max, config.hidden, config.log_std_init)
        self.critic = Critic(obs_size, config.hidden)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=config.lr_actor, eps=1e-5)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=config.lr_critic, eps=1e-5)
        self.obs_norm = ObservationNormalizer(obs_size)
        self.reward_scaler = RewardScaler(config.num_envs, config.gamma)
        self.global_step = 0
        self.checkpoint_index = 0
        self.episodes: deque[dict[str, float]] = deque(maxlen=200)
        self.wall_time_before_s = 0.0
        #: Whether the observation statistics update while training (they stay those of ``init_policy``).
        self.update_obs_norm = not config.init_policy
        if resume:
            self._load_checkpoint()
        elif (self.out_dir / CHECKPOINT).exists():
            raise ConfigurationError(
                f"{self.out_dir} already holds a run; resume it (--resume) or choose another output folder"
            )
        else:
            (self.out_dir / "metrics.jsonl").unlink(missing_ok=True)
            if config.init_policy:
                self._init_from_policy(Path(config.init_policy))

    def _init_from_policy(self, folder: Path) -> None:
        """Start the actor and the observation statistics from the policy in ``folder`` (``init_policy``)."""
        from ippo_ctrl.policy.policy import Policy

        policy = Policy.load(folder)
        arrays = policy.weights()
        linears = self.actor.linear_layers()
        theirs = [arrays[f"w{i}"].shape for i in range(int(policy.meta["layers"]))]
        ours = [tuple(m.weight.shape) for m in linears]
        if theirs != ours:
            raise ConfigurationError(
                f"init_policy {folder}: its layers {theirs} do not match this run's {ours} "
                f"(observation size {self.observation_size}, hidden {self.config.hidden})"
            )
        clip = policy.meta.get("obs_clip")
        if (clip is not None) != self.config.norm_obs or (clip is not None and float(clip) != self.obs_norm.clip):
            raise ConfigurationError(
                f"init_policy {folder}: its observation normalisation (clip {clip}) differs from this run's "
                f"(norm_obs {self.config.norm_obs}, clip {self.obs_norm.clip})"
            )
        if float(policy.action_max) != float(self.actor.action_max):
            raise ConfigurationError(
                f"init_policy {folder}: its action_max {policy.action_max} differs from the env's "
                f"{float(self.actor.action_max)}"
            )
        with torch.no_grad():
            for i, layer in enumerate(linears):
                layer.weight.copy_(torch.as_tensor(arrays[f"w{i}"]))
                layer.bias.copy_(torch.as_tensor(arrays[f"b{i}"]))
        self.obs_norm.stats.mean = arrays["obs_mean"]
        self.obs_norm.stats.var = arrays["obs_var"]

    def _projection_scale(self) -> float:
        """``1 / max_delta_rad`` of the envs, after checking that they project their steps in delta mode."""
        env_config = self.envs.get_attr("config")[0]
        if not getattr(env_config, "projection_m", 0.0) or getattr(env_config, "action_mode", "") != "delta":
            raise ConfigurationError(
                "imitate_projection needs a reaching env with projection_m > 0 and action_mode 'delta' "
                "(--env-set projection_m=0.03)"
            )
        return 1.0 / float(env_config.max_delta_rad)

    # -- checkpoints ----------------------------------------------------------------------------------------

    def _export(self, folder: Path) -> None:
        """Write the deployable policy of this moment to ``folder`` (:func:`export_policy`)."""
        export_policy(
            folder,
            self.config,
            self.actor,
            self.obs_norm,
            self.action_low,
            self.action_high,
            self.global_step,
            self.clearance_layer,
        )

    def _save_checkpoint(self) -> None:
        state = {
            "config": self.config.to_dict(),
            "global_step": self.global_step,
            "checkpoint_index": self.checkpoint_index,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
            "obs_norm": self.obs_norm.stats.state_dict(),
            "reward_stats": self.reward_scaler.stats.state_dict(),
            "numpy_rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "episodes": list(self.episodes),
            "wall_time_s": self.wall_time_before_s + (time.perf_counter() - self._start),
        }
        tmp = self.out_dir / (CHECKPOINT + ".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.out_dir / CHECKPOINT)  # atomic: a kill mid-save keeps the previous checkpoint

    def _load_checkpoint(self) -> None:
        path = self.out_dir / CHECKPOINT
        if not path.is_file():
            raise ConfigurationError(f"--resume: no checkpoint at {path}")
        state = torch.load(path, weights_only=False)
        if state["config"] != self.config.to_dict():
            raise ConfigurationError(f"--resume: the config differs from the one saved in {path}")
        self.global_step = int(state["global_step"])
        self.checkpoint_index = int(state["checkpoint_index"])
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.opt_actor.load_state_dict(state["opt_actor"])
        self.opt_critic.load_state_dict(state["opt_critic"])
        self.obs_norm.stats.load_state_dict(state["obs_norm"])
        self.reward_scaler.stats.load_state_dict(state["reward_stats"])
        self.rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        self.episodes.extend(state["episodes"])
        self.wall_time_before_s = float(state["wall_time_s"])
        # a killed run may have logged updates past its last checkpoint: those are redone, so drop them
        metrics = self.out_dir / "metrics.jsonl"
        if metrics.is_file():
            rows = [line for line in metrics.read_text().splitlines() if line.strip()]
            kept = [line for line in rows if json.loads(line)["step"] <= self.global_step]
            metrics.write_text("".join(line + "\n" for line in kept))

    # -- the loop ---------------------------------------------------------------------------------------------

    def train(self, progress: bool = True) -> TrainResult:
        """Run to ``config.total_steps``; returns the final figures. Safe to kill: resume continues it."""
        cfg = self.config
        N, T = cfg.num_envs, cfg.rollout_steps
        self._start = time.perf_counter()
        steps_at_start = self.global_step
        obs, _ = self.envs.reset(seed=_reset_seeds(cfg.seed, self.checkpoint_index, N))
        self.reward_scaler.reset()
        episode_return = np.zeros(N)
        metrics_path = self.out_dir / "metrics.jsonl"
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.total_steps, initial=self.global_step, unit="step", dynamic_ncols=True)

        A = self.action_size
        buf_obs = np.zeros((T, N, self.observation_size), dtype=np.float32)
        buf_act = np.zeros((T, N, A), dtype=np.float32)
        buf_logp = np.zeros((T, N, A))
        buf_counts = np.ones((T, N), dtype=np.int64)
        buf_rew = np.zeros((T, N))
        buf_val = np.zeros((T, N))
        buf_final_val = np.zeros((T, N))  # V(final obs) where an episode was truncated
        buf_term = np.zeros((T, N))
        buf_done = np.zeros((T, N))
        imitate = cfg.imitate_projection > 0.0
        buf_made = np.zeros((T, N, A), dtype=np.float32) if imitate else None  # the step the projection made
        buf_projected = np.zeros((T, N), dtype=bool) if imitate else None

        try:
            while self.global_step < cfg.total_steps:
                progress_frac = self.global_step / cfg.total_steps
                if cfg.anneal_lr:
                    for opt, lr in ((self.opt_actor, cfg.lr_actor), (self.opt_critic, cfg.lr_critic)):
                        opt.param_groups[0]["lr"] = lr * (1.0 - progress_frac)
                beta = aep.beta(progress_frac, cfg.aep_alpha) if cfg.aep else 1.0

                # 1. rollout
                buf_final_val.fill(0.0)
                std = self.actor.std().detach()
                for t in range(T):
                    obs_n = self.obs_norm(obs, update=self.update_obs_norm) if cfg.norm_obs else obs
                    obs_t = torch.as_tensor(obs_n, dtype=torch.float32)
                    with torch.no_grad():
                        mu = self.actor(obs_t)
                        value = self.critic(obs_t)
                        counts = torch.as_tensor(
                            aep.sample_counts(self.rng, beta, N) if cfg.aep else np.ones(N, dtype=np.int64)
                        )
                        action = aep.ensemble_actions(mu, std, counts)
                        logp = aep.log_prob(action, mu, std, counts, cfg.aep_likelihood)
                    action_np = action.numpy()
                    next_obs, rew, terminated, truncated, infos = self.envs.step(
                        np.clip(action_np, self.action_low, self.action_high)
                    )
                    rew = np.asarray(rew, dtype=np.float64)
                    done = terminated | truncated
                    episode_return += rew
                    final_info = infos.get("final_info", {})
                    for i in np.flatnonzero(done):
                        self.episodes.append(
                            {
                                "return": float(episode_return[i]),
                                "success": float(bool(final_info["is_success"][i])),
                                "error": float(final_info["error"][i]),
                                "collision": float(bool(final_info["collision"][i])),
                            }
                        )
                        episode_return[i] = 0.0
                    buf_obs[t], buf_act[t], buf_logp[t] = obs_n, action_np, logp.numpy()
                    buf_counts[t], buf_val[t] = counts.numpy(), value.numpy()
                    buf_rew[t] = self.reward_scaler(rew, done) if cfg.scale_reward else rew
                    buf_term[t], buf_done[t] = terminated, done
                    # value of the state each step reached: the next obs, or the final obs of an ended episode
                    truncated_only = truncated & ~terminated
                    if truncated_only.any():
                        final = np.stack([infos["final_obs"][i] for i in np.flatnonzero(truncated_only)])
                        final_n = self.obs_norm(final, update=False) if cfg.norm_obs else final
                        with torch.no_grad():
                            final_v = self.critic(torch.as_tensor(final_n, dtype=torch.float32)).numpy()
                        buf_final_val[t, truncated_only] = final_v
                    if buf_made is not None and buf_projected is not None:
                        buf_made[t], buf_projected[t] = self._projected_steps(obs, next_obs, infos, done)
                    obs = next_obs
                    self.global_step += N
                    if bar is not None:
                        bar.update(N)
                obs_n = self.obs_norm(obs, update=False) if cfg.norm_obs else obs
                with torch.no_grad():
                    last_v = self.critic(torch.as_tensor(obs_n, dtype=torch.float32)).numpy()
                following = np.concatenate([buf_val[1:], last_v[None]], axis=0)
                next_val = np.where(buf_done > 0, buf_final_val, following)

                # 2. advantages (policy feedback: a discount per sample, eq. 15)
                gammas = feedback.discounts(buf_logp, cfg.pf_eta, cfg.gamma) if cfg.policy_feedback else cfg.gamma
                adv, ret = gae(buf_rew, buf_val, next_val, buf_term, buf_done, gammas, cfg.gae_lambda)

                # 3. update
                losses = self._update(
                    buf_obs.reshape(T * N, -1),
                    buf_act.reshape(T * N, -1),
                    buf_logp.reshape(T * N, -1),
                    buf_counts.reshape(-1),
                    adv.reshape(-1),
                    ret.reshape(-1),
                    None if buf_made is None else buf_made.reshape(T * N, -1),
                    None if buf_projected is None else buf_projected.reshape(-1),
                )

                row = self._metrics_row(beta, np.mean(gammas), losses)
                with metrics_path.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                if bar is not None:
                    bar.set_postfix(
                        ret=f"{row['mean_return']:.1f}",
                        succ=f"{row['success_rate']:.2f}",
                        err_mm=f"{1000 * row['mean_error_m']:.1f}",
                        sps=f"{row['steps_per_s']:.0f}",
                    )

                boundary = self.global_step // cfg.checkpoint_every
                if boundary > self.checkpoint_index or self.global_step >= cfg.total_steps:
                    self.checkpoint_index = max(boundary, self.checkpoint_index)
                    self._export(self.out_dir / SNAPSHOTS / f"{self.global_step:010d}")
                    self._save_checkpoint()
                    if self.global_step < cfg.total_steps:
                        obs, _ = self.envs.reset(seed=_reset_seeds(cfg.seed, self.checkpoint_index, N))
                        self.reward_scaler.reset()
                        episode_return[:] = 0.0
        finally:
            if bar is not None:
                bar.close()
            self.envs.close()

        wall = self.wall_time_before_s + (time.perf_counter() - self._start)
        self._write_csv(metrics_path)
        self._export(self.out_dir / "policy")
        last = self._recent()
        return TrainResult(
            steps=self.global_step,
            wall_time_s=wall,
            steps_per_s=(self.global_step - steps_at_start) / max(time.perf_counter() - self._start, 1e-9),
            final_mean_return=last["mean_return"],
            final_success_rate=last["success_rate"],
            final_mean_error_m=last["mean_error_m"],
            out_dir=self.out_dir,
        )

    def _update(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        old_logp: np.ndarray,
        counts: np.ndarray,
        adv: np.ndarray,
        ret: np.ndarray,
        made: np.ndarray | None = None,
        projected: np.ndarray | None = None,
    ) -> dict[str, float]:
        cfg = self.config
        obs_t = torch.as_tensor(obs)
        act_t = torch.as_tensor(act)
        old_logp_t = torch.as_tensor(old_logp, dtype=torch.float32).sum(-1)
        counts_t = torch.as_tensor(counts)
        adv_t = torch.as_tensor(adv, dtype=torch.float32)
        ret_t = torch.as_tensor(ret, dtype=torch.float32)
        B = obs.shape[0]
        made_t = None if made is None else torch.as_tensor(made)
        projected_t = None if projected is None else torch.as_tensor(projected, dtype=torch.float32)
        stats = {"actor_loss": 0.0, "critic_loss": 0.0, "entropy": 0.0, "clip_frac": 0.0}
        if made_t is not None:
            stats["imitation_loss"] = 0.0
        n_steps = 0
        train_actor = self.global_step > cfg.critic_warmup_steps
        for _ in range(cfg.update_epochs):
            perm = torch.as_tensor(self.rng.permutation(B))
            for start in range(0, B - cfg.minibatch_size + 1, cfg.minibatch_size):
                idx = perm[start : start + cfg.minibatch_size]
                mu = self.actor(obs_t[idx])
                std = self.actor.std()
                new_logp = aep.log_prob(act_t[idx], mu, std, counts_t[idx], cfg.aep_likelihood).sum(-1)
                ratio = torch.exp(new_logp - old_logp_t[idx])
                mb_adv = adv_t[idx]
                if cfg.norm_adv:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                surrogate = torch.min(ratio * mb_adv, ratio.clamp(1 - cfg.clip_eps, 1 + cfg.clip_eps) * mb_adv)
                entropy = torch.distributions.Normal(mu, std).entropy().sum(-1).mean()
                actor_loss = -surrogate.mean() - cfg.ent_coef * entropy
                if made_t is not None and projected_t is not None:
                    weight = projected_t[idx]
                    gap = (mu - made_t[idx]).pow(2).sum(-1)
                    imitation = (weight * gap).sum() / weight.sum().clamp(min=1.0)
                    actor_loss = actor_loss + cfg.imitate_projection * imitation
                    stats["imitation_loss"] += imitation.item()
                if train_actor:
                    self.opt_actor.zero_grad()
                    actor_loss.backward()
                    torch.nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                    self.opt_actor.step()

                critic_loss = 0.5 * (self.critic(obs_t[idx]) - ret_t[idx]).pow(2).mean()
                self.opt_critic.zero_grad()
                critic_loss.backward()
                torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                self.opt_critic.step()

                stats["actor_loss"] += actor_loss.item()
                stats["critic_loss"] += critic_loss.item()
                stats["entropy"] += entropy.item()
                stats["clip_frac"] += float(((ratio - 1).abs() > cfg.clip_eps).float().mean())
                n_steps += 1
        return {k: v / max(n_steps, 1) for k, v in stats.items()}

    def _projected_steps(
        self, obs: np.ndarray, next_obs: np.ndarray, infos: dict[str, Any], done: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """For :attr:`TrainConfig.imitate_projection`: each env's step in action units (the joint positions it
        ended at minus those it started from, over ``max_delta_rad``; an ended episode's from its final
        observation) and whether the projection changed it."""
        A = self.action_size
        after = np.array(next_obs[:, :A], dtype=np.float64)
        projected = np.array(infos.get("shielded", np.zeros(len(done), dtype=bool)), dtype=bool)
        final_info = infos.get("final_info", {})
        for i in np.flatnonzero(done):
            after[i] = infos["final_obs"][i][:A]
            projected[i] = bool(final_info["shielded"][i])
        made = np.clip((after - obs[:, :A]) * self._imitation_scale, self.action_low, self.action_high)
        return made.astype(np.float32), projected

    # -- reporting ------------------------------------------------------------------------------------------------

    def _recent(self) -> dict[str, float]:
        eps = list(self.episodes)[-100:]
        if not eps:
            return {"mean_return": math.nan, "success_rate": math.nan, "mean_error_m": math.nan}
        return {
            "mean_return": float(np.mean([e["return"] for e in eps])),
            "success_rate": float(np.mean([e["success"] for e in eps])),
            "mean_error_m": float(np.nanmean([e["error"] for e in eps])),
            "collision_rate": float(np.mean([e["collision"] for e in eps])),
        }

    def _metrics_row(self, beta: float, mean_gamma: float, losses: dict[str, float]) -> dict[str, Any]:
        elapsed = time.perf_counter() - self._start
        return {
            "step": self.global_step,
            "wall_time_s": self.wall_time_before_s + elapsed,
            "steps_per_s": self.global_step / max(self.wall_time_before_s + elapsed, 1e-9),
            "beta": beta,
            "mean_gamma": float(mean_gamma),
            "std": self.actor.std().mean().item(),
            **self._recent(),
            **losses,
        }

    @staticmethod
    def _write_csv(jsonl: Path) -> None:
        if not jsonl.is_file():
            return
        rows = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
        if not rows:
            return
        keys = sorted({k for r in rows for k in r})
        with jsonl.with_suffix(".csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=keys)
            writer.writeheader()
            writer.writerows(rows)
