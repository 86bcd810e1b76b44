"""Distil the env's step projection into a policy network (DAgger): the experiment of the obstacle card.

The teacher is a trained policy whose actions pass through :class:`ippo_ctrl.policy.clearance.StepProjection`
(every link kept ``--clearance`` from obstacles, table and itself); the student is a network of the paper's
shape that acts alone. Each round the student drives ``--episodes`` training scenes without any projection,
every state it visits is labelled with the teacher's projected action, and the student is refitted on all the
labels so far (squared error in action units; projected steps weighted ``--weight`` times; with
``--constraint``, plus that weight times the squared excess, in cm, of the student's own step over the
label state's tightest projection rows less ``--margin``). ``--replay`` drives the scenes of a round's
episodes with a collision again in the next round, beside the new ones. After each round
the student is scored alone on the validation scenes of ``ippo-ctrl select`` (seeds from 2147600000): success
within 50 mm without a collision, and the collision rate. The student's state is ``--features`` (the teacher
sees the paper's first values of it).

    python experiments/distill_projection.py policies/ur5e_reach_obstacles --features gradient --weight 10

Writes one JSON line per round to ``--out`` (default ``distill.jsonl``) and the last student as a policy
folder (``--out`` without the suffix, with the run's record in ``distill_result.json``), which ``ippo-ctrl
select`` / ``eval`` read, after every round, with its labels beside it (``.labels.npz``); ``--init`` and
``--labels`` go on from them (``--relabel N`` instead first collects N rounds of labels with the ``--init``
student as it is). Runs on one core.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import ippo_ctrl  # noqa: F401  (registers the env ids)
from ippo_ctrl.policy.clearance import StepProjection
from ippo_ctrl.policy.policy import FORMAT_VERSION, Policy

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
    parser.add_argument(
        "--constraint", type=float, default=0.0, help="weight of the loss on the student's own rows' violations"
    )
    parser.add_argument("--margin", type=float, default=0.01, help="the constraint loss's extra clearance [m]")
    parser.add_argument("--rows", type=int, default=6, help="rows kept per label for the constraint loss")
    parser.add_argument(
        "--replay", action="store_true", help="drive each round's scenes with a collision again in the next round"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--init", type=Path, help="a student folder to go on from (its weights and normaliser)")
    parser.add_argument("--first-round", type=int, default=0, help="index of the first round (its training seeds)")
    parser.add_argument(
        "--relabel",
        type=int,
        default=0,
        help="with --init: first collect this many rounds' labels with the student as it is, without refitting",
    )
    parser.add_argument("--labels", type=Path, help="labels of an earlier run to start from (its .labels.npz)")
    parser.add_argument("--out", type=Path, default=Path("distill.jsonl"))
    args = parser.parse_args()
    record = {
        "command": shlex.join(["python", "experiments/distill_projection.py", *sys.argv[1:]]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}",
        "teacher": str(args.teacher),
        "teacher_run": str(_training_run(args.teacher)),
    }
    began = time.perf_counter()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    teacher = Policy.load(args.teacher)
    settings = {**teacher.env_kwargs, "obstacle_features": args.features}
    settings["projection_m"] = 0.0  # the student drives without the env's projection; the expert applies it
    env = gym.make(teacher.env_id, **settings).unwrapped
    projection = StepProjection(env.robot, env._collision, args.clearance)
    step = env.config.max_delta_rad
    n_teacher, n_obs = teacher.observation_size, env.observation_space.shape[0]

    def expert(obs: np.ndarray) -> tuple[np.ndarray, bool, np.ndarray, np.ndarray]:
        """The teacher's action after the projection, whether the projection changed it, and the projection's
        ``args.rows`` tightest rows ``g x <= h`` (padded with rows that hold for any step)."""
        q = env.q
        dq = step * np.clip(teacher.act(obs[:n_teacher]), -1.0, 1.0)
        lb = np.minimum(dq, np.maximum(env._lower - q, -step))
        ub = np.maximum(dq, np.minimum(env._upper - q, step))
        g, h = projection.rows(q)
        safe = projection.project(dq, g, h, lb, ub)
        tight = np.argsort(h)[: args.rows]
        rows_g, rows_h = np.zeros((args.rows, 6), np.float32), np.ones(args.rows, np.float32)
        rows_g[: tight.size], rows_h[: tight.size] = g[tight], h[tight]
        return safe / step, safe is not dq, rows_g, rows_h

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
    if args.init is not None:  # go on from an earlier student: its weights, its normaliser, its own states
        earlier = Policy.load(args.init)
        if earlier.observation_size != n_obs or earlier._w[0].shape[0] != args.hidden:
            raise SystemExit(f"{args.init}: not a student of this state and width")
        with torch.no_grad():
            for i, layer in enumerate(net[::2]):
                layer.weight.copy_(torch.as_tensor(earlier._w[i]))
                layer.bias.copy_(torch.as_tensor(earlier._b[i]))
        mean, var = earlier._mean.copy(), earlier._var.copy()
        start_from_teacher = True
    optimiser = torch.optim.Adam(net.parameters(), lr=args.lr)

    def normalised(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.clip((x - mean) / np.sqrt(var + 1e-8), -10.0, 10.0), dtype=torch.float32)

    def student(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return torch.tanh(net(normalised(obs))).numpy().astype(np.float64)

    def drive(
        policy: Callable[[np.ndarray], np.ndarray], seeds: np.ndarray, noise: float, labels: list | None
    ) -> tuple[float, float, list[int]]:
        """Run ``policy`` alone on ``seeds``; with ``labels``, append (obs, expert action, changed, rows) per
        state. Returns the success rate within 50 mm without a collision, the collision rate and the seeds of
        the episodes with a collision."""
        successes, collided = 0, []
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
            if hit:
                collided.append(seed)
            successes += (not hit) and best < 0.05
        return successes / len(seeds), len(collided) / len(seeds), collided

    validation = np.arange(VALIDATION_SEED, VALIDATION_SEED + args.validation)
    labels: list[tuple[np.ndarray, np.ndarray, bool, np.ndarray, np.ndarray]] = []
    if args.labels is not None:
        with np.load(args.labels) as old:
            labels += zip(old["obs"], old["action"], old["changed"].tolist(), old["g"], old["h"], strict=True)
    args.out.unlink(missing_ok=True)
    hard: list[int] = []  # --replay: the last round's training scenes with a collision
    for r in range(args.first_round, args.first_round + args.rounds):
        start = time.perf_counter()
        seeds = np.arange(TRAINING_SEED + r * args.episodes, TRAINING_SEED + (r + 1) * args.episodes)
        seeds = np.concatenate([seeds, np.array(hard, dtype=seeds.dtype)])
        fresh = r == args.first_round and not start_from_teacher
        if fresh:  # a fresh student learns first from the expert's own states
            _, _, collided = drive(lambda o: expert(o)[0], seeds, args.noise, labels)
        else:
            _, _, collided = drive(student, seeds, args.noise, labels)
        hard = collided if args.replay else []
        if r < args.first_round + args.relabel:
            print(f"round {r}: {len(labels)} labels", flush=True)
            continue
        x = np.array([row[0] for row in labels])
        y = torch.as_tensor(np.array([row[1] for row in labels]), dtype=torch.float32)
        changed = torch.as_tensor(np.array([row[2] for row in labels]))
        rows_g = torch.as_tensor(np.array([row[3] for row in labels]))
        rows_h = torch.as_tensor(np.array([row[4] for row in labels])) - args.margin
        if fresh:
            mean[n_teacher:], var[n_teacher:] = x[:, n_teacher:].mean(0), x[:, n_teacher:].var(0)
        xn = normalised(x)
        weights = torch.where(changed, args.weight, 1.0)
        for _ in range(args.epochs):
            order = torch.randperm(len(xn))
            for b in range(0, len(xn), 1024):
                idx = order[b : b + 1024]
                action = torch.tanh(net(xn[idx]))
                loss = (weights[idx] * (action - y[idx]).pow(2).sum(-1)).mean()
                if args.constraint:  # the student's own step, through the label state's rows, in cm
                    excess = torch.relu(torch.einsum("bkj,bj->bk", rows_g[idx], step * action) - rows_h[idx])
                    loss = loss + args.constraint * (excess / 0.01).pow(2).sum(-1).mean()
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
        with torch.no_grad():
            fitted = torch.tanh(net(xn))
            error = (fitted - y).pow(2).sum(-1)
            excess = torch.relu(torch.einsum("bkj,bj->bk", rows_g, step * fitted) - (rows_h + args.margin))
        success, collision, _ = drive(student, validation, 0.0, None)
        row = {
            "round": r,
            "labels": len(labels),
            "replayed": int(seeds.size - args.episodes),
            "changed_share": float(changed.float().mean()),
            "error_changed": float(error[changed].mean()) if changed.any() else 0.0,
            "error_unchanged": float(error[~changed].mean()),
            "labels_violated": float((excess.amax(-1) > 0).float().mean()),
            "validation_success_50mm": success,
            "validation_collisions": collision,
            "wall_time_s": time.perf_counter() - start,
        }
        print(json.dumps(row), flush=True)
        with args.out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        folder = args.out.with_suffix("")
        _save(
            net, mean, var, teacher, args.teacher, settings, folder
        )  # after every round: nothing lost if the run stops
        record |= {"rounds": r + 1, "labels": len(labels), "wall_time_s": time.perf_counter() - began, "last": row}
        (folder / "distill_result.json").write_text(json.dumps(record, indent=2) + "\n")
        np.savez_compressed(
            folder.with_suffix(".labels.npz"),
            obs=x,
            action=y.numpy(),
            changed=changed.numpy(),
            g=rows_g.numpy(),
            h=(rows_h + args.margin).numpy(),
        )


def _training_run(teacher: Path) -> Path:
    """The training run a teacher policy folder comes from: the folder itself (a shipped policy) or, for a
    run's ``snapshots/<steps>/`` or ``policy/``, the run."""
    for folder in (teacher, teacher.parent, teacher.parent.parent):
        if (folder / "train_result.json").is_file():
            return folder.resolve()
    raise SystemExit(f"{teacher}: no train_result.json in it or in the run above it")


