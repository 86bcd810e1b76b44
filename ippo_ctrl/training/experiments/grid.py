"""A grid of training runs, (method, task, seed, budget), read from a TOML file.

The file names the methods, tasks, seeds and step budgets; every combination is one run::

    out = "paper_grid"                     # results folder, relative to this file
    figures = "../docs/experiments"        # figures and table (default: <out>/figures)
    methods = ["ippo", "ppo", "sac"]       # see METHODS
    tasks = ["reach", "obstacles"]         # see TASKS
    seeds = [0, 1, 2]
    budgets = [100000]                     # environment steps per run
    method_budgets = { sac = [30000] }     # optional: other budgets for some methods
    eval_episodes = 100                    # the paper's protocol: >= 100 targets per threshold

    [ppo]                                  # TrainConfig fields for our PPO family (every preset)
    ent_coef = 0.0

    [sb3]                                  # keyword arguments for every stable-baselines3 baseline
    net_arch = [256, 256]

    [task_settings.reach]                  # optional: another env id or env settings for a task
    env_kwargs = { mode = "physics" }

Every method sees the same environment (observation, action, reward, episode length): a task's env settings are
those of the policy shipped for it (``policies/<name>/config.json``), so the grid compares methods on exactly the
task the shipped IPPO policies were trained on.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ippo_ctrl._resources import data_dir
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.policy import folder

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

#: Our trainer's presets (``ippo_ctrl.training.rl.config.PRESETS``) plus the AEP-likelihood ablation, each as
#: ``(preset, TrainConfig overrides)``.
OWN_METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "ippo": ("ippo", {}),
    "ppo-aep": ("ppo-aep", {}),
    "ppo-pf": ("ppo-pf", {}),
    "ppo": ("ppo", {}),
    "ippo-exact": ("ippo", {"aep_likelihood": "exact"}),
}
#: The stable-baselines3 baselines of the paper (the ``baselines`` extra).
SB3_METHODS = ("a2c", "ddpg", "sac", "td3")
METHODS = (*OWN_METHODS, *SB3_METHODS)
#: Task name -> the shipped policy whose env it uses.
TASKS = {"reach": "ur5e_reach", "obstacles": "ur5e_reach_obstacles"}
#: Relative cost per environment step (measured here: SAC 84, TD3 127, DDPG 133, A2C 1050, our PPO family
#: about 2400 steps/s); runs are scheduled cheapest first within each seed so a partial grid is balanced.
COST = {"sac": 30.0, "td3": 20.0, "ddpg": 19.0, "a2c": 2.5}


@dataclass(frozen=True)
class Task:
    """One reaching task: a Gymnasium id and its settings."""

    name: str
    env_id: str
    env_kwargs: dict[str, Any]


@dataclass(frozen=True)
class RunSpec:
    """One cell of the grid."""

    method: str
    task: Task
    seed: int
    budget: int
    eval_episodes: int
    ppo: dict[str, Any] = field(default_factory=dict)
    sb3: dict[str, Any] = field(default_factory=dict)

    @property
    def run_id(self) -> str:
        """A folder name: ``<task>-<method>-s<seed>-<budget>``."""
        return f"{self.task.name}-{self.method}-s{self.seed}-{self.budget}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "method": self.method,
            "task": self.task.name,
            "env_id": self.task.env_id,
            "env_kwargs": self.task.env_kwargs,
            "seed": self.seed,
            "budget": self.budget,
            "eval_episodes": self.eval_episodes,
            "ppo": self.ppo,
            "sb3": self.sb3,
        }


@dataclass(frozen=True)
class Grid:
    """A parsed grid file."""

    path: Path
    out: Path
    figures: Path
    methods: tuple[str, ...]
    tasks: tuple[Task, ...]
    seeds: tuple[int, ...]
    budgets: tuple[int, ...]
    eval_episodes: int
    ppo: dict[str, Any]
    sb3: dict[str, Any]
    method_budgets: dict[str, tuple[int, ...]] = field(default_factory=dict)

    def budgets_of(self, method: str) -> tuple[int, ...]:
        """The step budgets of one method: its ``method_budgets`` entry, else the grid's ``budgets``."""
        return self.method_budgets.get(method, self.budgets)

    def runs(self) -> list[RunSpec]:
        """Every combination, seed by seed (all methods of seed 0 first), cheapest method first."""
        specs = [
            RunSpec(method, task, seed, budget, self.eval_episodes, self.ppo, self.sb3)
            for seed in self.seeds
            for method in self.methods
            for budget in self.budgets_of(method)
            for task in self.tasks
        ]
        order = {s.run_id: i for i, s in enumerate(specs)}
        return sorted(specs, key=lambda s: (s.seed, s.budget * COST.get(s.method, 1.0), order[s.run_id]))


