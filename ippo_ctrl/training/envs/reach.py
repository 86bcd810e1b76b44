"""The paper's reaching task as Gymnasium environments: ``UR5eReachEnv`` (16 values) and
``UR5eReachObstacles`` (three obstacles, 19 values).

One episode: the arm starts at :data:`ippo_ctrl.scene.sampling.START_Q` (optionally perturbed), a target is drawn in
the paper's workspace and, with obstacles, three spheres around it (:class:`ippo_ctrl.scene.sampling.SceneSampler`,
driven by the env's seeded ``np_random``). Each step the policy moves the joints; the observation is
:class:`ippo_ctrl.policy.features.Features` at the joint positions the step ends at, the reward
:func:`ippo_ctrl.training.reward.reach_reward` of the paper (or the authors' variant).

**Time.** One env step lasts ``dt_s = 0.05`` s (a 20 Hz policy). The physics mode integrates it in
``substeps = 4`` PyBullet steps of 12.5 ms; the joints follow a straight joint-space line from where they are
to the step's target, one interpolated set-point per physics step. Measured (random moves, seeded): a move
of up to 0.05 rad per joint ends within 1.3e-5 rad of its target (p95); abrupt reversals at the full 0.1 rad
exceed what the shoulder's 150 N m can do in one step and end up to 0.08 rad short (p95), as a real arm
would. Why 4: one joint turning at the 2 rad/s the actions allow moves the wrist about 2 cm per physics
step (0.025 rad at the arm's 0.85 m reach), under an obstacle's 2.5 cm radius, so contacts are caught while
shallow; 2 steps of 25 ms run ~1.5x faster but double that, and 12 steps of 1/240 s cost 2.5x more and
track abrupt moves worse (the same torque limit over shorter steps). The
authors' code ran 100 steps of 1/240 s (0.42 s) per action with a weak position gain, so their joints rarely
reached a target within one step.

**Modes.** ``mode="physics"`` (default) simulates the arm in PyBullet: position-controlled joints with the
model's effort limits as motor forces and its velocity limits as joint velocity clamps; collisions are
PyBullet's contacts (robot-obstacle, robot-table, self). ``mode="kinematic"`` sets the joints to the step's
target directly and never steps PyBullet (it is only loaded to render): kinematics from Pinocchio,
collisions from Coal (:meth:`ippo_ctrl.robot.CollisionModel.min_distance` <= 0 over the same pairs). Both
modes compute the observation with the same ``Features`` call, so the same joint positions give the same
observation; they differ only where the physics cannot follow the target (effort limits, contacts).

**Actions.** Six values per step, one per joint.

* ``action_mode="delta"`` (default): ``a`` in [-1, 1]^6, the joint increment ``max_delta_rad * a`` from the
  measured joint positions, at most 0.1 rad per step (2 rad/s at 20 Hz, within the UR5e's 3.14 rad/s).
  This is what the authors' training code does (``joint_angles += action``), with a bound that a real arm
  can follow in one step: theirs is +-3.14 rad per step. A normalised action space is also what
  stable-baselines3 and Gaussian policies expect.
* ``action_mode="absolute"``: the paper's reading ("the action layer produces the desired joint angles",
  ``a_max = 3.14``): ``a`` in [-a_max, a_max]^6 is the joint target [rad] itself, reached at the joints'
  speed limit: each step moves at most ``v_max * dt_s`` toward it. This is how the authors' inference
  wrapper used their policy.

Targets are clipped to the joint position limits in both modes.

**Episode end.** ``terminated`` when the error falls below ``success_threshold_m`` (1 mm: the paper's
training termination) or, with ``terminate_on_collision`` (default), on any collision; ``truncated`` after
``episode_steps`` (100) steps. ``info`` holds ``error`` [m], ``is_success``, ``collision`` and
``min_clearance`` [m] (the smallest signed distance over every robot-obstacle, robot-table and self pair,
from Coal, in both modes) and ``shielded`` (the step was refused by the optional table/self ``shield``, or
changed by the optional ``projection_m``).

``reset(options=...)`` accepts ``{"q": joint positions, "target": xyz, "obstacles": [Sphere, ...]}`` to place
a scene by hand (each key optional; the rest is drawn as usual).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError
from ippo_ctrl.policy.clearance import ClearanceLayer, StepProjection, step_bounds
from ippo_ctrl.policy.features import (
    ERROR_INDEX,
    GEOMETRY_VALUES,
    OBSTACLE_FEATURES,
    Features,
    assemble_rows,
    observation_size,
)
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q, SceneSampler, Workspace
from ippo_ctrl.scene.shapes import Sphere
from ippo_ctrl.training.reward import RewardConfig, reach_reward, reach_rewards, reward_config

MODES = ("physics", "kinematic")
ACTION_MODES = ("delta", "absolute")
PROJECTION_ROWS = ("pairs", "observation")
RESET_OPTIONS = ("q", "target", "obstacles")
#: Settings that only shape training and are reset to their defaults for evaluation.
TRAINING_ONLY: dict[str, Any] = {
    "start_noise_rad": 0.0,
    "replay_collisions": 0.0,
    "projection_m": 0.0,
    "focus_targets": 0.0,
}
#: Where ``focus_targets`` draws targets: the far, low shell of the workspace, where the arm reaches out
#: across the table (0.80-0.95 m from the base, 5-15 cm above the table).
FOCUS_WORKSPACE = Workspace(r_min=0.80, r_max=0.95, z_min=0.05, z_max=0.15)
#: How many collision scenes ``replay_collisions`` keeps.
REPLAY_SCENES = 64
_D_OBS_START = observation_size(0)  # the observation's d_obs values start here


@dataclass(frozen=True)
class ReachConfig:
    """Settings of a reaching env; see the module docstring for what each does.

    Attributes:
        n_obstacles: 0 (16-value observation) or more (16 + n values); the paper uses 3.
        mode: ``"physics"`` (PyBullet) or ``"kinematic"`` (joints set directly, Pinocchio and Coal only).
        action_mode: ``"delta"`` (bounded joint increments) or ``"absolute"`` (joint targets).
        max_delta_rad: Largest joint increment per step in delta mode [rad].
        a_max_rad: Bound of the absolute joint targets [rad] (paper: 3.14).
        dt_s: Duration of one env step [s].
        substeps: PyBullet steps per env step in physics mode (each lasts ``dt_s / substeps``).
        solver_iterations: PyBullet constraint-solver iterations per physics step.
        episode_steps: Steps before ``truncated`` (paper: 100).
        success_threshold_m: Error below which the episode ends as a success [m] (paper's training: 1 mm).
        terminate_on_collision: End the episode on any collision.
        reward: The reward constants (paper's by default).
        start_noise_rad: Half-width of a uniform perturbation of every joint of the start pose [rad];
            0 starts every episode at ``START_Q`` like the authors' code.
        shield: Refuse a step whose joint target would bring the robot into contact with the table or with
            itself: the joints stay where they are and ``info["shielded"]`` is True. The paper's test added
            joint constraints against exactly these collisions; the Controller's safety filter does the same
            job in deployment. Obstacles are never shielded: avoiding them is the learned skill. Off by default.
        robot: Shipped robot description (``"ur5e"``: TCP at the flange).
        obstacle_features: ``"distance"`` (the paper's ``d_obs``, 16 + n values), ``"geometry"`` (also each
            obstacle's position relative to the nearest link point and to the TCP, 16 + 7 n values) or
            ``"gradient"`` (also each distance's gradient with respect to the joints, 16 + 7 n values); see
            :mod:`ippo_ctrl.policy.features`.
        replay_collisions: Probability that a reset without options replays a scene (start pose, target,
            obstacles) whose episode had a collision, instead of drawing a new one: the last
            ``REPLAY_SCENES`` such scenes are kept, each replayed once (a collision adds it again). A
            training device (the hard scenes are a small share of the steps otherwise); evaluation turns it
            off (:data:`TRAINING_ONLY`), and a reset with a seed empties the store, so that runs stay
            reproducible from any seeded reset. 0 by default.
        projection_m: 0 (off) or a clearance [m]: each step's joint increment is replaced by the nearest one
            whose first-order distances keep every robot-obstacle, robot-table and self pair this far apart
            (:class:`ippo_ctrl.policy.clearance.StepProjection`), before the ``shield``; ``info["shielded"]``
            says the step was changed. A training device, turned off for evaluation (:data:`TRAINING_ONLY`).
        projection_penalty: Subtracted from the reward per ``max_delta_rad`` of change the projection made
            (the Euclidean norm of the joint increment's change, divided by ``max_delta_rad``).
        projection_rows: Which rows the projection keeps: ``"pairs"`` (every pair in reach, from the
            collision model) or ``"observation"`` (one row per obstacle from the observation's distance
            gradients, and the table and self pairs' rows at its joint positions:
            :class:`ippo_ctrl.policy.clearance.ClearanceLayer`, which needs delta actions and, with obstacles,
            ``obstacle_features="gradient"``). With ``"observation"`` a policy trained here is exported with
            the layer (``clearance_layer`` in its ``config.json``) and applies it itself,
            so evaluation, which turns the env's projection off, scores the policy that was trained.
        focus_targets: Probability that a reset without options draws its scene's target from
            :data:`FOCUS_WORKSPACE` (the far, low shell where reaching across the table is hardest) instead of
            the whole workspace. A training device for the scenes the uniform draw rarely gives; evaluation
            turns it off (:data:`TRAINING_ONLY`). 0 by default.
    """

    n_obstacles: int = 0
    mode: str = "physics"
    action_mode: str = "delta"
    max_delta_rad: float = 0.1
    a_max_rad: float = 3.14
    dt_s: float = 0.05
    substeps: int = 4
    solver_iterations: int = 50
    episode_steps: int = 100
    success_threshold_m: float = 1e-3
    terminate_on_collision: bool = True
    reward: RewardConfig = field(default_factory=RewardConfig)
    start_noise_rad: float = 0.0
    robot: str = "ur5e"
    shield: bool = False
    obstacle_features: str = "distance"
    replay_collisions: float = 0.0
    projection_m: float = 0.0
    projection_penalty: float = 0.0
    projection_rows: str = "pairs"
    focus_targets: float = 0.0

    def __post_init__(self) -> None:
        _validate.known_name(self.mode, MODES, "mode")
        _validate.known_name(self.obstacle_features, OBSTACLE_FEATURES, "obstacle_features")
        _validate.known_name(self.action_mode, ACTION_MODES, "action_mode")
        for name in ("n_obstacles", "substeps", "solver_iterations", "episode_steps"):
            value = getattr(self, name)
            low = 0 if name == "n_obstacles" else 1
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= low):
                raise ConfigurationError(f"ReachConfig.{name} must be an int >= {low}. Got: {value!r}")
        for name in ("max_delta_rad", "a_max_rad", "dt_s", "success_threshold_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ConfigurationError(f"ReachConfig.{name} must be a finite number > 0. Got: {value!r}")
        for name in ("replay_collisions", "focus_targets"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
                raise ConfigurationError(f"ReachConfig.{name} must be in [0, 1]. Got: {value!r}")
        for name in ("projection_m", "projection_penalty"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
                raise ConfigurationError(f"ReachConfig.{name} must be a finite number >= 0. Got: {value!r}")
        _validate.known_name(self.projection_rows, PROJECTION_ROWS, "projection_rows")
        if self.projection_rows == "observation" and (
            (self.n_obstacles and self.obstacle_features != "gradient") or self.action_mode != "delta"
        ):
            raise ConfigurationError(
                "ReachConfig.projection_rows='observation' needs action_mode='delta' and, with obstacles, "
                f"obstacle_features='gradient'. Got: {self.n_obstacles} obstacles, {self.obstacle_features!r}, "
                f"{self.action_mode!r}"
            )
        if not (isinstance(self.start_noise_rad, int | float) and 0.0 <= self.start_noise_rad <= math.pi):
            raise ConfigurationError(f"ReachConfig.start_noise_rad must be in [0, pi]. Got: {self.start_noise_rad!r}")
        if not isinstance(self.reward, RewardConfig):
            raise ConfigurationError(f"ReachConfig.reward must be a RewardConfig. Got: {type(self.reward).__name__}")
        if self.dt_s / self.substeps > 0.05:
            raise ConfigurationError(
                f"physics steps longer than 0.05 s are unstable: dt_s / substeps must be <= 0.05 s. "
                f"Got: {self.dt_s} / {self.substeps}"
            )


@functools.cache
def shared_robot(name: str) -> RobotModel:
    """The envs' :class:`RobotModel` of robot ``name``: one per process, shared by every env in it.

    Every query runs forward kinematics from the joint positions it is given, so envs stepped one after
    another never see each other's state; ``robot.data`` holds whichever query ran last. Sharing keeps the
    data that many env copies in one process touch every step small (``benchmarks/bench_env.py``: env copies
    in one process step slower than one env alone as their data outgrows the core's caches)."""
    return RobotModel.from_name(name)


@functools.cache
def _shared_structure(name: str) -> CollisionModel:
    """The obstacle-free :class:`CollisionModel` (table and self pairs) of :func:`shared_robot`, shared alike."""
    return CollisionModel(shared_robot(name))


def _bounds(robot: RobotModel, n_obstacles: int, obstacle_features: str) -> tuple[np.ndarray, np.ndarray]:
    """Observation bounds: joint limits widened by 0.5 rad (the physics may overshoot a little), positions
    within 2 m of the base (the arm reaches about 1 m), distances and obstacle offsets up to 4 m."""
    n_geometry = GEOMETRY_VALUES * n_obstacles if obstacle_features != "distance" else 0
    low = [*(robot.limits.lower - 0.5).tolist(), *[-2.0] * 6, 0.0, *[-4.0] * 3, *[-1.0] * n_obstacles]
    high = [*(robot.limits.upper + 0.5).tolist(), *[2.0] * 6, 4.0, *[4.0] * 3, *[4.0] * n_obstacles]
    low += [-4.0] * n_geometry
    high += [4.0] * n_geometry
    return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)


class StepBatch(NamedTuple):
    """What :meth:`UR5eReachEnv.step_batch` returns: row ``i`` of each array is env ``i``'s step."""

    obs: np.ndarray  #: (n, observation size), float32
    reward: np.ndarray  #: (n,) float64
    terminated: np.ndarray  #: (n,) bool
    truncated: np.ndarray  #: (n,) bool
    infos: dict[str, np.ndarray]  #: each info key (see the module docstring) -> its values, shape (n,)


def _measure(
    envs: Sequence[UR5eReachEnv], q: np.ndarray, contacts: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Observations (n, size) float64, errors (n,), clearances (n,) and collisions (n,) of ``envs[i]`` at
    joint positions ``q[i]``; ``contacts`` are the physics' collisions (None: from Coal's clearance).

    Row ``i`` equals ``envs[i].features(q[i], target)`` exactly: the same
    :meth:`ippo_ctrl.policy.features.Features.parts` per env, then one
    :func:`ippo_ctrl.policy.features.assemble_rows` for all."""
    cfg = envs[0].config
    n, m = len(envs), cfg.n_obstacles
    ee = np.empty((n, 3))
    d_obs = np.empty((n, m))
    geometry = np.empty((n, GEOMETRY_VALUES * m)) if cfg.obstacle_features != "distance" and m else None
    clearance = np.empty(n)
    for i, env in enumerate(envs):
        qi = q[i]
        ee[i], d, g = env._features.parts(qi)
        if m:
            d_obs[i] = d
        if geometry is not None:
            geometry[i] = g
        clearance[i] = env._collision.min_distance(qi)
    targets = np.array([env._target for env in envs])
    extra = () if not m else (d_obs,) if geometry is None else (d_obs, geometry)
    obs64, error = assemble_rows(q, ee, targets, *extra)
    collided = clearance <= 0.0 if contacts is None else contacts
    return obs64, error, clearance, collided


@functools.cache
def _interned(config: ReachConfig) -> ReachConfig:
    """The first-made of the configs equal to ``config``: envs with the same settings share one object."""
    return config


class UR5eReachEnv(gym.Env[np.ndarray, np.ndarray]):
    """Reach a target with the UR5e's TCP (the paper's task; no obstacles by default).

    Args:
        render_mode: ``None``, ``"rgb_array"`` (TinyRenderer, headless) or ``"human"`` (PyBullet GUI).
        n_obstacles: Obstacle spheres per scene (observation size 16 + n).
        mode: ``"physics"`` or ``"kinematic"``.
        action_mode: ``"delta"`` or ``"absolute"``.
        max_delta_rad, a_max_rad, dt_s, substeps, solver_iterations, episode_steps, success_threshold_m,
        terminate_on_collision, start_noise_rad, robot, shield, obstacle_features, replay_collisions,
            projection_m, projection_penalty, projection_rows, focus_targets: See :class:`ReachConfig`.
        reward: ``"paper"``, ``"authors"``, a :class:`ippo_ctrl.training.reward.RewardConfig` or a mapping of its
            fields.
        render_size: Image size (width, height) [pixels] for ``"rgb_array"``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        n_obstacles: int = 0,
        mode: str = "physics",
        action_mode: str = "delta",
        max_delta_rad: float = 0.1,
        a_max_rad: float = 3.14,
        dt_s: float = 0.05,
        substeps: int = 4,
        solver_iterations: int = 50,
        episode_steps: int = 100,
        success_threshold_m: float = 1e-3,
        terminate_on_collision: bool = True,
        reward: str | RewardConfig | Mapping[str, float] = "paper",
        start_noise_rad: float = 0.0,
        robot: str = "ur5e",
        shield: bool = False,
        obstacle_features: str = "distance",
        replay_collisions: float = 0.0,
        projection_m: float = 0.0,
        projection_penalty: float = 0.0,
        projection_rows: str = "pairs",
        focus_targets: float = 0.0,
        render_size: tuple[int, int] = (480, 360),
    ) -> None:
        if render_mode is not None:
            _validate.known_name(render_mode, self.metadata["render_modes"], "render_mode")
        self.render_mode = render_mode
        self.config = cfg = _interned(
            ReachConfig(
                n_obstacles=n_obstacles,
                mode=mode,
                action_mode=action_mode,
                max_delta_rad=max_delta_rad,
                a_max_rad=a_max_rad,
                dt_s=dt_s,
                substeps=substeps,
                solver_iterations=solver_iterations,
                episode_steps=episode_steps,
                success_threshold_m=success_threshold_m,
                terminate_on_collision=terminate_on_collision,
                reward=reward_config(reward),
                start_noise_rad=start_noise_rad,
                robot=robot,
                shield=shield,
                obstacle_features=obstacle_features,
                replay_collisions=replay_collisions,
                projection_m=projection_m,
                projection_penalty=projection_penalty,
                projection_rows=projection_rows,
                focus_targets=focus_targets,
            )
        )
        if len(render_size) != 2 or min(render_size) < 1:
            raise ConfigurationError(f"render_size must be (width, height) >= 1 pixel. Got: {render_size!r}")
        self.render_size = (int(render_size[0]), int(render_size[1]))
        self.metadata = {**self.metadata, "render_fps": 1.0 / cfg.dt_s}

        self.robot = shared_robot(cfg.robot)
        nq = self.robot.nq
        limits = self.robot.limits
        self._lower, self._upper = limits.lower.copy(), limits.upper.copy()
        self._step_limit = limits.velocity * cfg.dt_s  # largest joint move per step [rad], (nq,)
        if cfg.action_mode == "delta" and cfg.max_delta_rad > float(self._step_limit.min()) + 1e-12:
            raise ConfigurationError(
                f"max_delta_rad must be <= the joints' speed limit times dt_s ({self._step_limit.min():.4f} rad). "
                f"Got: {cfg.max_delta_rad}"
            )
        self._sampler = SceneSampler(self.robot, n_obstacles=cfg.n_obstacles, q_start=START_Q)
        self._focus_sampler = (
            SceneSampler(self.robot, n_obstacles=cfg.n_obstacles, workspace=FOCUS_WORKSPACE, q_start=START_Q)
            if cfg.focus_targets
            else None
        )
        # Until the first reset, the obstacles wait far from the robot.
        parked = [Sphere(np.array([10.0, 10.0 + i, 10.0]), self._sampler.region.radius) for i in range(cfg.n_obstacles)]
        self._collision = CollisionModel(self.robot, parked) if cfg.n_obstacles else _shared_structure(cfg.robot)
        self._features = Features(self.robot, self._collision if cfg.n_obstacles else None, cfg.obstacle_features)
        self._reward = cfg.reward
        # The reward's table and self clearance term, and the shield, need those pairs alone (no obstacles).
        self._structure = _shared_structure(cfg.robot) if cfg.reward.w_clearance or cfg.shield else None
        self._projection = StepProjection(self.robot, self._collision, cfg.projection_m) if cfg.projection_m else None
        #: The layer a policy trained here applies itself (``projection_rows="observation"``), else None.
        self.clearance_layer = (
            ClearanceLayer(
                cfg.projection_m,
                cfg.max_delta_rad,
                tuple(self._lower.tolist()),
                tuple(self._upper.tolist()),
                cfg.n_obstacles,
                robot=cfg.robot,
            )
            if cfg.projection_m and cfg.projection_rows == "observation"
            else None
        )

        bound = 1.0 if cfg.action_mode == "delta" else cfg.a_max_rad
        self.action_space = spaces.Box(-bound, bound, shape=(nq,), dtype=np.float32)
        low, high = _bounds(self.robot, cfg.n_obstacles, cfg.obstacle_features)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._a_low, self._a_high = -bound, bound
        self._obs_size = observation_size(cfg.n_obstacles, cfg.obstacle_features)

        self._sim: Any = None  # PyBulletSim of the physics mode, or the one that renders the kinematic mode
        self._sim_obstacles: tuple[Sphere, ...] | None = None
        if cfg.mode == "physics" or render_mode == "human":
            self._sim = self._make_sim(gui=render_mode == "human")
        self._last_frame_time = 0.0

        self._q = np.array(START_Q, dtype=float)
        self._target = np.zeros(3)
        self._obs64 = np.zeros(self._obs_size)
        self._steps = 0
        self._start = self._q.copy()  # the episode's start pose
        self._kept = False
        self._replay: list[tuple[np.ndarray, np.ndarray, tuple[Sphere, ...]]] = []  # collision scenes

    # -- construction helpers ---------------------------------------------------------------------------------

    def _make_sim(self, gui: bool) -> Any:
        from ippo_ctrl.sim import PyBulletSim, SimConfig

        cfg = self.config
        sim_config = SimConfig(time_step_s=cfg.dt_s / cfg.substeps, solver_iterations=cfg.solver_iterations)
        return PyBulletSim(self.robot, gui=gui, config=sim_config)

    # -- state ------------------------------------------------------------------------------------------------

    @property
    def q(self) -> np.ndarray:
        """The joint positions [rad] the last step (or reset) ended at, shape (6,)."""
        return self._q.copy()

    @property
    def target(self) -> np.ndarray:
        """The episode's target [m], shape (3,)."""
        return self._target.copy()

    @property
    def obstacles(self) -> tuple[Sphere, ...]:
        """The episode's obstacle spheres."""
        return self._collision.obstacles if self.config.n_obstacles else ()

    @property
    def features(self) -> Features:
        """The observation function (``features(env.q, env.target)`` is the last observation, in float64)."""
        return self._features

    # -- Gymnasium API ----------------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: Mapping[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise InvalidInputError(f"unknown reset options {unknown}. Expected some of: {', '.join(RESET_OPTIONS)}")
        cfg, rng = self.config, self.np_random
        if seed is not None:
            self._replay.clear()
        sampler = self._sampler
        if self._focus_sampler is not None and not options and rng.random() < cfg.focus_targets:
            sampler = self._focus_sampler
        scene = sampler.sample(rng)
        if not options and self._replay and cfg.replay_collisions and rng.random() < cfg.replay_collisions:
            q_start, replay_target, replay_obstacles = self._replay.pop(int(rng.integers(len(self._replay))))
            options = {"q": q_start, "target": replay_target, "obstacles": replay_obstacles}
        target = _validate.vector(options["target"], 3, "options['target']") if "target" in options else scene.target
        obstacles = tuple(options["obstacles"]) if "obstacles" in options else scene.obstacles
        if len(obstacles) != cfg.n_obstacles:
            raise InvalidInputError(f"options['obstacles'] must hold {cfg.n_obstacles} spheres. Got: {len(obstacles)}")
        if cfg.n_obstacles:
            self._collision.set_obstacles(obstacles)
        q0 = self.robot.check_q(options["q"], "options['q']").copy() if "q" in options else self._start_pose(rng)

        self._start = q0.copy()
        self._kept = False  # whether this episode's scene is in the replay store
        self._target = target.copy()
        self._steps = 0
        collision = None  # kinematic: from Coal, in _observe
        if cfg.mode == "physics":
            sim = self._sim
            sim.reset_joints(q0)
            self._sync_scene(sim)
            q0 = sim.joint_positions()
            collision = sim.detect_contacts().any
        obs, info = self._observe(q0, collision)
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.robot.nq,):
            raise InvalidInputError(f"action must have shape ({self.robot.nq},). Got: {a.shape}")
        if not math.isfinite(sum(a.tolist())):
            raise InvalidInputError(f"action must be finite. Got: {a.tolist()}")
        a = np.minimum(np.maximum(a, self._a_low), self._a_high)
        cfg, q = self.config, self._q
        if cfg.action_mode == "delta":
            dq = cfg.max_delta_rad * a
        else:
            dq = np.minimum(np.maximum(a - q, -self._step_limit), self._step_limit)
        q_target = np.minimum(np.maximum(q + dq, self._lower), self._upper)
        projected, penalty = False, 0.0
        if self._projection is not None:
            q_target, projected, penalty = self._project(q, q_target)
        shielded = cfg.shield and self._structure is not None and self._structure.min_distance(q_target) <= 0.0
        if shielded:
            q_target = q
        shielded = shielded or projected

        if cfg.mode == "physics":
            sim = self._sim
            sim.move_to(q_target, cfg.substeps, start=q)
            q_new = sim.joint_positions()
            collision = sim.contacts().any
        else:
            q_new = q_target
            collision = None  # from Coal, in _observe
        obs, info = self._observe(q_new, collision)
        info["shielded"] = shielded
        self._steps += 1
        d_obs = self._obs64[_D_OBS_START : _D_OBS_START + cfg.n_obstacles].tolist()
        if self._structure is None:
            clearance = math.inf
        elif self._structure is self._collision:  # no obstacles: _observe just measured the same pairs at q_new
            clearance = info["min_clearance"]
        else:
            clearance = self._structure.min_distance(q_new)
        reward = reach_reward(info["error"], d_obs, info["collision"], self._reward, clearance)
        if projected:
            reward -= penalty
        terminated = info["is_success"] or (cfg.terminate_on_collision and info["collision"])
        if info["collision"]:
            self._keep_for_replay()
        truncated = self._steps >= cfg.episode_steps and not terminated
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    @staticmethod
    def step_batch(envs: Sequence[UR5eReachEnv], actions: np.ndarray) -> StepBatch:
        """Step every env of ``envs`` at once, env ``i`` with ``actions[i]``: the same result, value for value,
        as ``envs[i].step(actions[i])`` one after another (the infos as arrays), with the arithmetic done once
        for all of them; only the joint motion and the distance queries run per env. In one process
        (``benchmarks/bench_env.py``, 2026-12-18) 64 kinematic envs stepped this way run at 1.45x (obstacles)
        and 1.95x (no obstacles) one env's steps per second, 8-32 physics envs at 1.0-1.15x. For one env
        ``step`` is faster: numpy's cost per call outweighs the arithmetic of six values.

        Every env must have the same settings (``config``) and be stepped here, not through wrappers that
        change a step. :class:`ippo_ctrl.training.envs.vector.BatchedVectorEnv` steps each group of envs this way.
        Episodes that end are not reset here.

        Args:
            envs: Envs of one class with the same settings, each reset.
            actions: Shape (len(envs), 6).
        """
        env0 = envs[0]
        cfg, nq, n = env0.config, env0.robot.nq, len(envs)
        if any(env.config is not cfg for env in envs):  # equal settings are one object (_interned)
            raise ConfigurationError("step_batch: every env must have the same settings (config)")
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (n, nq):
            raise InvalidInputError(f"actions must have shape ({n}, {nq}). Got: {a.shape}")
        if not np.isfinite(a).all():
            row = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
            where = "" if n == 1 else f" (env {row})"
            raise InvalidInputError(f"action must be finite{where}. Got: {a[row].tolist()}")
        a = np.minimum(np.maximum(a, env0._a_low), env0._a_high)
        q = np.array([env._q for env in envs])
        if cfg.action_mode == "delta":
            dq = cfg.max_delta_rad * a
        else:
            dq = np.minimum(np.maximum(a - q, -env0._step_limit), env0._step_limit)
        q_target = np.minimum(np.maximum(q + dq, env0._lower), env0._upper)
        shielded = np.zeros(n, dtype=bool)
        penalty = np.zeros(n)
        if env0._projection is not None:
            for i, env in enumerate(envs):
                q_target[i], shielded[i], penalty[i] = env._project(q[i], q_target[i])
        structure = env0._structure
        if cfg.shield and structure is not None:
            for i in range(n):
                if structure.min_distance(q_target[i]) <= 0.0:
                    q_target[i] = q[i]
                    shielded[i] = True

        contacts = None  # kinematic: from Coal, in _measure
        if cfg.mode == "physics":
            q_new = np.empty_like(q_target)
            contacts = np.empty(n, dtype=bool)
            for i, env in enumerate(envs):
                sim = env._sim
                sim.move_to(q_target[i], cfg.substeps, start=q[i])
                q_new[i] = sim.joint_positions()
                contacts[i] = sim.contacts().any
        else:
            q_new = q_target
        obs64, error, clearance, collision = _measure(envs, q_new, contacts)

        d_obs = obs64[:, _D_OBS_START : _D_OBS_START + cfg.n_obstacles]
        table_self: np.ndarray | float
        if structure is None:
            table_self = math.inf
        elif structure is env0._collision:  # no obstacles: _measure just measured the same pairs at q_new
            table_self = clearance
        else:
            table_self = np.array([structure.min_distance(qi) for qi in q_new])
        reward = reach_rewards(error, d_obs, collision, env0._reward, table_self)
        if env0._projection is not None:
            reward = reward - penalty  # 0 where the projection left the step alone
        success = error < cfg.success_threshold_m
        terminated = success | collision if cfg.terminate_on_collision else success
        steps = np.empty(n, dtype=np.int64)
        for i, env in enumerate(envs):
            env._q, env._obs64 = q_new[i], obs64[i]
            env._steps += 1
            steps[i] = env._steps
            if collision[i]:
                env._keep_for_replay()
            if env.render_mode == "human":
                env.render()
        truncated = (steps >= cfg.episode_steps) & ~terminated
        infos = {
            "error": error,
            "is_success": success,
            "collision": collision,
            "min_clearance": clearance,
            "shielded": shielded,
        }
        return StepBatch(obs64.astype(np.float32), reward, terminated, truncated, infos)

    def _observe(self, q: np.ndarray, collision: bool | None) -> tuple[np.ndarray, dict[str, Any]]:
        """Observation and info at joint positions ``q``; ``collision=None`` takes it from Coal."""
        self._q = q
        obs64 = self._features(q, self._target)
        self._obs64 = obs64
        clearance = self._collision.min_distance(q)
        error = float(obs64[ERROR_INDEX])
        if collision is None:
            collision = clearance <= 0.0
        info = {
            "error": error,
            "is_success": error < self.config.success_threshold_m,
            "collision": bool(collision),
            "min_clearance": clearance,
            "shielded": False,
        }
        return obs64.astype(np.float32), info

    def _project(self, q: np.ndarray, q_target: np.ndarray) -> tuple[np.ndarray, bool, float]:
        """``projection_m``: the projected joint target, whether it differs from ``q_target``, and the penalty."""
        cfg = self.config
        dq = q_target - q
        bound = cfg.max_delta_rad if cfg.action_mode == "delta" else self._step_limit
        lb, ub = step_bounds(q, dq, self._lower, self._upper, bound)
        assert self._projection is not None
        if self.clearance_layer is not None:
            safe = self.clearance_layer.increment(self._obs64, dq, lb, ub)
        else:
            safe = self._projection(q, dq, lb, ub)
        if safe is dq:
            return q_target, False, 0.0
        change = float(np.linalg.norm(safe - dq))
        return q + safe, change > 0.0, cfg.projection_penalty * change / cfg.max_delta_rad

    def _keep_for_replay(self) -> None:
        """This episode collided: with ``replay_collisions``, keep its scene for a replay (once per episode)."""
        if self.config.replay_collisions and not self._kept:
            self._replay.append((self._start, self._target.copy(), self.obstacles))
            del self._replay[:-REPLAY_SCENES]
            self._kept = True

    def _start_pose(self, rng: np.random.Generator) -> np.ndarray:
        """START_Q, perturbed by up to ``start_noise_rad`` per joint where that leaves the robot clear."""
        q0 = np.array(START_Q, dtype=float)
        noise = self.config.start_noise_rad
        if noise == 0.0:
            return q0
        margin = self._sampler.region.start_clearance
        for _ in range(100):
            q = np.minimum(np.maximum(q0 + rng.uniform(-noise, noise, size=q0.shape), self._lower), self._upper)
            if self._collision.min_distance(q) >= margin:
                return q
        return q0

    # -- rendering --------------------------------------------------------------------------------------------

    def _sync_scene(self, sim: Any) -> None:
        """Put the target marker and the obstacles into ``sim``."""
        sim.set_target(self._target)
        obstacles = self.obstacles
        if obstacles is not self._sim_obstacles:
            sim.set_obstacles(obstacles)
            self._sim_obstacles = obstacles

    def render(self) -> np.ndarray | None:
        """``"rgb_array"``: an image (height, width, 3) uint8; ``"human"``: update the GUI, in real time."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self._sim is None:
            self._sim = self._make_sim(gui=False)
        sim = self._sim
        if self.config.mode == "kinematic":
            sim.reset_joints(self._q)
        self._sync_scene(sim)
        if self.render_mode == "rgb_array":
            return sim.render(*self.render_size)
        wait = self._last_frame_time + self.config.dt_s - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        self._last_frame_time = time.perf_counter()
        return None

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None
        super().close()


class UR5eReachObstacles(UR5eReachEnv):
    """The paper's task with obstacles: three spheres around the target, 19-value observation.

    Takes the arguments of :class:`UR5eReachEnv`; ``n_obstacles`` defaults to 3.
    """

    def __init__(self, render_mode: str | None = None, *, n_obstacles: int = 3, **kwargs: Any) -> None:
        super().__init__(render_mode, n_obstacles=n_obstacles, **kwargs)