def _save(
    net: torch.nn.Sequential,
    mean: np.ndarray,
    var: np.ndarray,
    teacher: Policy,
    teacher_folder: Path,
    settings: dict,
    folder: Path,
) -> None:
    """The student as a :class:`Policy` folder: the teacher's metadata (its training config and steps among
    them), with the student's state, layers and ``distilled_from`` (the teacher's folder)."""
    layers = [m for m in net if isinstance(m, torch.nn.Linear)]
    weights = {f"w{i}": m.weight.detach().double().numpy() for i, m in enumerate(layers)}
    weights |= {f"b{i}": m.bias.detach().double().numpy() for i, m in enumerate(layers)}
    weights |= {"obs_mean": mean, "obs_var": var, "log_std": np.zeros(6)}
    meta = _student_meta(teacher.meta, settings, int(mean.shape[0]), len(layers))
    meta["distilled_from"] = str(teacher_folder)
    Policy(weights, meta).save(folder)


def _student_meta(teacher_meta: dict, settings: dict, observation_size: int, layers: int) -> dict:
    """The teacher's ``config.json`` with the student's env settings, observation size and layer count. A
    teacher's clearance layer is left out: the student learned to act alone, and is scored alone."""
    env_kwargs = {k: v for k, v in settings.items() if k in teacher_meta["env_kwargs"] or k == "obstacle_features"}
    meta = {
        key: value for key, value in teacher_meta.items() if key not in ("clearance_layer", "observation", "action")
    }
    meta |= {"format": FORMAT_VERSION, "env_kwargs": env_kwargs}
    return meta | {"observation_size": observation_size, "layers": layers}


if __name__ == "__main__":
    main()
