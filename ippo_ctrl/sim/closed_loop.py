"""The Controller in closed loop with a simulated arm: PyBullet physics at the controller's 2 ms cycle.

One episode (:meth:`ClosedLoop.run`) on one scene (a target and obstacles of any shape, e.g.
:func:`scene_for_seed`, which draws exactly the scene ``gym.make(env_id).reset(seed=seed)`` draws):

1. the simulated arm is reset to the start pose (:data:`ippo_ctrl.scene.sampling.START_Q`), the controller is reset and
   given the target and the obstacles;
2. every control cycle of ``dt = 1 / control_rate_hz`` (2 ms): read the simulated joint state, call
   :meth:`Controller.step` (timed with ``perf_counter`` around that call only), send the commanded joint
   positions to PyBullet's position control, advance the physics by one step of ``dt``; a moving obstacle
   (:class:`ObstacleMotion`) is moved in the simulation and given to the controller, with its velocity,
   before the cycle.

Before the first episode the controller is stepped a few cycles and reset (``warm_up_cycles``): its first
call loads or compiles the safety filter's numba kernels, seconds that are not a control cycle's latency.

**Tracking.** The motors are PyBullet's ``POSITION_CONTROL`` with the model's effort limits as forces and
gains of 1 (:class:`ippo_ctrl.sim.SimConfig`): each asks for the velocity that lands on the command in one
physics step, as a stiff servo interface would (UR's ``servoj`` with a short lookahead), unless an effort limit
or a contact holds it back. The measured positions stay within ~1e-6 rad of the command (the controller
accepts ``tracking_tolerance_rad = 0.05``); every episode records the largest gap. Sending the commanded
velocity as PyBullet's ``targetVelocity`` as well (``velocity_feedforward=True``) makes each joint land
``qd dt`` past the command (PyBullet adds it on top of the position term), ~1.5e-3 rad at 0.8 rad/s, so it is
off by default.

**What is recorded**, per cycle, at the end of the cycle (after the physics step): the measured joint
positions and speeds, the TCP position (Pinocchio forward kinematics at the measured positions; the URDF is
the one PyBullet loads) and its error to the target, the controller's ``diagnostics.min_clearance_m`` (Coal, at
the command), PyBullet's own closest distances robot-obstacle and robot-table (``getClosestPoints``, an
independent check) and its contacts (robot-obstacle, robot-table, self), the tracking gap, the step latency
and the status. An episode succeeds at a threshold when the error falls below it at some cycle with no contact
at or before that cycle (the evaluation protocol's rule, :mod:`ippo_ctrl.training.rl.evaluate`).

With ``record`` (a :class:`~ippo_ctrl.view.record.Recorder`) an episode also goes to an MCAP file, the row above
included (``/sim``): :mod:`ippo_ctrl.view.replay` rebuilds the :class:`Trace` from it. With ``view`` (a
:class:`~ippo_ctrl.view.live.LiveView`) the episode runs in real time (each cycle waits for its time on the wall
clock) and shows in the browser; a target or an obstacle dragged there reaches the controller and the simulation
before the next cycle (the trace's error stays measured to the scene's target).

Only :mod:`ippo_ctrl.sim` imports pybullet; this module uses it through :class:`~ippo_ctrl.sim.PyBulletSim`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import pinocchio as pin

from ippo_ctrl.control import Controller, JointCommand, RobotState
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.motion import ObstacleMotion
from ippo_ctrl.scene.sampling import START_Q, Scene, SceneSampler
from ippo_ctrl.scene.shapes import Obstacle
from ippo_ctrl.sim import PyBulletSim, SimConfig
from ippo_ctrl.sim.episode_record import episode_info, sim_row

if TYPE_CHECKING:
    from ippo_ctrl.view.live import LiveView
    from ippo_ctrl.view.record import Recorder

#: Success thresholds of the closed-loop reports [mm]: the hybrid mode's 2 mm and the paper's 50 mm.
THRESHOLDS_MM = (2.0, 50.0)


@dataclass(frozen=True)
class ClosedLoopConfig:
    """How to run an episode.

    Attributes:
        duration_s: Episode length [s]; 5 s is the env's 100 policy steps of 50 ms.
        thresholds_mm: Success thresholds [mm] reported per episode.
        velocity_feedforward: Also send the commanded velocity as PyBullet's ``targetVelocity`` (see the
            module docstring: it makes the joints lead the command by ``qd dt``).
        clearance_range_m: Range of PyBullet's closest-point query [m]; farther pairs are reported as ``inf``.
        solver_iterations: PyBullet constraint-solver iterations per physics step.
        warm_up_cycles: Before the first episode, step the controller this many cycles on the first scene
            (an ideal robot, nothing recorded) and reset it, as a deployment would before closing the loop:
            the first call compiles the safety filter's kernels (seconds). :attr:`ClosedLoop.first_step_s`
            keeps how long that first call took. 0 leaves it to the first episode's latencies.
    """

    duration_s: float = 5.0
    thresholds_mm: tuple[float, ...] = THRESHOLDS_MM
    velocity_feedforward: bool = False
    clearance_range_m: float = 0.1
    solver_iterations: int = 50
    warm_up_cycles: int = 10

    def __post_init__(self) -> None:
        if not (isinstance(self.duration_s, int | float) and math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigurationError(
                f"ClosedLoopConfig.duration_s must be a finite number > 0. Got: {self.duration_s!r}"
            )
        if not self.thresholds_mm or not all(math.isfinite(t) and t > 0 for t in self.thresholds_mm):
            raise ConfigurationError(
                f"ClosedLoopConfig.thresholds_mm must be positive numbers. Got: {self.thresholds_mm!r}"
            )
        if not (math.isfinite(self.clearance_range_m) and self.clearance_range_m > 0):
            raise ConfigurationError(
                f"ClosedLoopConfig.clearance_range_m must be a finite number > 0. Got: {self.clearance_range_m!r}"
            )
        if not (isinstance(self.warm_up_cycles, int) and self.warm_up_cycles >= 0):
            raise ConfigurationError(
                f"ClosedLoopConfig.warm_up_cycles must be an int >= 0. Got: {self.warm_up_cycles!r}"
            )


def scene_for_seed(seed: int, robot: RobotModel, n_obstacles: int = 3) -> Scene:
    """The scene ``UR5eReachObstacles.reset(seed=seed)`` draws for ``robot`` (the env's sampler, seeded alike:
    Gymnasium seeds ``np_random`` with ``PCG64(SeedSequence(seed))``, which is ``default_rng(seed)``)."""
    return SceneSampler(robot, n_obstacles=n_obstacles, q_start=START_Q).sample(np.random.default_rng(seed))


@dataclass(frozen=True, eq=False)
class Trace:
    """Per-cycle record of an episode (row ``k``: the end of cycle ``k``, after its physics step); ``n`` rows.

    Attributes:
        t_s: Time [s], (n,): ``(k + 1) dt``.
        q, qd: Measured joint positions [rad] and velocities [rad/s], (n, nq).
        q_cmd: Commanded joint positions [rad], (n, nq).
        tcp_m: TCP position [m] at the measured positions, (n, 3).
        error_m: TCP distance to the target [m], (n,).
        clearance_m: The controller's ``diagnostics.min_clearance_m`` [m] (Coal, every pair), (n,).
        sim_obstacle_clearance_m, sim_table_clearance_m: PyBullet's closest distances [m] robot-obstacle
            and robot-table, ``inf`` beyond ``clearance_range_m``, (n,).
        contact: PyBullet reports a robot contact (obstacle, table or self), (n,).
        tracking_gap_rad: ``max |q - q_cmd|`` over the joints [rad], (n,).
        latency_s: Time of ``Controller.step`` [s], (n,).
        status: The command's status, (n,).
        obstacle_centers: Obstacle centres [m] (a half-space's: its boundary's point nearest the origin),
            (n, n_obstacles, 3).
    """

    t_s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_cmd: np.ndarray
    tcp_m: np.ndarray
    error_m: np.ndarray
    clearance_m: np.ndarray
    sim_obstacle_clearance_m: np.ndarray
    sim_table_clearance_m: np.ndarray
    contact: np.ndarray
    tracking_gap_rad: np.ndarray
    latency_s: np.ndarray
    status: np.ndarray
    obstacle_centers: np.ndarray


class TraceRecorder:
    """Fills a :class:`Trace` one control cycle at a time (what every simulated closed loop logs).

    The simulator-specific columns (``sim_obstacle_clearance_m``, ``sim_table_clearance_m``, ``contact``) start
    as "not measured" (``inf``, ``False``); a loop whose simulator measures them writes their rows directly.

    Args:
        cycles: Rows of the trace.
        nq: Joints.
        target: The TCP target [m], (3,): the error is measured against it.
        n_obstacles: Obstacles whose centres are logged every cycle.
    """

    def __init__(self, cycles: int, nq: int, target: np.ndarray, n_obstacles: int) -> None:
        n = cycles
        self.target = np.asarray(target, dtype=float)
        self.q, self.qd, self.q_cmd = np.zeros((n, nq)), np.zeros((n, nq)), np.zeros((n, nq))
        self.tcp_m, self.error_m, self.clearance_m = np.zeros((n, 3)), np.zeros(n), np.zeros(n)
        self.sim_obstacle_clearance_m, self.sim_table_clearance_m = np.full(n, math.inf), np.full(n, math.inf)
        self.contact = np.zeros(n, dtype=bool)
        self.tracking_gap_rad, self.latency_s = np.zeros(n), np.zeros(n)
        self.obstacle_centers = np.zeros((n, n_obstacles, 3))
        self.status: list[str] = []
        #: The first non-empty ``diagnostics.reason`` of a command ('' while there is none).
        self.stop_reason = ""

    def record(
        self,
        k: int,
        q: np.ndarray,
        qd: np.ndarray,
        command: JointCommand,
        tcp_m: np.ndarray,
        latency_s: float,
        obstacles: Sequence[Obstacle],
    ) -> None:
        """Row ``k``: the measured state after cycle ``k``, its command, the TCP [m] at ``q`` and the step time."""
        self.q[k], self.qd[k], self.q_cmd[k], self.tcp_m[k] = q, qd, command.q, tcp_m
        self.error_m[k] = float(np.linalg.norm(tcp_m - self.target))
        self.clearance_m[k] = command.diagnostics.min_clearance_m
        self.tracking_gap_rad[k] = float(np.max(np.abs(q - command.q)))
        self.latency_s[k] = latency_s
        for i, obstacle in enumerate(obstacles):
            self.obstacle_centers[k, i] = obstacle.center
        self.status.append(command.status)
        if command.diagnostics.reason and not self.stop_reason:
            self.stop_reason = command.diagnostics.reason

    def trace(self, dt_s: float) -> Trace:
        """The recorded :class:`Trace` (cycle ``k`` ends at ``(k + 1) dt_s``)."""
        n = self.error_m.size
        return Trace(
            t_s=dt_s * np.arange(1, n + 1),
            q=self.q,
            qd=self.qd,
            q_cmd=self.q_cmd,
            tcp_m=self.tcp_m,
            error_m=self.error_m,
            clearance_m=self.clearance_m,
            sim_obstacle_clearance_m=self.sim_obstacle_clearance_m,
            sim_table_clearance_m=self.sim_table_clearance_m,
            contact=self.contact,
            tracking_gap_rad=self.tracking_gap_rad,
            latency_s=self.latency_s,
            status=np.array(self.status),
            obstacle_centers=self.obstacle_centers,
        )


def first_success(error_m: np.ndarray, contact: np.ndarray, threshold_m: float) -> int | None:
    """The first cycle whose error is below ``threshold_m`` [m] with no contact at or before it, else ``None``."""
    hits = np.flatnonzero(np.asarray(error_m) < threshold_m)
    if hits.size == 0:
        return None
    first = int(hits[0])
    return None if bool(np.any(np.asarray(contact)[: first + 1])) else first


def _finite(value: float) -> float | None:
    """``value`` for JSON: ``None`` when it is not finite."""
    return float(value) if math.isfinite(value) else None


@dataclass(frozen=True, eq=False)
class EpisodeResult:
    """The summary of one episode (and its :class:`Trace`).

    Attributes:
        seed: The scene's seed (``None`` for a hand-made scene).
        mode: The controller's mode (``"policy"`` or ``"hybrid"``).
        moving: Whether an obstacle moved.
        duration_s: Simulated time [s].
        success: Threshold [mm] -> reached it with no contact before.
        reach_time_s: Threshold [mm] -> time of that first success [s] (``None`` if never).
        final_error_m, min_error_m: TCP error [m] at the end, and its smallest value.
        min_clearance_m: Smallest ``diagnostics.min_clearance_m`` [m] (the controller's, Coal).
        sim_min_obstacle_clearance_m, sim_min_table_clearance_m: Smallest PyBullet distance [m] (``inf``
            when never within ``clearance_range_m``).
        contact: Whether PyBullet reported any robot contact; ``contact_cycles`` how many cycles did.
        statuses: Status -> cycles.
        stop_reason: The controller's first stop reason ('' if it never stopped).
        latency_us: ``median``, ``p99`` and ``max`` of ``Controller.step`` [us].
        max_tracking_gap_rad: Largest ``|q - q_cmd|`` [rad]; ``tracking_ok`` whether it stayed within the
            controller's ``tracking_tolerance_rad``.
        max_joint_speed_rad_s: Largest measured joint speed [rad/s].
        wall_s: Wall time of the episode [s].
        trace: The per-cycle record.
        frames: RGB images (height, width, 3) uint8 taken during the episode (``frames_every``), if any.
    """

    seed: int | None
    mode: str
    moving: bool
    duration_s: float
    success: dict[float, bool]
    reach_time_s: dict[float, float | None]
    final_error_m: float
    min_error_m: float
    min_clearance_m: float
    sim_min_obstacle_clearance_m: float
    sim_min_table_clearance_m: float
    contact: bool
    contact_cycles: int
    statuses: dict[str, int]
    stop_reason: str
    latency_us: dict[str, float]
    max_tracking_gap_rad: float
    tracking_ok: bool
    max_joint_speed_rad_s: float
    wall_s: float
    trace: Trace = field(repr=False)
    frames: tuple[np.ndarray, ...] = field(default=(), repr=False)

    def to_dict(self) -> dict[str, Any]:
        """The summary as JSON-ready values (lengths in [mm], no trace); non-finite values become ``None``."""
        return {
            "seed": self.seed,
            "mode": self.mode,
            "moving_obstacle": self.moving,
            "duration_s": self.duration_s,
            "success": {f"{t:g}mm": ok for t, ok in self.success.items()},
            "reach_time_s": {f"{t:g}mm": v for t, v in self.reach_time_s.items()},
            "final_error_mm": 1e3 * self.final_error_m,
            "min_error_mm": 1e3 * self.min_error_m,
            "min_clearance_mm": _finite(1e3 * self.min_clearance_m),
            "sim_min_obstacle_clearance_mm": _finite(1e3 * self.sim_min_obstacle_clearance_m),
            "sim_min_table_clearance_mm": _finite(1e3 * self.sim_min_table_clearance_m),
            "contact": self.contact,
            "contact_cycles": self.contact_cycles,
            "statuses": dict(self.statuses),
            "stop_reason": self.stop_reason,
            "latency_us": dict(self.latency_us),
            "max_tracking_gap_rad": self.max_tracking_gap_rad,
            "tracking_ok": self.tracking_ok,
            "max_joint_speed_rad_s": self.max_joint_speed_rad_s,
            "wall_s": self.wall_s,
        }


def latency_percentiles(latency_s: np.ndarray) -> dict[str, float]:
    """``median``, ``p99`` and ``max`` [us] of step times given in [s]."""
    us = np.asarray(latency_s) * 1e6
    if us.size == 0:
        return {"median": math.nan, "p99": math.nan, "max": math.nan}
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def summarize(
    trace: Trace,
    thresholds_mm: Sequence[float],
    tolerance_rad: float,
    seed: int | None = None,
    mode: str = "",
    moving: bool = False,
    stop_reason: str = "",
    wall_s: float = math.nan,
) -> EpisodeResult:
    """An :class:`EpisodeResult` computed from ``trace`` alone (so the numbers can be checked against it)."""
    success, reach = {}, {}
    for tau_mm in thresholds_mm:
        first = first_success(trace.error_m, trace.contact, tau_mm / 1000.0)
        success[float(tau_mm)] = first is not None
        reach[float(tau_mm)] = None if first is None else float(trace.t_s[first])
    finite = trace.clearance_m[np.isfinite(trace.clearance_m)]
    gap = float(trace.tracking_gap_rad.max()) if trace.t_s.size else 0.0
    return EpisodeResult(
        seed=seed,
        mode=mode,
        moving=moving,
        duration_s=float(trace.t_s[-1]) if trace.t_s.size else 0.0,
        success=success,
        reach_time_s=reach,
        final_error_m=float(trace.error_m[-1]),
        min_error_m=float(trace.error_m.min()),
        min_clearance_m=float(finite.min()) if finite.size else math.inf,
        sim_min_obstacle_clearance_m=float(trace.sim_obstacle_clearance_m.min()),
        sim_min_table_clearance_m=float(trace.sim_table_clearance_m.min()),
        contact=bool(trace.contact.any()),
        contact_cycles=int(trace.contact.sum()),
        statuses=dict(Counter(trace.status.tolist())),
        stop_reason=stop_reason,
        latency_us=latency_percentiles(trace.latency_s),
        max_tracking_gap_rad=gap,
        tracking_ok=gap <= tolerance_rad,
        max_joint_speed_rad_s=float(np.abs(trace.qd).max()),
        wall_s=wall_s,
        trace=trace,
    )


_Loop = TypeVar("_Loop", bound="SimLoop")


class SimLoop:
    """What a closed loop against any simulator shares: the controller, the episode settings, the episode
    length, the warm-up before the first episode and the context manager. Subclasses set ``self.sim`` (with a
    ``close()``) and implement ``run``.

    Args:
        controller: The controller; its robot model is the one the simulation is built from.
        config: See :class:`ClosedLoopConfig`.
    """

    sim: Any

    def __init__(self, controller: Controller, config: ClosedLoopConfig | None = None) -> None:
        self.controller = controller
        self.config = config = ClosedLoopConfig() if config is None else config
        if not isinstance(config, ClosedLoopConfig):
            raise ConfigurationError(f"config must be a ClosedLoopConfig. Got: {type(config).__name__}")
        self.robot = controller.robot
        self.dt_s = controller.dt_s
        #: Time of the controller's first ``step`` in the warm-up [s] (``nan`` before it ran, or without one).
        self.first_step_s = math.nan
        self.warm_up_s = math.nan  # Controller.warm_up before the first episode [s]
        self._warm = config.warm_up_cycles == 0

    @property
    def cycles(self) -> int:
        """Control cycles per episode: ``duration_s / dt`` rounded."""
        return max(1, round(self.config.duration_s / self.dt_s))

    def _warm_up(self, scene: Scene, q_start: np.ndarray) -> None:
        """:meth:`Controller.warm_up`, then ``warm_up_cycles`` cycles on ``scene`` with an ideal robot, then reset."""
        ctrl = self.controller
        self.warm_up_s = ctrl.warm_up()
        ctrl.reset()
        ctrl.set_target(scene.target)
        ctrl.set_obstacles(scene.obstacles)
        q, qd = q_start.copy(), np.zeros(self.robot.nq)
        for k in range(self.config.warm_up_cycles):
            started = time.perf_counter()
            cmd = ctrl.step(RobotState(q, qd, k * self.dt_s))
            if k == 0:
                self.first_step_s = time.perf_counter() - started
            q, qd = cmd.q, cmd.qd
        ctrl.reset()
        self._warm = True

    def close(self) -> None:
        """Release the simulation (idempotent)."""
        self.sim.close()

    def __enter__(self: _Loop) -> _Loop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ClosedLoop(SimLoop):
    """Runs a :class:`Controller` against a PyBullet arm, one physics step per control cycle.

    Args:
        controller: The controller; its robot model is the URDF the simulation loads.
        config: See :class:`ClosedLoopConfig`.

    Owns one PyBullet client (headless); :meth:`close` or the context manager disconnects it.
    """

    def __init__(self, controller: Controller, config: ClosedLoopConfig | None = None) -> None:
        super().__init__(controller, config)
        robot = self.robot
        self.sim = PyBulletSim(
            robot, config=SimConfig(time_step_s=self.dt_s, solver_iterations=self.config.solver_iterations)
        )
        # Forward kinematics of the measured state in Data of its own: the controller's stays untouched.
        self._data = robot.model.createData()
        self._tcp_id = robot.model.getFrameId(robot.tcp_frame)

    def _watched(self, view: LiveView, t_s: float, state: RobotState, cmd: JointCommand) -> None:
        """Show the cycle in ``view``; what was dragged there moves in the simulation too."""
        ctrl, sim = self.controller, self.sim
        target = ctrl.target
        if view.cycle(t_s, state, cmd):
            sim.set_obstacles(ctrl.collision.obstacles)
        moved = ctrl.target
        if moved is not None and (target is None or not np.array_equal(moved, target)):
            sim.set_target(moved)

    def _tcp(self, q: np.ndarray) -> np.ndarray:
        pin.forwardKinematics(self.robot.model, self._data, q)
        return pin.updateFramePlacement(self.robot.model, self._data, self._tcp_id).translation.copy()

    def run(
        self,
        scene: Scene,
        motion: ObstacleMotion | None = None,
        seed: int | None = None,
        q_start: Sequence[float] = START_Q,
        frames_every: int = 0,
        frame_size: tuple[int, int] = (320, 240),
        camera: Mapping[str, Any] | None = None,
        record: Recorder | None = None,
        view: LiveView | None = None,
    ) -> EpisodeResult:
        """One episode on ``scene`` from ``q_start`` [rad]; ``motion`` moves one of its obstacles.

        With ``frames_every = n > 0`` an RGB image (TinyRenderer, ``frame_size`` (width, height) [pixels]) is
        taken every ``n`` cycles into ``EpisodeResult.frames``; ``camera`` holds
        :meth:`~ippo_ctrl.sim.PyBulletSim.render`'s view arguments (default: 1.6 m away, yaw 45 deg, pitch -30
        deg, looking at the point halfway from the base to the target, 0.15 m higher). ``record`` writes the
        episode into a recorder, ``view`` shows it live, in real time (see the module docs).
        """
        ctrl, sim, cfg, dt = self.controller, self.sim, self.config, self.dt_s
        if motion is not None and not 0 <= motion.index < len(scene.obstacles):
            raise ConfigurationError(
                f"motion.index must name one of the scene's {len(scene.obstacles)} obstacles. Got: {motion.index}"
            )
        n, nq, n_obs = self.cycles, self.robot.nq, len(scene.obstacles)
        q0 = self.robot.check_q(np.asarray(q_start, dtype=float), "q_start")
        if not self._warm:
            self._warm_up(scene, q0)
        obstacles = scene.obstacles if motion is None else motion.obstacles_at(scene.obstacles, 0.0)
        ctrl.reset()
        ctrl.set_target(scene.target)
        ctrl.set_obstacles(obstacles)
        sim.set_target(scene.target)
        sim.set_obstacles(obstacles)
        sim.reset_joints(q0)
        start_contact = sim.detect_contacts().any
        if record is not None:
            info = episode_info(ctrl, scene, n, cfg.thresholds_mm, seed, motion is not None, start_contact)
            record.begin("episode", info)
        if view is not None:
            view.begin(ctrl)

        log = TraceRecorder(n, nq, scene.target, n_obs)
        frames: list[np.ndarray] = []
        feedforward, reach = cfg.velocity_feedforward, cfg.clearance_range_m
        look_at = (0.5 * scene.target + np.array([0.0, 0.0, 0.15])).tolist()
        shot = {"target": look_at, "distance": 1.6, "yaw_deg": 45.0, "pitch_deg": -30.0, **(camera or {})}
        wall = time.perf_counter()
        q, qd = sim.joint_states()
        for k in range(n):
            if motion is not None and k > 0:
                obstacles = motion.obstacles_at(scene.obstacles, k * dt)
                ctrl.set_obstacles(obstacles)
                sim.set_obstacles(obstacles)
            if view is not None:
                time.sleep(max(0.0, wall + k * dt - time.perf_counter()))  # real time while a view watches
            started = time.perf_counter()
            state = RobotState(q, qd, k * dt)
            cmd = ctrl.step(state)
            latency = time.perf_counter() - started
            sim.set_joint_targets(cmd.q, cmd.qd if feedforward else None)
            sim.step()
            q, qd = sim.joint_states()
            log.record(k, q, qd, cmd, self._tcp(q), latency, obstacles)
            distances = sim.clearances(reach)
            log.sim_obstacle_clearance_m[k], log.sim_table_clearance_m[k] = distances.obstacle, distances.table
            log.contact[k] = sim.contacts().any
            if record is not None:
                timing = (math.nan, math.nan, latency, False)
                record.cycle(k, k * dt, state, cmd, timing, scene.target, obstacles, sim=sim_row(log, k, q, qd))
            if view is not None:
                self._watched(view, k * dt, state, cmd)
                obstacles = ctrl.collision.obstacles  # dragged in the browser: the simulation follows
            if frames_every > 0 and k % frames_every == 0:
                frames.append(sim.render(*frame_size, **shot))
        if start_contact:
            log.contact[0] = True
        result = summarize(
            log.trace(dt),
            cfg.thresholds_mm,
            ctrl.config.tracking_tolerance_rad,
            seed=seed,
            mode=ctrl.config.mode,
            moving=motion is not None,
            stop_reason=log.stop_reason,
            wall_s=time.perf_counter() - wall,
        )
        if record is not None:
            record.end({"result": result.to_dict()})
        if view is not None:
            view.end(f"episode ended (seed {seed}): {'stopped: ' + log.stop_reason if log.stop_reason else 'done'}")
        return dataclasses.replace(result, frames=tuple(frames)) if frames else result
