"""Training configuration: every knob of the IPPO trainer, with the paper's or the authors' defaults.

The two deltas from PPO are two switches, ``aep`` (action ensembles, eq. 13-14) and ``policy_feedback``
(eq. 15); the presets set them:

============  =====  ===============
preset        aep    policy_feedback
============  =====  ===============
``ippo``      yes    yes
``ppo-aep``   yes    no
``ppo-pf``    no     yes
``ppo``       no     no
============  =====  ===============
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.training.rl.aep import LIKELIHOODS

PRESETS: dict[str, dict[str, bool]] = {
    "ippo": {"aep": True, "policy_feedback": True},
    "ppo-aep": {"aep": True, "policy_feedback": False},
    "ppo-pf": {"aep": False, "policy_feedback": True},
    "ppo": {"aep": False, "policy_feedback": False},
}


@dataclass(frozen=True)
class TrainConfig:
    """IPPO/PPO training run. Defaults follow the paper and the authors' code (REFERENCE.md section 2)."""

    env_id: str = "ippo_ctrl/UR5eReach-v0"
    """Gymnasium id of the task."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments for ``gymnasium.make`` (e.g. ``{"mode": "kinematic"}``)."""
    algo: str = "ippo"
    """Preset name, recorded in checkpoints; ``aep`` and ``policy_feedback`` below are what counts."""
    total_steps: int = 1_000_000
    """Env steps to train for (the paper: 1e4 episodes x 100 steps)."""
    seed: int = 0
    """Seed of the envs, the networks and all sampling."""

    num_envs: int = 32
    """Parallel envs; one rollout batch is ``num_envs * rollout_steps`` steps."""
    num_workers: int = 2
    """Processes that step the envs, this one included (1 = all in this process; see ippo_ctrl.training.envs.vector)."""
    rollout_steps: int = 128
    """Steps per env between updates."""
    update_epochs: int = 10
    """K: passes over each batch (the authors: 20)."""
    minibatch_size: int = 1024
    """Samples per gradient step."""

    lr_actor: float = 3e-4
    """Adam step size of the actor (authors: 3e-4)."""
    lr_critic: float = 3e-4
    """Adam step size of the critic (authors: 3e-4)."""
    anneal_lr: bool = True
    """Linear learning-rate decay to 0 over the run."""
    gamma: float = 0.99
    """Discount of plain PPO (paper: 0.99); with policy feedback, its upper clip."""
    gae_lambda: float = 0.95
    """GAE lambda (authors: 0.95)."""
    clip_eps: float = 0.2
    """PPO clip epsilon (paper: 0.2)."""
    ent_coef: float = 0.01
    """Entropy bonus weight (authors: 0.01)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip (authors: 0.5)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of actor and critic (paper: two layers of 256)."""
    log_std_init: float = -0.5
    """Initial log standard deviation of the policy."""
    norm_obs: bool = True
    """Running observation normalisation (authors: on)."""
    scale_reward: bool = True
    """Divide rewards by the running std of the discounted return (authors: on)."""
    norm_adv: bool = True
    """Normalise advantages per minibatch (authors: on)."""

    aep: bool = True
    """Action ensembles (eq. 13-14)."""
    aep_alpha: float = 12.0
    """beta = 1 + alpha * progress (paper: alpha = 12)."""
    aep_likelihood: str = "paper"
    """``paper``: log N(a | mu, sigma) as the authors; ``exact``: log N(a | mu, sigma / sqrt(n))."""
    policy_feedback: bool = True
    """Per-sample discount clip(pi(s, a), eta, gamma) (eq. 15)."""
    pf_eta: float = 0.6
    """Lower clip of the policy-feedback discount (paper: eta in (0.6, 0.99); authors: 0.6)."""

    imitate_projection: float = 0.0
    """Weight of an actor loss that pulls the mean action toward the step the env's projection made, on the
    steps it changed (``info["shielded"]``): the squared distance to that step in action units, averaged over
    those steps. Needs an env with ``projection_m`` and delta actions; 0 (off) by default."""

    init_policy: str = ""
    """A policy folder (``policies/<name>`` or a run's ``policy/``) to fine-tune: its actor weights and its
    observation statistics start the run, the statistics stay fixed (the network was fitted to them), and
    the critic starts fresh (see ``critic_warmup_steps``); ``log_std_init`` sets the exploration. Its sizes
    must match the env and ``hidden``. ``""``: a fresh actor."""
    critic_warmup_steps: int = 0
    """Env steps at the start of the run during which only the critic learns: a fine-tuned actor's first
    advantages come from an untrained critic, and updating the actor on them undoes what it knew."""

    torch_threads: int = 1
    """torch intra-op threads in the learner; the env workers use the other core."""
    checkpoint_every: int = 100_000
    """Env steps between checkpoints (each also resets every env; see trainer docstring)."""

    def __post_init__(self) -> None:
        positive = ("total_steps", "num_envs", "num_workers", "rollout_steps", "update_epochs", "minibatch_size")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ConfigurationError(f"TrainConfig.{name} must be >= 1. Got: {getattr(self, name)}")
        if self.num_envs % self.num_workers:
            raise ConfigurationError(
                f"TrainConfig.num_envs must be a multiple of num_workers. Got: {self.num_envs} and {self.num_workers}"
            )
        if self.minibatch_size > self.batch_size:
            raise ConfigurationError(
                f"TrainConfig.minibatch_size must be <= num_envs * rollout_steps = {self.batch_size}. "
                f"Got: {self.minibatch_size}"
            )
        if self.aep_likelihood not in LIKELIHOODS:
            raise ConfigurationError(
                f"TrainConfig.aep_likelihood must be one of {LIKELIHOODS}. Got: {self.aep_likelihood!r}"
            )
        if not 0.0 < self.pf_eta <= self.gamma <= 1.0:
            raise ConfigurationError(f"TrainConfig needs 0 < pf_eta <= gamma <= 1. Got: {self.pf_eta}, {self.gamma}")
        for name in ("lr_actor", "lr_critic", "clip_eps", "gae_lambda"):
            if not getattr(self, name) > 0:
                raise ConfigurationError(f"TrainConfig.{name} must be > 0. Got: {getattr(self, name)}")
        if int(self.critic_warmup_steps) < 0:
            raise ConfigurationError(f"TrainConfig.critic_warmup_steps must be >= 0. Got: {self.critic_warmup_steps}")
        if not self.imitate_projection >= 0.0:
            raise ConfigurationError(f"TrainConfig.imitate_projection must be >= 0. Got: {self.imitate_projection}")
        if self.checkpoint_every < self.batch_size:
            raise ConfigurationError(
                f"TrainConfig.checkpoint_every must be >= one batch ({self.batch_size} steps). "
                f"Got: {self.checkpoint_every}"
            )

    @property
    def batch_size(self) -> int:
        """Steps per update: ``num_envs * rollout_steps``."""
        return self.num_envs * self.rollout_steps

    @classmethod
    def preset(cls, algo: str, **overrides: Any) -> TrainConfig:
        """A config for one of :data:`PRESETS`, with any field overridden."""
        if algo not in PRESETS:
            raise ConfigurationError(f"unknown algo {algo!r}. Expected one of: {', '.join(PRESETS)}")
        return cls(algo=algo, **{**PRESETS[algo], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigurationError(f"unknown TrainConfig fields: {sorted(unknown)}")
        values = dict(data)
        if "hidden" in values:
            values["hidden"] = tuple(values["hidden"])
        return cls(**values)
