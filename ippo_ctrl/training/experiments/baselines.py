"""The paper's baselines, A2C, DDPG, SAC and TD3 from stable-baselines3, on our envs (the ``baselines`` extra).

Same environment as our trainer (the task's env id and settings: observation, action bounds, reward, 100-step
episodes) and the same network size (two hidden layers of 256 for actor and critic, ``net_arch=[256, 256]``
unless the grid's ``[sb3]`` table says otherwise). Everything else is stable-baselines3's default for the
algorithm, with one addition: DDPG and TD3 get Gaussian exploration noise of ``action_noise_std`` (0.1) times
the action bound, as in stable-baselines3's own examples (their default is no noise at all, which does not
explore). One environment, one torch thread, CPU: one run uses one core.

Checkpoints: every ``checkpoint_every`` steps the run saves the model (with its optimisers), the replay buffer
(off-policy methods), the step count, the wall time so far and the recent episodes, each file written under a
temporary name and renamed; a run started again in the same folder continues from there (the sweep's resume).
Random streams are not part of stable-baselines3's saved state, so a resumed run is a valid continuation but
not bit-identical to an uninterrupted one (our trainer's resume is).

The learning curve is recorded the way our trainer records it (``metrics.jsonl`` rows every ``log_every``
steps: undiscounted episode return, success, final error and collision rate over the last 100 episodes), so
the two can be drawn on one figure.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ippo_ctrl.exceptions import ConfigurationError

ALGORITHMS = ("a2c", "ddpg", "sac", "td3")
#: Exploration noise for DDPG and TD3 [fraction of the action bound].
ACTION_NOISE_STD = 0.1
#: Our trainer's batch (32 envs x 128 steps): the curves of both get a row this often.
LOG_EVERY = 4096


class SB3Policy:
    """A trained stable-baselines3 model with the interface ``ippo_ctrl.training.rl.evaluate`` expects."""

    def __init__(self, model: Any, env_id: str, env_kwargs: dict[str, Any]) -> None:
        self.model = model
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs)
        self.observation_size = int(np.prod(model.observation_space.shape))

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action for one observation."""
        action, _ = self.model.predict(np.asarray(obs, dtype=np.float32), deterministic=True)
        return np.asarray(action, dtype=np.float64)


CHECKPOINT = "checkpoint.json"
#: Steps between checkpoints (about 2-4 min of an off-policy baseline on this machine).
CHECKPOINT_EVERY = 20_000


