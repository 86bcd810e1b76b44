"""Distil the env's step projection into a policy network (DAgger): the experiment of the obstacle card.

The teacher is a trained policy whose actions pass through :class:`ippo_ctrl.envs.projection.StepProjection`
(every link kept ``--clearance`` from obstacles, table and itself); the student is a network of the paper's
shape that acts alone. Each round the student drives ``--episodes`` training scenes without any projection,
every state it visits is labelled with the teacher's projected action, and the student is refitted on all the
labels so far (squared error in action units; projected steps weighted ``--weight`` times). After each round
the student is scored alone on the validation scenes of ``ippo-ctrl select`` (seeds from 2147600000): success
within 50 mm without a collision, and the collision rate. The student's state is ``--features`` (the teacher
sees the paper's first values of it).

    python experiments/distill_projection.py policies/ur5e_reach_obstacles --features gradient --weight 10

Writes one JSON line per round to ``--out`` (default ``distill.jsonl``) and the last student as a policy
folder (``--out`` without the suffix), which ``ippo-ctrl select`` / ``eval`` read. Runs on one core.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import ippo_ctrl  # noqa: F401  (registers the env ids)
from ippo_ctrl.envs.projection import StepProjection
from ippo_ctrl.rl.policy import FORMAT_VERSION, Policy

VALIDATION_SEED = 2147600000
TRAINING_SEED = 10_000_000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("teacher", type=Path, help="policy folder of the teacher")
    parser.add_argument("--features", default="distance", help="the student's obstacle_features")
    parser.add_argument("--clearance", type=float, default=0.03, help="the projection's clearance [m]")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=300, help="training scenes per round")
    parser.add_argument("--validation", type=int, default=300, help="validation scenes per round")
    parser.add_argument("--epochs", type=int, default=15, help="passes over all labels per round")
    parser.add_argument("--weight", type=float, default=1.0, help="weight of the projected steps' labels")
    parser.add_argument("--noise", type=float, default=0.1, help="std of the student's exploration noise")
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("distill.jsonl"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    teacher = Policy.load(args.teacher)
    settings = {**teacher.env_kwargs, "obstacle_features": args.features}
    settings.update(projection_m=0.0, start_noise_rad=0.0, replay_collisions=0.0)
    env = gym.make(teacher.env_id, **settings).unwrapped
    projection = StepProjection(env.robot, env._collision, args.clearance)
    step = env.config.max_delta_rad
    n_teacher, n_obs = teacher.observation_size, env.observation_space.shape[0]

    def expert(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        """The teacher's action after the projection, and whether the projection changed it."""
        q = env.q
        dq = step * np.clip(teacher.act(obs[:n_teacher]), -1.0, 1.0)
        lb = np.minimum(dq, np.maximum(env._lower - q, -step))
        ub = np.maximum(dq, np.minimum(env._upper - q, step))
        safe = projection(q, dq, lb, ub)
        return safe / step, safe is not dq

    net = torch.nn.Sequential(
        torch.nn.Linear(n_obs, args.hidden),
        torch.nn.Tanh(),
        torch.nn.Linear(args.hidden, args.hidden),
        torch.nn.Tanh(),
        torch.nn.Linear(args.hidden, 6),
    )
    mean, var = np.zeros(n_obs), np.ones(n_obs)
    mean[:n_teacher], var[:n_teacher] = teacher._mean, teacher._var
    start_from_teacher = n_obs == n_teacher and args.hidden == 256 and len(teacher._w) == 3
    if start_from_teacher:
        with torch.no_grad():
            for i, layer in enumerate(net[::2]):
                layer.weight.copy_(torch.as_tensor(teacher._w[i]))
                layer.bias.copy_(torch.as_tensor(teacher._b[i]))
    optimiser = torch.optim.Adam(net.parameters(), lr=args.lr)

    def normalised(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.clip((x - mean) / np.sqrt(var + 1e-8), -10.0, 10.0), dtype=torch.float32)

    def student(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return torch.tanh(net(normalised(obs))).numpy().astype(np.float64)

    def drive(
        policy: Callable[[np.ndarray], np.ndarray], seeds: np.ndarray, noise: float, labels: list | None
    ) -> tuple[float, float]:
        """Run ``policy`` alone on ``seeds``; with ``labels``, append (obs, expert action, changed) per state.
        Returns the success rate within 50 mm without a collision and the collision rate."""
        successes = collisions = 0
        for seed in seeds.tolist():
            obs, info = env.reset(seed=seed)
            best, hit = np.inf, False
            for _ in range(env.config.episode_steps):
                if labels is not None:
                    labels.append((obs.copy(), *expert(obs)))
                action = policy(obs)
                if noise:
                    action = action + noise * rng.normal(size=6)
                obs, _, terminated, truncated, info = env.step(np.clip(action, -1.0, 1.0))
                best = min(best, info["error"])
                hit = hit or info["collision"]
                if terminated or truncated:
                    break
            collisions += hit
            successes += (not hit) and best < 0.05
        return successes / len(seeds), collisions / len(seeds)

    validation = np.arange(VALIDATION_SEED, VALIDATION_SEED + args.validation)
    labels: list[tuple[np.ndarray, np.ndarray, bool]] = []
    args.out.unlink(missing_ok=True)
    for r in range(args.rounds):
        start = time.perf_counter()
        seeds = np.arange(TRAINING_SEED + r * args.episodes, TRAINING_SEED + (r + 1) * args.episodes)
        if r == 0 and not start_from_teacher:  # a fresh student learns first from the expert's own states
            drive(lambda o: expert(o)[0], seeds, args.noise, labels)
        else:
            drive(student, seeds, args.noise, labels)
        x = np.array([row[0] for row in labels])
        y = torch.as_tensor(np.array([row[1] for row in labels]), dtype=torch.float32)
        changed = torch.as_tensor(np.array([row[2] for row in labels]))
        if r == 0 and not start_from_teacher:
            mean[n_teacher:], var[n_teacher:] = x[:, n_teacher:].mean(0), x[:, n_teacher:].var(0)
        xn = normalised(x)
        weights = torch.where(changed, args.weight, 1.0)
        for _ in range(args.epochs):
            order = torch.randperm(len(xn))
            for b in range(0, len(xn), 1024):
                idx = order[b : b + 1024]
                loss = (weights[idx] * (torch.tanh(net(xn[idx])) - y[idx]).pow(2).sum(-1)).mean()
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
        with torch.no_grad():
            error = (torch.tanh(net(xn)) - y).pow(2).sum(-1)
        success, collision = drive(student, validation, 0.0, None)
        row = {
            "round": r,
            "labels": len(labels),
            "changed_share": float(changed.float().mean()),
            "error_changed": float(error[changed].mean()) if changed.any() else 0.0,
            "error_unchanged": float(error[~changed].mean()),
            "validation_success_50mm": success,
            "validation_collisions": collision,
            "wall_time_s": time.perf_counter() - start,
        }
        print(json.dumps(row), flush=True)
        with args.out.open("a") as f:
            f.write(json.dumps(row) + "\n")
    _save(net, mean, var, teacher, settings, args.out.with_suffix(""))


def _save(
    net: torch.nn.Sequential, mean: np.ndarray, var: np.ndarray, teacher: Policy, settings: dict, folder: Path
) -> None:
    """The student as a :class:`Policy` folder (its env settings: the teacher's, with the student's state)."""
    layers = [m for m in net if isinstance(m, torch.nn.Linear)]
    weights = {f"w{i}": m.weight.detach().double().numpy() for i, m in enumerate(layers)}
    weights |= {f"b{i}": m.bias.detach().double().numpy() for i, m in enumerate(layers)}
    weights |= {"obs_mean": mean, "obs_var": var, "log_std": np.zeros(6)}
    meta = {
        "format": FORMAT_VERSION,
        "env_id": teacher.env_id,
        "env_kwargs": {k: v for k, v in settings.items() if k in teacher.env_kwargs or k == "obstacle_features"},
        "observation_size": int(mean.shape[0]),
        "action_size": 6,
        "action_max": 1.0,
        "obs_clip": 10.0,
        "obs_epsilon": 1e-8,
        "layers": len(layers),
    }
    Policy(weights, meta).save(folder)


if __name__ == "__main__":
    main()
