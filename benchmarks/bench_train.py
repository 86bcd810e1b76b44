"""Training speed and result: our IPPO against stable-baselines3 PPO, same env, same budget, one script run.

Both learners use one torch thread and two env processes on this 2-core machine (ours: ``num_workers=2``;
SB3: ``SubprocVecEnv`` with two envs, its standard way to use both cores), the paper's network (two tanh
layers of 256), PPO's clip 0.2, gamma 0.99, GAE 0.95, 10 epochs and a 4096-step batch, on the env settings of
the shipped ``ur5e_reach`` policy's first training run (``ENV_KWARGS``). After training, both
deterministic policies are scored with the paper's protocol (``ippo_ctrl.training.rl.evaluate``) on the same seeded
episodes. Writes ``benchmarks/results/train.json``.

    python benchmarks/bench_train.py                         # 1e6 steps each, physics mode (the env default)
    python benchmarks/bench_train.py --steps 1e5 --mode kinematic
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.training.rl.config import TrainConfig
from ippo_ctrl.training.rl.evaluate import EvalConfig, run_episodes, score, success_at
from ippo_ctrl.training.rl.trainer import Trainer

RESULTS = Path(__file__).resolve().parent / "results"
#: The env settings and trainer overrides of the shipped ``ur5e_reach`` policy's first run (see its card), SB3 gets
#: the same env, so both learn the same task.
ENV_KWARGS: dict[str, Any] = {
    "reward": {"w_clearance": 1.0, "tau_e": 1e-6},
    "success_threshold_m": 1e-4,
    "robot": "ur5e_2f140",
}
OUR_OVERRIDES: dict[str, Any] = {"ent_coef": 0.0, "log_std_init": -1.0}


class SB3Policy:
    """Adapter: an SB3 model with the attributes ``run_episodes`` reads from a :class:`Policy`."""

    def __init__(self, model: Any, env_id: str, env_kwargs: dict[str, Any], observation_size: int) -> None:
        self.model = model
        self.env_id = env_id
        self.env_kwargs = env_kwargs
        self.observation_size = observation_size

    def act(self, obs: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(obs.astype(np.float32), deterministic=True)
        return np.asarray(action, dtype=np.float64)


def run_ours(env_id: str, env_kwargs: dict[str, Any], steps: int, seed: int, folder: Path) -> tuple[dict, Policy]:
    cfg = TrainConfig.preset(
        "ippo",
        env_id=env_id,
        env_kwargs=env_kwargs,
        total_steps=steps,
        seed=seed,
        checkpoint_every=max(steps, 4096),
        **OUR_OVERRIDES,
    )
    start = time.perf_counter()
    result = Trainer(cfg, folder).train(progress=True)
    wall = time.perf_counter() - start
    return {"wall_s": wall, "steps": result.steps, "steps_per_s": result.steps / wall}, Policy.load(folder / "policy")


def run_sb3(env_id: str, env_kwargs: dict[str, Any], steps: int, seed: int) -> tuple[dict, SB3Policy]:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    import ippo_ctrl  # noqa: F401  (registers the ids)

    torch.set_num_threads(1)
    envs = make_vec_env(env_id, n_envs=2, seed=seed, vec_env_cls=SubprocVecEnv, env_kwargs=env_kwargs)
    model = PPO(
        "MlpPolicy",
        envs,
        n_steps=2048,
        batch_size=1024,
        n_epochs=10,
        learning_rate=3e-4,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        policy_kwargs={"net_arch": [256, 256], "activation_fn": torch.nn.Tanh},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=steps, progress_bar=False)
    wall = time.perf_counter() - start
    obs_size = int(np.prod(envs.observation_space.shape))
    envs.close()
    return {"wall_s": wall, "steps": int(model.num_timesteps), "steps_per_s": model.num_timesteps / wall}, SB3Policy(
        model, env_id, env_kwargs, obs_size
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="ippo_ctrl/UR5eReach-v0")
    parser.add_argument("--mode", choices=["physics", "kinematic"], default="physics")
    parser.add_argument("--steps", type=float, default=1e6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=200, help="evaluation episodes per learner")
    parser.add_argument("--out", type=Path, default=RESULTS / "train.json")
    args = parser.parse_args()
    steps = int(args.steps)
    env_kwargs = {**ENV_KWARGS, "mode": args.mode}
    torch.set_num_threads(1)
    load_before = os.getloadavg()[0]

    with tempfile.TemporaryDirectory() as tmp:
        ours, our_policy = run_ours(args.env, env_kwargs, steps, args.seed, Path(tmp) / "ours")
        print(f"ours: {ours['steps']} steps in {ours['wall_s']:.0f} s ({ours['steps_per_s']:.0f} steps/s)")
        theirs, their_policy = run_sb3(args.env, env_kwargs, steps, args.seed)
        print(f"sb3:  {theirs['steps']} steps in {theirs['wall_s']:.0f} s ({theirs['steps_per_s']:.0f} steps/s)")
        eval_cfg = EvalConfig(episodes=args.episodes)
        for record, policy in ((ours, our_policy), (theirs, their_policy)):
            scored = score(run_episodes(policy, eval_cfg), eval_cfg.thresholds_mm)  # type: ignore[arg-type]
            record["success_at_mm"] = {str(t): success_at(scored, t) for t in (10.0, 20.0, 50.0)}
            record["final_error_mm"] = scored["final_error_mm"]

    out = {
        "benchmark": "bench_train",
        "command": f"python benchmarks/bench_train.py --steps {args.steps:g} --mode {args.mode} --seed {args.seed}",
        "machine": f"{platform.machine()} {platform.python_implementation()} {platform.python_version()}, 2 cores",
        "load_average_1min_before_after": [load_before, os.getloadavg()[0]],
        "env": args.env,
        "env_kwargs": env_kwargs,
        "our_overrides": OUR_OVERRIDES,
        "steps": steps,
        "evaluation_episodes": args.episodes,
        "ours_ippo": ours,
        "sb3_ppo": theirs,
        "speed_ratio_ours_over_sb3": ours["steps_per_s"] / theirs["steps_per_s"],
        "targets": {
            "ours wall time for 1e6 steps": "<= 600 s",
            "speed ratio": ">= 2",
            "success at 20 mm": "ours >= sb3",
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps({k: out[k] for k in ("speed_ratio_ours_over_sb3",)}, indent=2))
    for name in ("ours_ippo", "sb3_ppo"):
        r = out[name]
        print(f"{name}: success at 10/20/50 mm {r['success_at_mm']}, final error {r['final_error_mm']['mean']:.1f} mm")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