def _replace(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` then rename onto ``path``: a crash leaves the old file or the new one, never half of one."""
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    write(tmp)
    os.replace(tmp, path)


def _curve_callback(
    path: Path, log_every: int, checkpoint_every: int, save: Callable[[int, float, list], None], resumed: dict
) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class Curve(BaseCallback):
        """Writes our trainer's metrics rows from the episodes SB3 finishes, and the checkpoints."""

        def __init__(self) -> None:
            super().__init__()
            self.episodes: deque[dict[str, float]] = deque(resumed.get("episodes", []), maxlen=100)
            self.returns: np.ndarray | None = None
            done = int(resumed.get("steps", 0))
            self.next_row = (done // log_every + 1) * log_every
            self.next_checkpoint = (done // checkpoint_every + 1) * checkpoint_every
            self.wall_before = float(resumed.get("wall_time_s", 0.0))
            self.start = time.perf_counter()

        def wall(self) -> float:
            return self.wall_before + time.perf_counter() - self.start

        def _on_step(self) -> bool:
            rewards = np.asarray(self.locals["rewards"], dtype=np.float64)
            if self.returns is None:
                self.returns = np.zeros_like(rewards)
            self.returns += rewards
            for i, done in enumerate(self.locals["dones"]):
                if done:
                    info = self.locals["infos"][i]
                    self.episodes.append(
                        {
                            "return": float(self.returns[i]),
                            "success": float(bool(info.get("is_success", False))),
                            "error": float(info.get("error", math.nan)),
                            "collision": float(bool(info.get("collision", False))),
                        }
                    )
                    self.returns[i] = 0.0
            if self.num_timesteps >= self.next_row:
                self.next_row += log_every
                self._write_row()
            return True

        def _on_rollout_end(self) -> None:
            # Here, not in _on_step: SB3 stores a step's transition after the callback, and by the end of the
            # rollout every one of them is in the buffer.
            if self.num_timesteps >= self.next_checkpoint:
                self.next_checkpoint = (self.num_timesteps // checkpoint_every + 1) * checkpoint_every
                save(self.num_timesteps, self.wall(), list(self.episodes))

        def _on_training_end(self) -> None:
            if self.num_timesteps + log_every != self.next_row:  # the last row is not written yet
                self._write_row()

        def _write_row(self) -> None:
            eps = list(self.episodes)
            elapsed = self.wall()
            row: dict[str, Any] = {"step": self.num_timesteps, "wall_time_s": elapsed}
            row["steps_per_s"] = self.num_timesteps / max(elapsed, 1e-9)
            for key, name in (("return", "mean_return"), ("success", "success_rate"), ("error", "mean_error_m")):
                row[name] = float(np.mean([e[key] for e in eps])) if eps else math.nan
            row["collision_rate"] = float(np.mean([e["collision"] for e in eps])) if eps else math.nan
            with path.open("a") as f:
                f.write(json.dumps(row) + "\n")

    return Curve()


def train_sb3(
    algo: str,
    env_id: str,
    env_kwargs: dict[str, Any],
    steps: int,
    seed: int,
    out_dir: Path,
    settings: dict[str, Any] | None = None,
    log_every: int = LOG_EVERY,
    checkpoint_every: int = CHECKPOINT_EVERY,
) -> tuple[SB3Policy, dict[str, Any]]:
    """Train one baseline, continuing from ``out_dir``'s checkpoint if there is one; returns the policy and
    ``{steps, wall_time_s, steps_per_s, resumed_from}`` (wall time summed over every attempt).

    ``settings``: keyword arguments for the algorithm (``net_arch`` goes into ``policy_kwargs``,
    ``action_noise_std`` sets the DDPG/TD3 noise). The model is saved as ``out_dir/model.zip``, the curve
    as ``out_dir/metrics.jsonl``, checkpoints as ``checkpoint.{json,zip}`` (and ``replay_buffer.pkl``).
    """
    if algo not in ALGORITHMS:
        raise ConfigurationError(f"unknown baseline {algo!r}. Expected one of: {', '.join(ALGORITHMS)}")
    try:
        import stable_baselines3 as sb3
        from stable_baselines3.common.noise import NormalActionNoise
    except ImportError as exc:  # pragma: no cover - depends on the extra
        raise ConfigurationError("the baselines need stable-baselines3: pip install 'ippo-ctrl[baselines]'") from exc
    import gymnasium as gym
    import torch

    import ippo_ctrl  # noqa: F401  (registers the env ids)

    torch.set_num_threads(1)
    settings = dict(settings or {})
    net_arch = list(settings.pop("net_arch", [256, 256]))
    noise_std = float(settings.pop("action_noise_std", ACTION_NOISE_STD))
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = out_dir / "metrics.jsonl"
    env = gym.make(env_id, **env_kwargs)
    cls = {"a2c": sb3.A2C, "ddpg": sb3.DDPG, "sac": sb3.SAC, "td3": sb3.TD3}[algo]
    buffer = out_dir / "replay_buffer.pkl"
    resumed: dict[str, Any] = {}
    if (out_dir / CHECKPOINT).is_file() and (out_dir / "checkpoint.zip").is_file():
        resumed = json.loads((out_dir / CHECKPOINT).read_text())
        model = cls.load(out_dir / "checkpoint.zip", env=env, device="cpu")
        if hasattr(model, "load_replay_buffer") and buffer.is_file():
            model.load_replay_buffer(buffer)
        if int(model.num_timesteps) != int(resumed["steps"]):
            raise ConfigurationError(f"{out_dir}: checkpoint files disagree; delete them to start the run again")
        rows = [line for line in metrics.read_text().splitlines() if line.strip()] if metrics.is_file() else []
        kept = [r for r in rows if json.loads(r)["step"] <= resumed["steps"]]
        metrics.write_text("".join(r + "\n" for r in kept))
    else:
        metrics.unlink(missing_ok=True)
        kwargs: dict[str, Any] = {"policy_kwargs": {"net_arch": net_arch}, "seed": seed, "device": "cpu", "verbose": 0}
        if algo in ("ddpg", "td3"):
            bound = np.asarray(env.action_space.high, dtype=np.float64)
            kwargs["action_noise"] = NormalActionNoise(np.zeros_like(bound), noise_std * bound)
        model = cls("MlpPolicy", env, **{**kwargs, **settings})

    def save(done: int, wall: float, episodes: list) -> None:
        _replace(out_dir / "checkpoint.zip", model.save)
        if hasattr(model, "save_replay_buffer"):
            _replace(buffer, model.save_replay_buffer)
        state = {"steps": done, "wall_time_s": wall, "episodes": episodes}
        _replace(out_dir / CHECKPOINT, lambda tmp: tmp.write_text(json.dumps(state)))

    callback = _curve_callback(metrics, log_every, checkpoint_every, save, resumed)
    remaining = steps - int(model.num_timesteps)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=not resumed)
    wall = callback.wall()
    model.save(out_dir / "model.zip")
    env.close()
    stats = {
        "steps": int(model.num_timesteps),
        "wall_time_s": wall,
        "steps_per_s": model.num_timesteps / wall,
        "resumed_from": int(resumed.get("steps", 0)),
    }
    return SB3Policy(model, env_id, env_kwargs), stats
