"""The paper's reaching task as Gymnasium environments: ``UR5eReachEnv`` (16 values) and
``UR5eReachObstacles`` (three obstacles, 19 values).

One episode: the arm starts at :data:`ippo_ctrl.scene.sampling.START_Q`, a target is drawn in the paper's
workspace and, with obstacles, three spheres around it (:class:`ippo_ctrl.scene.sampling.SceneSampler`, driven by
the env's seeded ``np_random``). Each step the policy moves the joints; the observation is
:class:`ippo_ctrl.policy.features.Features` at the joint positions the step ends at, the reward
:func:`ippo_ctrl.training.reward.reach_rewards` of the paper (or the authors' variant).

**Settings.** ``UR5eReachEnv(render_mode, render_size=..., **settings)``: every setting is a field of
:class:`ippo_ctrl.training.envs.config.ReachConfig` (an unknown name raises, listing them); the env's
``config`` holds them. ``gymnasium.make(id, **settings)`` takes the same.

**One step, one implementation.** :meth:`UR5eReachEnv.step_batch` steps many envs of the same settings at
once: the action mapping, observation layout, reward and episode ends are computed on arrays for all of
them, and only the joint motion and the distance queries run per env. :meth:`UR5eReachEnv.step` is that step
for a batch of one. :class:`ippo_ctrl.training.envs.vector.BatchedVectorEnv` steps each process's group of
envs this way.

**Time.** One env step lasts ``dt_s = 0.05`` s (a 20 Hz policy). The physics mode integrates it in
``substeps = 4`` PyBullet steps of 12.5 ms; the joints follow a straight joint-space line from where they are
to the step's target, one interpolated set-point per physics step. Measured (random moves, seeded): a move
of up to 0.05 rad per joint ends within 1.3e-5 rad of its target (p95); abrupt reversals at the full 0.1 rad
exceed what the shoulder's 150 N m can do in one step and end up to 0.08 rad short (p95), as a real arm
would. Why 4: one joint turning at the 2 rad/s the actions allow moves the wrist about 2 cm per physics
step (0.025 rad at the arm's 0.85 m reach), under an obstacle's 2.5 cm radius, so contacts are caught while
shallow; 2 steps of 25 ms run ~1.5x faster but double that, and 12 steps of 1/240 s cost 2.5x more and
track abrupt moves worse (the same torque limit over shorter steps). The authors' code ran 100 steps of
1/240 s (0.42 s) per action with a weak position gain, so their joints rarely reached a target within one
step.

**Modes.** ``mode="physics"`` (default) simulates the arm in PyBullet: position-controlled joints with the
model's effort limits as motor forces and its velocity limits as joint velocity clamps; collisions are
PyBullet's contacts (robot-obstacle, robot-table, self). ``mode="kinematic"`` sets the joints to the step's
target directly and never steps PyBullet (it is only loaded to render): kinematics from Pinocchio,
collisions from Coal (:meth:`ippo_ctrl.robot.CollisionModel.min_distance` <= 0 over the same pairs). Both
modes compute the observation the same way, so the same joint positions give the same observation; they
differ only where the physics cannot follow the target (effort limits, contacts).

**Actions.** Six values per step, one per joint, mapped to a joint target [rad] by
:meth:`ippo_ctrl.policy.action.ActionSpec.joint_target` (the Controller's mapping too):

* ``action_mode="delta"`` (default): ``a`` in [-1, 1]^6, the joint increment ``max_delta_rad * a`` from the
  measured joint positions, at most 0.1 rad per step (2 rad/s at 20 Hz, within the UR5e's 3.14 rad/s).
  This is what the authors' training code does (``joint_angles += action``), with a bound that a real arm
  can follow in one step: theirs is +-3.14 rad per step. A normalised action space is also what
  stable-baselines3 and Gaussian policies expect.
* ``action_mode="absolute"``: the paper's reading ("the action layer produces the desired joint angles",
  ``a_max = 3.14``): ``a`` in [-a_max, a_max]^6 is the joint target [rad] itself, reached at the joints'
  speed limit: each step moves at most ``v_max * dt_s`` toward it. This is how the authors' inference
  wrapper used their policy.

Targets are clipped to the joint position limits in both modes. The training devices
(:mod:`ippo_ctrl.training.envs.devices`: ``projection_m``, ``focus_targets``) are off by default.

**Episode end.** ``terminated`` when the error falls below ``success_threshold_m`` (1 mm: the paper's
training termination) or, with ``terminate_on_collision`` (default), on any collision; ``truncated`` after
``episode_steps`` (100) steps. ``info`` holds ``error`` [m], ``is_success``, ``collision``, ``min_clearance``
[m] (the smallest signed distance over every robot-obstacle, robot-table and self pair, from Coal, in both
modes) and ``shielded`` (the step projection, ``projection_m``, changed the step).

``reset(options=...)`` accepts ``{"q": joint positions, "target": xyz, "obstacles": [Sphere, ...]}`` to place
a scene by hand (each key optional; the rest is drawn as usual).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError
from ippo_ctrl.policy.action import ActionSpec
from ippo_ctrl.policy.features import GEOMETRY_VALUES, Features, assemble_rows, observation_size
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q, SceneSampler
from ippo_ctrl.scene.shapes import Sphere
from ippo_ctrl.training.envs.config import MODES, ReachConfig
from ippo_ctrl.training.envs.devices import FOCUS_WORKSPACE, TRAINING_ONLY, FocusTargets, Projection
from ippo_ctrl.training.reward import reach_rewards

__all__ = [
    "FOCUS_WORKSPACE",
    "MODES",
    "RESET_OPTIONS",
    "TRAINING_ONLY",
    "ReachConfig",
    "StepBatch",
    "UR5eReachEnv",
    "UR5eReachObstacles",
    "shared_robot",
]

RESET_OPTIONS = ("q", "target", "obstacles")
_D_OBS_START = observation_size(0)  # the observation's d_obs values start here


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


class _Measured(NamedTuple):
    """The observations of ``n`` envs and what the step's end and its info read from them."""

    obs64: np.ndarray  #: (n, observation size) float64
    error: np.ndarray  #: (n,) [m]
    clearance: np.ndarray  #: (n,) the smallest signed distance over the env's pairs [m]
    collision: np.ndarray  #: (n,) bool


