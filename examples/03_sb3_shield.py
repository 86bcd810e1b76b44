"""A stable-baselines3 policy trained on the library's env, run on the arm through the Shield.

    python examples/03_sb3_shield.py [--steps 30000]

1. Train stable-baselines3's PPO on ``ippo_ctrl/UR5eReach-v0`` (kinematic mode, obstacle-free) for ``--steps``
   environment steps: a policy of the caller's own, not one of ours (the ``baselines`` extra).
2. Run it at its own 20 Hz on an ideal UR5e at 500 Hz: each action becomes a joint target by the env's own
   mapping (``env.unwrapped.action_spec``), and every 2 ms cycle goes through :class:`ippo_ctrl.Shield` (Ruckig,
   the safety filter, the final guard) among two obstacles the policy never saw.

It prints the final TCP error, the smallest clearance and what limited the commands. A short training reaches
only part of the way: the point is the safety layer, which keeps every clearance whatever the policy does.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
from stable_baselines3 import PPO

import ippo_ctrl  # noqa: F401  (registers the envs)
from ippo_ctrl import RobotState, Shield, Sphere
from ippo_ctrl.policy.features import Features


def main(steps: int = 30_000, seed: int = 0) -> dict[str, object]:
    env = gym.make("ippo_ctrl/UR5eReach-v0", mode="kinematic")
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, seed=seed, verbose=0, device="cpu")
    model.learn(total_timesteps=steps)
    reach = env.unwrapped
    obs, _ = env.reset(seed=seed + 1)
    robot, target = reach.robot, reach.target.copy()
    shield = Shield(robot)
    features = Features(robot)  # the obstacle-free env's 16 values
    q, qd = reach.q.copy(), np.zeros(robot.nq)
    tcp = robot.tcp_position(q)
    beside = np.array([0.12, 0.0, 0.0])
    shield.set_obstacles([Sphere((tcp + target) / 2 + beside[[1, 1, 0]] + 0.08, 0.04), Sphere(target + beside, 0.03)])
    counts: dict[str, int] = {}
    clearance = np.inf
    period = round(reach.action_spec.dt_s / 0.002)  # control cycles per policy step
    lower, upper = robot.limits.lower, robot.limits.upper
    for k in range(5000):  # 10 s at 500 Hz
        if k % period == 0:
            obs = features(q, target).astype(np.float32)  # the env's observation at the arm's joint positions
            action, _ = model.predict(obs, deterministic=True)
            goal = reach.action_spec.joint_target(q, action, lower, upper, robot.limits.velocity)
        out = shield.step(RobotState(q, qd, k * 0.002), position=goal)
        q, qd = out.command.q, out.command.qd
        for item in out.limited:
            counts[item] = counts.get(item, 0) + 1
        clearance = min(clearance, out.command.diagnostics.min_clearance_m)
    error = float(np.linalg.norm(robot.tcp_position(q) - target))
    print(f"after {steps} training steps: final error {error * 1e3:.1f} mm, clearance >= {clearance:.3f} m")
    print(f"limited (cycles): {counts}")
    return {"error_m": error, "min_clearance_m": clearance, "limited": counts}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    main(args.steps, args.seed)