def _task(name: str, overrides: dict[str, Any]) -> Task:
    if name not in TASKS:
        raise ConfigurationError(f"unknown task {name!r}. Expected one of: {', '.join(TASKS)}")
    meta = folder.read_meta(data_dir("policies") / TASKS[name])
    unknown = set(overrides) - {"env_id", "env_kwargs"}
    if unknown:
        got = ", ".join(sorted(unknown))
        raise ConfigurationError(f"[task_settings.{name}] accepts env_id and env_kwargs. Got: {got}")
    env_kwargs = {**meta["env_kwargs"], **overrides.get("env_kwargs", {})}
    return Task(name, overrides.get("env_id", meta["env_id"]), env_kwargs)


def _int_list(data: dict[str, Any], key: str, minimum: int) -> tuple[int, ...]:
    values = data.get(key)
    if not isinstance(values, list) or not values or not all(isinstance(v, int) and v >= minimum for v in values):
        raise ConfigurationError(f"grid key {key!r} must be a non-empty list of integers >= {minimum}. Got: {values!r}")
    if len(set(values)) != len(values):
        raise ConfigurationError(f"grid key {key!r} has repeated values: {values!r}")
    return tuple(values)


def load_grid(path: str | Path) -> Grid:
    """Parse and validate a grid file; errors name the key at fault."""
    path = Path(path).resolve()
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigurationError(f"cannot read the grid file {path}: {exc}") from exc
    known = {
        *("out", "figures", "methods", "tasks", "task_settings", "seeds", "budgets", "method_budgets"),
        *("eval_episodes", "ppo", "sb3"),
    }
    unknown = set(data) - known
    if unknown:
        raise ConfigurationError(f"unknown grid keys {sorted(unknown)}. Expected some of: {', '.join(sorted(known))}")
    methods = data.get("methods")
    if not isinstance(methods, list) or not methods:
        raise ConfigurationError(f"grid key 'methods' must be a non-empty list. Got: {methods!r}")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ConfigurationError(f"unknown methods {bad}. Expected some of: {', '.join(METHODS)}")
    task_names = data.get("tasks")
    if not isinstance(task_names, list) or not task_names:
        raise ConfigurationError("grid key 'tasks' must list at least one of: " + ", ".join(TASKS))
    task_overrides = data.get("task_settings", {})
    stray = set(task_overrides) - set(task_names)
    if stray:
        raise ConfigurationError(f"[task_settings] names tasks not in 'tasks': {', '.join(sorted(stray))}")
    tasks = tuple(_task(name, task_overrides.get(name, {})) for name in task_names)
    eval_episodes = data.get("eval_episodes", 100)
    if not isinstance(eval_episodes, int) or eval_episodes < 1:
        raise ConfigurationError(f"grid key 'eval_episodes' must be an integer >= 1. Got: {eval_episodes!r}")
    per_method = data.get("method_budgets", {})
    if not isinstance(per_method, dict):
        raise ConfigurationError(
            f"grid key 'method_budgets' must be a table of method = [budgets]. Got: {per_method!r}"
        )
    stray = set(per_method) - set(methods)
    if stray:
        raise ConfigurationError(f"[method_budgets] names methods not in 'methods': {', '.join(sorted(stray))}")
    method_budgets = {m: _int_list(per_method, m, 1) for m in per_method}
    out = (path.parent / data.get("out", path.stem)).resolve()
    return Grid(
        path=path,
        out=out,
        figures=(path.parent / data["figures"]).resolve() if "figures" in data else out / "figures",
        methods=tuple(methods),
        tasks=tasks,
        seeds=_int_list(data, "seeds", 0),
        budgets=_int_list(data, "budgets", 1),
        eval_episodes=eval_episodes,
        ppo=dict(data.get("ppo", {})),
        sb3=dict(data.get("sb3", {})),
        method_budgets=method_budgets,
    )