def _measure(envs: Sequence[UR5eReachEnv], q: np.ndarray, contacts: np.ndarray | None) -> _Measured:
    """What ``envs[i]`` observes at joint positions ``q[i]`` [rad], shape (n, nq); ``contacts`` are the
    physics' collisions, (n,) bool (None: Coal's clearance <= 0).

    Row ``i`` of the observations equals ``envs[i].features(q[i], target)`` exactly: the same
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
    return _Measured(obs64, error, clearance, collided)


def _infos(
    measured: _Measured, config: ReachConfig, shielded: np.ndarray | None = None
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Whether each env reached the target, and the step's infos (see the module docstring) as arrays."""
    success = measured.error < config.success_threshold_m
    n = success.shape[0]
    infos = {
        "error": measured.error,
        "is_success": success,
        "collision": measured.collision,
        "min_clearance": measured.clearance,
        "shielded": np.zeros(n, dtype=bool) if shielded is None else shielded,
    }
    return success, infos


class UR5eReachEnv(gym.Env[np.ndarray, np.ndarray]):
    """Reach a target with the UR5e's TCP (the paper's task; no obstacles by default).

    Args:
        render_mode: ``None``, ``"rgb_array"`` (TinyRenderer, headless) or ``"human"`` (PyBullet GUI).
        render_size: Image size (width, height) [pixels] for ``"rgb_array"``.
        settings: Fields of :class:`ReachConfig` (``mode``, ``n_obstacles``, ``action_mode``, ``reward``, ...);
            ``reward`` may be ``"paper"``, ``"authors"``, a :class:`ippo_ctrl.training.reward.RewardConfig`
            or a mapping of its fields. An unknown name raises :class:`ConfigurationError`.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(
        self, render_mode: str | None = None, *, render_size: tuple[int, int] = (480, 360), **settings: Any
    ) -> None:
        if render_mode is not None:
            _validate.known_name(render_mode, self.metadata["render_modes"], "render_mode")
        self.render_mode = render_mode
        self.config = cfg = ReachConfig.from_settings(settings)
        if len(render_size) != 2 or min(render_size) < 1:
            raise ConfigurationError(f"render_size must be (width, height) >= 1 pixel. Got: {render_size!r}")
        self.render_size = (int(render_size[0]), int(render_size[1]))
        self.metadata = {**self.metadata, "render_fps": 1.0 / cfg.dt_s}

        self.robot = shared_robot(cfg.robot)
        limits = self.robot.limits
        self._lower, self._upper, self._velocity = limits.lower.copy(), limits.upper.copy(), limits.velocity.copy()
        #: How an action becomes a joint target (the Controller's mapping).
        self.action_spec = ActionSpec.from_settings(vars(cfg))
        step_limit = float(self._velocity.min()) * cfg.dt_s
        if cfg.action_mode == "delta" and cfg.max_delta_rad > step_limit + 1e-12:
            raise ConfigurationError(
                f"max_delta_rad must be <= the joints' speed limit times dt_s ({step_limit:.4f} rad). "
                f"Got: {cfg.max_delta_rad}"
            )
        self._sampler = SceneSampler(self.robot, n_obstacles=cfg.n_obstacles, q_start=START_Q)
        self._focus = FocusTargets(self.robot, cfg.n_obstacles, cfg.focus_targets) if cfg.focus_targets else None
        # Until the first reset, the obstacles wait far from the robot.
        parked = [Sphere(np.array([10.0, 10.0 + i, 10.0]), self._sampler.region.radius) for i in range(cfg.n_obstacles)]
        self._collision = CollisionModel(self.robot, parked) if cfg.n_obstacles else _shared_structure(cfg.robot)
        self._features = Features(self.robot, self._collision if cfg.n_obstacles else None, cfg.obstacle_features)
        # The reward's table and self clearance term needs those pairs alone (no obstacles).
        self._structure = _shared_structure(cfg.robot) if cfg.reward.w_clearance else None
        self._projection = Projection(cfg, self.robot, self._collision) if cfg.projection_m else None
        #: The layer a policy trained here applies itself (``projection_rows="observation"``), else None.
        self.clearance_layer = self._projection.layer if self._projection is not None else None

        bound = self.action_spec.bound
        self.action_space = spaces.Box(-bound, bound, shape=(self.robot.nq,), dtype=np.float32)
        low, high = _bounds(self.robot, cfg.n_obstacles, cfg.obstacle_features)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

        self._sim: Any = None  # PyBulletSim of the physics mode, or the one that renders the kinematic mode
        self._sim_obstacles: tuple[Sphere, ...] | None = None
        if cfg.mode == "physics" or render_mode == "human":
            self._sim = self._make_sim(gui=render_mode == "human")
        self._last_frame_time = 0.0

        self._q = np.array(START_Q, dtype=float)
        self._target = np.zeros(3)
        self._obs64 = np.zeros(observation_size(cfg.n_obstacles, cfg.obstacle_features))
        self._steps = 0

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
        sampler = self._sampler
        if self._focus is not None and not options:
            sampler = self._focus.pick(sampler, rng)
        scene = sampler.sample(rng)
        target = _validate.vector(options["target"], 3, "options['target']") if "target" in options else scene.target
        obstacles = tuple(options["obstacles"]) if "obstacles" in options else scene.obstacles
        if len(obstacles) != cfg.n_obstacles:
            raise InvalidInputError(f"options['obstacles'] must hold {cfg.n_obstacles} spheres. Got: {len(obstacles)}")
        if cfg.n_obstacles:
            self._collision.set_obstacles(obstacles)
        if "q" in options:
            q0 = self.robot.check_q(options["q"], "options['q']").copy()
        else:
            q0 = np.array(START_Q, dtype=float)

        self._target = target.copy()
        self._steps = 0
        contacts = None  # kinematic: from Coal, in _measure
        if cfg.mode == "physics":
            sim = self._sim
            sim.reset_joints(q0)
            self._sync_scene(sim)
            q0 = sim.joint_positions()
            contacts = np.array([sim.detect_contacts().any])
        measured = _measure((self,), q0[None], contacts)
        self._q, self._obs64 = q0, measured.obs64[0]
        _, infos = _infos(measured, cfg)
        if self.render_mode == "human":
            self.render()
        return self._obs64.astype(np.float32), {key: values[0].item() for key, values in infos.items()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step: :meth:`step_batch` of this env alone."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.robot.nq,):
            raise InvalidInputError(f"action must have shape ({self.robot.nq},). Got: {a.shape}")
        out = self.step_batch((self,), a[None])
        info = {key: values[0].item() for key, values in out.infos.items()}
        return out.obs[0], float(out.reward[0]), bool(out.terminated[0]), bool(out.truncated[0]), info

    @staticmethod
    def step_batch(envs: Sequence[UR5eReachEnv], actions: np.ndarray) -> StepBatch:
        """Step every env of ``envs`` at once, env ``i`` with ``actions[i]``: the action mapping, observation
        layout, reward and episode ends on arrays for all of them; only the joint motion and the distance
        queries run per env. The batched step pays numpy's cost per call once for the group, so it gains
        with the group's size; for one env it costs more than scalar arithmetic would.

        Every env must have the same settings (``config``) and be stepped here, not through wrappers that
        change a step. Episodes that end are not reset here.

        Args:
            envs: Envs of one class with the same settings, each reset.
            actions: Shape (len(envs), 6).
        """
        env0 = envs[0]
        cfg, nq, n = env0.config, env0.robot.nq, len(envs)
        if any(env.config is not cfg for env in envs):  # equal settings are one object (ReachConfig.from_settings)
            raise ConfigurationError("step_batch: every env must have the same settings (config)")
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (n, nq):
            raise InvalidInputError(f"actions must have shape ({n}, {nq}). Got: {a.shape}")
        if not math.isfinite(a.sum()) and not np.isfinite(a).all():  # the sum alone may overflow
            row = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
            where = "" if n == 1 else f" (env {row})"
            raise InvalidInputError(f"action must be finite{where}. Got: {a[row].tolist()}")
        q = np.array([env._q for env in envs])
        q_target = env0.action_spec.joint_target(q, a, env0._lower, env0._upper, env0._velocity)
        shielded = np.zeros(n, dtype=bool)
        penalty = None
        if env0._projection is not None:
            penalty = np.zeros(n)
            for i, env in enumerate(envs):
                assert env._projection is not None
                q_target[i], shielded[i], penalty[i] = env._projection(q[i], q_target[i], env._obs64)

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
        measured = _measure(envs, q_new, contacts)

        structure = env0._structure
        table_self: np.ndarray | float
        if structure is None:
            table_self = math.inf
        elif structure is env0._collision:  # no obstacles: _measure just measured the same pairs at q_new
            table_self = measured.clearance
        else:
            table_self = np.array([structure.min_distance(qi) for qi in q_new])
        d_obs = measured.obs64[:, _D_OBS_START : _D_OBS_START + cfg.n_obstacles]
        reward = reach_rewards(measured.error, d_obs, measured.collision, cfg.reward, table_self)
        if penalty is not None:
            reward = reward - penalty  # 0 where the projection left the step alone
        success, infos = _infos(measured, cfg, shielded)
        terminated = success | measured.collision if cfg.terminate_on_collision else success
        steps = np.empty(n, dtype=np.int64)
        for i, env in enumerate(envs):
            env._q, env._obs64 = q_new[i], measured.obs64[i]
            env._steps += 1
            steps[i] = env._steps
            if env.render_mode == "human":
                env.render()
        truncated = (steps >= cfg.episode_steps) & ~terminated
        return StepBatch(measured.obs64.astype(np.float32), reward, terminated, truncated, infos)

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

    def __init__(self, render_mode: str | None = None, **settings: Any) -> None:
        super().__init__(render_mode, **{"n_obstacles": 3, **settings})
