"""The Controller: a learned policy proposes, the model disposes (one 2 ms control cycle per ``step``).

One cycle of :meth:`Controller.step`, in order:

1. **Input checks.** The measured :class:`RobotState` must be finite, of shape (nq,), and within
   ``tracking_tolerance_rad`` of the last command; the target must lie outside every obstacle's clearance.
   A failure starts a controlled stop with the reason in ``diagnostics.reason``.
2. **Policy** (at the rate it was trained at, 1 / ``spec.action.dt_s``: 20 Hz for the shipped policies): the
   observation from :class:`~ippo_ctrl.policy.features.Features` at a recent command, laid out by the policy's
   :class:`~ippo_ctrl.policy.spec.ObservationSpec` (nearest obstacles first, empty slots padded), the
   deterministic action, and its joint target by the policy's :class:`~ippo_ctrl.policy.action.ActionSpec`,
   the mapping the training env uses (``"delta"``: ``q + max_delta_rad a``; ``"absolute"``: ``a`` approached
   at the speed limit; clipped to the joint range less ``position_margin_rad``). A policy with a clearance
   layer (``ur5e_reach_obstacles``) gets the layer's obstacle rows, which its observation gives; the table and
   self pairs, which the layer would query again, are the safety filter's (step 4). A query's work is spread
   over the ``QUERY_STAGES`` cycles before its target takes effect, one piece at the end of each (the
   observation at that cycle's command, the network, the layer), so that no cycle carries all of it; the
   action is a step from the joint positions it observed. The first query of a reach (after
   :meth:`~Controller.set_target` moves the target by more than ``hybrid_radius_m``, :meth:`~Controller.reset`
   or :meth:`~Controller.resume`) runs whole in its cycle, as does every query when the policy runs at
   ``QUERY_STAGES`` cycles or fewer.
3. **Smoothing**: one Ruckig cycle toward that target (:class:`~ippo_ctrl.control.smoothing.Smoother`), jerk-limited.
   In ``"hybrid"`` mode, within ``hybrid_radius_m`` of the target (with hysteresis), and for the rest of the
   reach once the policy has stalled (the TCP no ``stall_progress_m`` closer in ``stall_s``), a model-based
   task term leads instead: the damped-least-squares joint velocity for the TCP velocity ``k (p_t - p_e)``,
   reached through Ruckig's velocity interface (so it is jerk-limited before the filter sees it). ``"model"``
   mode has no policy: the task term leads the whole reach. ``"shield"`` mode (:class:`~ippo_ctrl.control.Shield`)
   has neither policy nor target: Ruckig follows the caller's own joint command.
4. **Safety filter**: the smoothed velocity is the QP's reference (:class:`~ippo_ctrl.safety.SafetyFilter`);
   unchanged when it is already safe, else the closest safe velocity. When the task term leads and its
   velocity is not safe, the task itself joins the QP's objective (``task_weight``), so that the joints the
   TCP position leaves free can carry the TCP around the constraint that blocks the direct way.
5. **Final guard**: the outgoing command is checked against every limit (position, velocity, acceleration,
   jerk from the previous command) and every clearance; a failure brakes.

The controlled stop is Ruckig braking to rest at the acceleration and jerk limits; at rest the status is
``"stopped"`` until :meth:`Controller.resume` (or :meth:`Controller.reset`). The controller integrates its own
command (``q, qd, qdd``); the measured state is checked against it, not fed back, as ``servoj`` expects.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from ippo_ctrl import _validate
from ippo_ctrl.control.checks import speed_problem, target_problem, time_problem
from ippo_ctrl.control.config import MODELESS, ControllerConfig
from ippo_ctrl.control.smoothing import Smoother
from ippo_ctrl.control.task import PoseTarget, make_target, task_term, task_velocity
from ippo_ctrl.control.types import Diagnostics, JointCommand, RobotState
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError, IppoCtrlError
from ippo_ctrl.policy.action import ActionSpec
from ippo_ctrl.policy.clearance import ClearanceLayer
from ippo_ctrl.policy.features import Features
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.policy.spec import REMEDY, ObservationSpec, check_match
from ippo_ctrl.robot.cloud import warm_up as warm_up_clouds
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import JointLimits, RobotModel
from ippo_ctrl.safety import MotionState, SafetyFilter
from ippo_ctrl.safety._kernels import advance, advance_jerk, within_limits
from ippo_ctrl.scene.shapes import Obstacle, Sphere, check_obstacles
from ippo_ctrl.scene.tracking import VelocityTracker

#: Relative slack of the final guard's limit checks (floating-point rounding only).
GUARD_RTOL = 1e-9
#: In hybrid mode the task term, once leading, hands back to the policy beyond this many hybrid radii.
HYBRID_EXIT_FACTOR = 2.0
#: Cycles a policy query is spread over (observation, network, clearance layer), ending in the cycle before
#: its target takes effect.
QUERY_STAGES = 3


def _next(cmd: MotionState, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(q, qd, qdd)`` of the cycle that runs at the velocity ``x`` [rad/s] from the command ``cmd``."""
    q, qdd = advance(cmd.q, cmd.qd, x, dt)
    return q, x, qdd


class Controller:
    """A policy behind the safety filter and the smoother.

    Args:
        policy: The deployable policy (:class:`~ippo_ctrl.policy.policy.Policy`), any, even a random one; ``None``
            with ``mode="model"`` (or ``"shield"``), which then needs ``robot``.
        robot: The kinematic model; default: the robot the policy was trained on (``spec.observation.robot``),
            whose TCP is the end-effector of the policy's observation.
        config: See :class:`ControllerConfig`; inconsistent settings raise :class:`ConfigurationError` here.
        allow_mismatch: Run the policy on a robot or TCP other than its own with a warning, instead of
            raising :class:`~ippo_ctrl.policy.spec.PolicyMismatchError`.

    Raises at construction, never in :meth:`step`: bad input there becomes a controlled stop. The one
    exception is the very first :meth:`step`, which raises :class:`InvalidInputError` on a non-finite or
    wrongly shaped state because there is no motion yet to stop.
    """

    def __init__(
        self,
        policy: Policy | None,
        robot: RobotModel | None = None,
        config: ControllerConfig | None = None,
        *,
        allow_mismatch: bool = False,
    ) -> None:
        self.config = config = ControllerConfig() if config is None else config
        if not isinstance(config, ControllerConfig):
            raise ConfigurationError(f"config must be a ControllerConfig. Got: {type(config).__name__}")
        if (policy is None) != (config.mode in MODELESS):
            raise ConfigurationError(
                f"mode {config.mode!r} runs without a policy: Controller(None, robot, config)"
                if policy is not None
                else f"mode {config.mode!r} needs a policy; without one use ControllerConfig(mode='model')"
            )
        if robot is None:
            if policy is None:
                raise ConfigurationError("a Controller without a policy needs its robot: Controller(None, robot)")
            robot = RobotModel.from_name(policy.spec.observation.robot)
        self.robot = robot
        self.policy = policy

        base = robot.limits
        self.limits = JointLimits(
            lower=base.lower.copy(),
            upper=base.upper.copy(),
            velocity=base.velocity * config.velocity_scale,
            acceleration=base.acceleration * config.acceleration_scale,
            jerk=base.jerk * config.jerk_scale,
            effort=base.effort.copy(),
        )
        self.dt_s = 1.0 / config.control_rate_hz
        margin = config.safety.position_margin_rad
        #: The joint range commands keep [rad]: the limits less ``safety.position_margin_rad``.
        self.q_low, self.q_high = self.limits.lower + margin, self.limits.upper - margin
        self.collision = CollisionModel(robot)
        self.safety_filter = SafetyFilter(robot, self.collision, self.limits, config.safety)
        self.smoother = Smoother(self.limits, self.dt_s)
        # The final guard's limits with their rounding slack, precomputed for the hot path.
        tol = 1 + GUARD_RTOL
        self._guard_v, self._guard_a = self.limits.velocity * tol, self.limits.acceleration * tol
        self._guard_j = self.limits.jerk * self.dt_s * tol + 1e-12
        self._pose_target: PoseTarget | None = None
        self._target_tracker = VelocityTracker()
        self._obstacle_tracker = VelocityTracker()
        self._need = {kind: getattr(config.safety, f"{kind}_clearance_m") for kind in ("obstacle", "table", "self")}
        #: The policy's observation (its spec, ``config.far_distance_m`` for empty slots if set), the mapping of
        #: its action to a joint target, its clearance layer as the controller applies it (the obstacles' rows
        #: alone, which the observation gives: the table and self pairs are the safety filter's, kept every
        #: cycle), its features and the control cycles per query; ``None`` (1) without a policy.
        self.observation_spec: ObservationSpec | None = None
        self.action_spec: ActionSpec | None = None
        self.clearance_layer: ClearanceLayer | None = None
        self.features: Features | None = None
        self.policy_period = 1
        self._scene_issue = self._scene_problem()
        self.reset()
        if policy is not None:
            self._take_policy(policy, allow_mismatch)

    def _take_policy(self, policy: Policy, allow_mismatch: bool) -> None:
        """Check ``policy`` against the robot and the rates, and set up its observation, action and query."""
        robot, config, spec = self.robot, self.config, policy.spec.observation
        # A shipped robot's URDF is named after it (RobotModel.from_name).
        ours = dataclasses.replace(spec, robot=robot.urdf_path.stem, tcp_frame=robot.tcp_frame)
        check_match(spec.differences(ours), "the Controller's robot", REMEDY, allow_mismatch)
        if policy.action_size != robot.nq:
            raise ConfigurationError(
                f"policy action_size must be {robot.nq} (one per joint). Got: {policy.action_size}"
            )
        far = config.far_distance_m
        self.observation_spec = spec if far is None else dataclasses.replace(spec, far_distance_m=far)
        self.action_spec = policy.spec.action
        layer = policy.clearance_layer
        self.clearance_layer = None if layer is None else dataclasses.replace(layer, robot="")
        policy_rate = config.policy_rate_hz if config.policy_rate_hz is not None else 1.0 / self.action_spec.dt_s
        ratio = config.control_rate_hz / policy_rate
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            rates = f"{config.control_rate_hz} / {policy_rate}"
            raise ConfigurationError(f"control_rate_hz / policy_rate_hz must be a whole number. Got: {rates}")
        self.policy_period = round(ratio)
        self.features = Features(robot, self.collision if spec.n_obstacles else None, spec.obstacle_features)
        # The policy checks that an observation describes its robot's TCP (forward kinematics); here, once,
        # on one of this controller's, so that its first query runs the network alone.
        q0 = np.clip(robot.home, self.limits.lower, self.limits.upper)
        policy.check_observation(self._observation(q0, robot.tcp_position(q0)), allow_mismatch)

    @classmethod
    def from_pretrained(
        cls,
        name: str,
        robot: RobotModel | None = None,
        config: ControllerConfig | None = None,
        *,
        allow_mismatch: bool = False,
    ) -> Controller:
        """A controller around a policy shipped in ``policies/<name>/`` (``ur5e_reach``, ``ur5e_reach_obstacles``)."""
        return cls(Policy.from_pretrained(name), robot, config, allow_mismatch=allow_mismatch)

    # -- scene -----------------------------------------------------------------------------------------------

    @property
    def target(self) -> np.ndarray | None:
        """The target [m] in the base frame, or ``None`` before :meth:`set_target`."""
        return None if self._pose_target is None else self._pose_target.position.copy()

    @property
    def target_pose(self) -> PoseTarget | None:
        """The whole target (position, velocity, orientation or ``None``, per-axis tolerances), or ``None``."""
        return self._pose_target

    def set_target(
        self,
        xyz: object,
        velocity: object = None,
        t: float | None = None,
        orientation: object = None,
        tolerance_rad: object = None,
    ) -> None:
        """Set the TCP target [m], shape (3,), in the base frame; optionally how it moves and how the tool
        must point.

        Args:
            xyz: The target [m]. A malformed one raises :class:`InvalidInputError`. One the arm cannot or
                must not reach (out of reach, under the table, inside an obstacle's clearance) is accepted:
                the controller pauses (status ``"paused"``, the reason in ``diagnostics.reason``) and carries
                on once the target, or the obstacle, has moved.
            velocity: The target's velocity [m/s], shape (3,), which the task term feeds forward (a tracked
                part, a conveyor); ``None``: estimated from the timestamps ``t`` of successive calls
                (:class:`~ippo_ctrl.scene.tracking.VelocityTracker`), or zero without them.
            t: The time the target was measured [s] (the clock of ``RobotState.t``), for that estimate.
            orientation: The TCP's target orientation in the base frame: a 3x3 rotation matrix or a
                quaternion ``(x, y, z, w)``; ``None`` leaves it free (:mod:`~ippo_ctrl.control.task`).
            tolerance_rad: Per tool axis (x, y, z), or one for all, the orientation error left uncorrected
                [rad]; ``inf`` frees that axis (default 0).

        A target that moves by more than ``hybrid_radius_m`` starts a new reach (the policy leads again in
        hybrid mode); a smaller move, such as a tracked target updated every cycle, continues the current one.
        The policy leads on position; the task term reaches the orientation where it leads.
        """
        target = _validate.vector(xyz, 3, "target").copy()
        if velocity is not None:
            speed = _validate.vector(velocity, 3, "target velocity").copy()
        elif t is not None:
            speed = self._target_tracker.update(target[None], float(t))[0]
        else:
            speed = np.zeros(3)
        pose = make_target(target, speed, orientation, tolerance_rad)
        before = self._pose_target
        jump = math.inf if before is None else float(np.linalg.norm(target - before.position))
        self._pose_target = pose
        self._scene_issue = self._scene_problem()
        if jump > self.config.hybrid_radius_m:
            self._forget_progress()
            self._drop_query()

    def set_obstacles(self, obstacles: Sequence[Obstacle], t: float | None = None) -> None:
        """Replace the obstacles (any shape of :mod:`ippo_ctrl.scene.shapes`, with poses [m] and velocities
        [m/s]); any time.

        With ``t`` [s] (the time they were seen, on the clock of ``RobotState.t``), an obstacle given without a
        velocity (zero) gets one estimated from its centres in successive calls with the same obstacle count
        (:class:`~ippo_ctrl.scene.tracking.VelocityTracker`): what a tracker that reports only positions needs.
        """
        obstacles = check_obstacles(obstacles)
        if t is not None:
            estimate = self._obstacle_tracker.update(np.array([o.center for o in obstacles]).reshape(-1, 3), float(t))
            obstacles = tuple(
                o if np.any(o.velocity) else o.with_velocity(v) for o, v in zip(obstacles, estimate, strict=True)
            )
        self.collision.set_obstacles(obstacles)
        self._scene_issue = self._scene_problem()

    # -- run state --------------------------------------------------------------------------------------------

    def warm_up(self) -> float:
        """Compile (or load from numba's disk cache) every kernel the cycle uses, before a real-time loop starts.

        The first use of the safety filter's compiled kernels takes seconds on a fresh install (about 0.3 s
        once cached), far over a 2 ms cycle. This runs the filter, its fallback, the brake and the final
        guard's checks on a throwaway obstacle next to the start pose, and the point clouds' (``cloud.warm_up``);
        the controller's own state, target and obstacles are untouched. Returns the time it took [s].
        """
        start = time.perf_counter()
        robot, q = self.robot, np.clip(self.robot.home, self.limits.lower, self.limits.upper)
        tcp = robot.tcp_position(q)
        scratch = CollisionModel(robot, [Sphere(tcp + np.array([0.0, 0.0, 0.06]), 0.02, np.array([0.0, 0.0, -0.3]))])
        safety = SafetyFilter(robot, scratch, self.limits, self.config.safety)
        moving = MotionState(q, np.full(robot.nq, 0.05), np.full(robot.nq, 0.5))
        safety.filter(moving, np.full(robot.nq, 3.0))  # binds: QP, and the soft-lead fallback if infeasible
        safety.stack(moving, relaxed=True)
        safety.brake(moving, np.zeros(robot.nq))
        self._guard(moving, moving, check_clearance=True)
        self.collision.min_distance(q)
        warm_up_clouds()
        return time.perf_counter() - start

    def reset(self) -> None:
        """Forget the last command: the next :meth:`step` starts from the state it is given."""
        self._cmd: MotionState | None = None
        self._q_target: np.ndarray | None = None
        self._cycle = 0
        self._stop_reason = ""
        self._stop_latched = True  # whether the stop waits for resume() (a fault), or ends by itself (paused)
        self._clear_cycles = 0  # paused: cycles in a row the world has been clear
        self._last_t: float | None = None
        self._drop_query()
        self._forget_progress()

    def _drop_query(self) -> None:
        """Forget the policy query under way: the next query runs whole in its cycle."""
        # The query spread over the cycles before its target takes effect, and its result once it has one:
        # the observed joint positions [rad] and the action.
        self._query: Iterator[tuple[np.ndarray, np.ndarray] | None] | None = None
        self._answer: tuple[np.ndarray, np.ndarray] | None = None

    def _forget_progress(self) -> None:
        """Hybrid mode: a new reach (new target, or reset); the policy leads again."""
        self._task_leads = False  # whether the task term has the lead
        self._stalled = False  # whether the policy stalled on this reach (the task term then leads to the end)
        self._best_error_m = math.inf  # the smallest TCP error so far, and the cycle that set it
        self._best_cycle = 0

    def request_stop(self, reason: str) -> None:
        """Start a controlled stop from the next :meth:`step` (an operator, a watchdog, a loop that saw a fault).

        The arm brakes jerk-limited to rest exactly as for the controller's own stops (status ``"stopping"``,
        then ``"stopped"``) with ``reason`` in ``diagnostics.reason``; a stop already under way keeps its reason.
        """
        if not self._stop_reason:
            self._stop(str(reason) or "stop requested")

    def resume(self) -> None:
        """Leave a completed stop (status ``"stopped"``, or ``"paused"`` at rest); the next cycle checks
        everything again."""
        if self._stop_reason and self._cmd is not None and not np.any(self._cmd.qd) and not np.any(self._cmd.qdd):
            self._carry_on()

    def _carry_on(self) -> None:
        """End the stop: the reach goes on with a fresh policy query."""
        self._stop_reason = ""
        self._q_target = None
        self._drop_query()

    def _stop(self, reason: str, world: bool = False) -> None:
        """Start a controlled stop for ``reason``: a pause that ends by itself when the world caused it
        (``world``) and ``config.auto_resume`` is on, else latched until :meth:`resume`."""
        self._stop_reason = reason
        self._stop_latched = not (world and self.config.auto_resume)
        self._clear_cycles = 0

    @property
    def stop_reason(self) -> str:
        """Why the controller is stopping or stopped ('' when running)."""
        return self._stop_reason

    # -- the cycle --------------------------------------------------------------------------------------------

    def step(self, state: RobotState, reference: Callable[[MotionState], MotionState] | None = None) -> JointCommand:
        """One control cycle: the command for the next ``1 / control_rate_hz`` seconds (see the module docs).

        ``reference`` (shield mode, :class:`~ippo_ctrl.control.Shield`): this cycle's smoothed command from the
        last command, given in place of the policy and the task term; the filter and the guard follow as ever."""
        nq, cfg = self.robot.nq, self.config
        problem = ""
        try:
            q = _validate.vector(state.q, nq, "state.q")
            qd = _validate.vector(state.qd, nq, "state.qd")
            t = float(state.t)
            if not math.isfinite(t):
                raise InvalidInputError(f"state.t must be finite. Got: {state.t!r}")
        except (InvalidInputError, AttributeError, TypeError, ValueError) as exc:
            if self._cmd is None:
                raise InvalidInputError(f"the first state must be valid: {exc}") from exc
            problem = f"bad state: {exc}"
        else:
            problem = speed_problem(qd, self.robot.limits.velocity, cfg.plausible_speed_factor)
        if self._cmd is None:  # the first command: the measured state, its speeds within the limits
            v = self.limits.velocity
            self._cmd = MotionState(q.copy(), np.clip(qd, -v, v), np.zeros(nq))
        cmd = self._cmd
        if not problem:  # a servo trails its command by about its lag times the speed
            off, lag = np.abs(q - cmd.q), cfg.tracking_lag_s * np.abs(cmd.qd)
            worst = int(np.argmax(off - lag))
            if off[worst] - lag[worst] > cfg.tracking_tolerance_rad:
                problem = (
                    f"state is {off[worst]:.4g} rad from the last command on joint {worst} (expected <= "
                    f"{cfg.tracking_tolerance_rad + lag[worst]:.4g} rad at its speed)"
                )
        if not problem:
            problem = time_problem(t, self._last_t, cfg.max_state_gap_s)
            if not problem:
                self._last_t = t
        if problem and not (self._stop_reason and self._stop_latched):
            self._stop(problem)  # a fault latches, even over a pause
        elif not self._stop_reason and self._scene_issue:  # no target at all is the caller's fault: it latches
            self._stop(self._scene_issue, world=self._pose_target is not None)
        if self._stop_reason and not self._stop_latched and self._world_clear(cmd):
            self._carry_on()
        if self._stop_reason:
            return self._brake(cmd, ())
        try:
            return self._run(cmd, reference)
        except IppoCtrlError as exc:  # Ruckig, malformed policy output, ...: never escape the loop
            self._stop(f"{type(exc).__name__}: {exc}")
            return self._brake(cmd, ())

    def _world_clear(self, cmd: MotionState) -> bool:
        """Paused: whether the world has let the arm go on from ``cmd`` for ``resume_after_s`` in a row: the
        target valid, every obstacle ``resume_margin_m`` beyond its clearance (the table and the arm itself do
        not move: their pairs only need the filter), and the safety filter feasible."""
        cfg = self.config
        need = self._need["obstacle"] + cfg.resume_margin_m
        clear = not self._scene_issue
        if clear:
            _, near = self.collision.near_set(cmd.q, need)
            start, stop = near.bounds.get("obstacle", (0, 0))
            clear = stop == start or float(np.min(near.distance[start:stop])) >= need
        if clear:
            result = self.safety_filter.filter(cmd, cmd.qd)
            clear = result.status in ("ok", "limited") and not result.intrusion
        self._clear_cycles = self._clear_cycles + 1 if clear else 0
        return self._clear_cycles * self.dt_s >= cfg.resume_after_s

    def _scene_problem(self) -> str:
        if self.config.mode == "shield":  # the caller's commands: no target
            return ""
        if self._pose_target is None:
            return "no target: call set_target(xyz) first"
        return target_problem(self.robot, self.collision, self._pose_target.position, self._need)

    def _run(self, cmd: MotionState, reference: Callable[[MotionState], MotionState] | None) -> JointCommand:
        cfg = self.config
        queried = self.policy is not None and (self._cycle % self.policy_period == 0 or self._q_target is None)
        if queried:
            answer = self._answer
            if answer is None:  # no query under way: the whole query now
                *_, answer = self._policy_query(cmd.q)
            self._drop_query()
            q_seen, action = answer  # type: ignore[misc]
            if not math.isfinite(sum(action.tolist())):
                self._stop(f"policy output is not finite: {action.tolist()}")
                return self._brake(cmd, ())
            self._q_target = self._joint_target(q_seen, action)
        self._cycle += 1
        smoothed, task = None, None
        if reference is not None:
            smoothed = reference(cmd)
        elif cfg.mode in ("hybrid", "model") and self._pose_target is not None:
            self.robot.forward(cmd.q)
            error = self._pose_target.position - self.robot.tcp_position_now()
            distance = float(np.linalg.norm(error))
            radius = cfg.hybrid_radius_m * (HYBRID_EXIT_FACTOR if self._task_leads else 1.0)
            if distance < self._best_error_m - cfg.stall_progress_m:
                self._best_error_m, self._best_cycle = distance, self._cycle
            elif cfg.stall_s is not None and (self._cycle - self._best_cycle) * self.dt_s >= cfg.stall_s:
                self._stalled = True
            self._task_leads = cfg.mode == "model" or self._stalled or distance < radius
            if self._task_leads:
                task = task_term(self.robot, cmd.q, self._pose_target, cfg)
                smoothed = self.smoother.track(cmd, task_velocity(task, cfg.task_damping))
        if smoothed is None:
            if self._q_target is None:  # no policy and no command this cycle (a bare shield-mode step): hold
                self._q_target = cmd.q
            smoothed = self.smoother.step(cmd, self._q_target)
        fallback = task if task is not None and cfg.task_weight > 0 else None
        result = self.safety_filter.filter(cmd, smoothed.qd, fallback_task=fallback)
        if result.intrusion:
            self._stop(result.intrusion, world=True)
            return self._brake(cmd, ())
        if result.status == "ok":
            out, status = smoothed, "ok"
        elif result.status == "limited" and result.x is not None:
            x = result.x
            out = MotionState(*_next(cmd, x, self.dt_s))
            status = "limited" if result.active else "ok"
        else:
            self._stop(f"safety QP {result.status}: {result.message}", world=result.status == "infeasible")
            return self._brake(cmd, result.active)
        failure, clearance = self._guard(out, cmd, check_clearance=True)
        if failure:
            self._stop(f"final guard: {failure}")
            return self._brake(cmd, result.active)
        self._cmd = out
        self._advance_query(out)
        pair = self.collision.nearest_pair_name()  # the guard's clearance query just ran
        diag = Diagnostics(clearance, result.active, result.solve_time_s, "", queried, pair)
        return JointCommand(out.q, out.qd, out.qdd, status, diag)

    def _observation(self, q: np.ndarray, target: np.ndarray | None) -> np.ndarray:
        """The policy's observation at joint positions ``q`` [rad] for ``target`` [m] and the obstacles now:
        the features laid out in the policy's slots (the nearest obstacles first, empty slots padded)."""
        return self.observation_spec.arrange(self.features(q, target), len(self.collision.obstacles))

    def _policy_query(self, q: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray] | None]:
        """The policy's query at joint positions ``q`` [rad], one piece per item: the observation, the network,
        then :attr:`clearance_layer` (when the policy has one) and the answer ``(q, action)``; ``None`` before."""
        obs = self._observation(q, None if self._pose_target is None else self._pose_target.position)
        yield None
        layer = self.clearance_layer
        action = self.policy.act(obs) if layer is None else self.policy.act_network(obs)
        yield None
        yield q, action if layer is None else layer.apply(obs, action)

    def _advance_query(self, out: MotionState) -> None:
        """At the end of a cycle that sent ``out``: the next piece of the query under way, or a new query at
        ``out`` when the next target is due in ``QUERY_STAGES`` cycles."""
        if self._query is None:
            if self.policy_period <= QUERY_STAGES or (self._cycle + QUERY_STAGES - 1) % self.policy_period:
                return
            self._query = self._policy_query(out.q)
        answer = next(self._query)
        if answer is not None:
            self._query, self._answer = None, answer

    def _joint_target(self, q: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The joint target [rad] of ``action`` at ``q`` [rad] (:meth:`ActionSpec.joint_target`), within the
        joint range less ``position_margin_rad``."""
        return self.action_spec.joint_target(q, action, self.q_low, self.q_high, self.robot.limits.velocity)

    def _brake(self, cmd: MotionState, active: tuple[str, ...]) -> JointCommand:
        """One cycle of the controlled stop from the last command (status stopping, stopped, paused or fault)."""
        reason = self._stop_reason
        paused = not self._stop_latched
        if not np.any(np.abs(cmd.qd) > 1e-9) and not np.any(np.abs(cmd.qdd) > 1e-9):
            out = MotionState(cmd.q, np.zeros_like(cmd.qd), np.zeros_like(cmd.qdd))
            status = "paused" if paused else "stopped"
        else:
            try:
                out = self.smoother.stop(cmd)
                status = "paused" if paused else "stopping"
            except IppoCtrlError as exc:
                out, status, reason = cmd, "fault", f"{reason}; the brake failed: {exc}"
            else:
                # Brake like the smoother, but steer clear of obstacles as far as the limits allow.
                result = self.safety_filter.brake(cmd, out.qd)
                if result.status == "limited" and result.x is not None:
                    x = result.x  # a constant-jerk cycle (SafetyFilter.brake): Ruckig brakes on from its end
                    q1, qdd1 = advance_jerk(cmd.q, cmd.qd, cmd.qdd, x, self.dt_s)
                    out = MotionState(q1, x, qdd1)
                    active = result.active
        failure, clearance = self._guard(out, cmd, check_clearance=False)
        if failure:
            status, reason = "fault", f"{reason}; the brake fails the final guard: {failure}"
        self._cmd = out
        pair = "" if math.isnan(clearance) else self.collision.nearest_pair_name()
        diag = Diagnostics(clearance, active, 0.0, reason, False, pair)
        return JointCommand(out.q, out.qd, out.qdd, status, diag)

    def _guard(self, out: MotionState, prev: MotionState, check_clearance: bool) -> tuple[str, float]:
        """Check ``out`` against every limit (and clearance); returns (failure or '', min clearance [m])."""
        lim = self.limits
        q, qd, qdd = out
        # One compiled pass for the common case (NaN fails every comparison); the reason only on a failure.
        if not within_limits(q, qd, qdd, prev.qdd, lim.lower, lim.upper, self._guard_v, self._guard_a, self._guard_j):
            return self._limit_failure(out, prev), math.nan
        clearance = self.collision.min_distance(q)
        if check_clearance:
            problem = self._clearance_problem(q, prev.q, clearance)
            if problem:
                return problem, clearance
        return "", clearance

    def _limit_failure(self, out: MotionState, prev: MotionState) -> str:
        """Which limit ``out`` breaks (:meth:`_guard` found one)."""
        lim = self.limits
        q, qd, qdd = out
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))):
            return "non-finite command"
        if np.any(q < lim.lower) or np.any(q > lim.upper):
            return f"position outside the joint range: {q.tolist()}"
        if np.any(np.abs(qd) > self._guard_v):
            return f"velocity over the limit: {qd.tolist()}"
        if np.any(np.abs(qdd) > self._guard_a):
            return f"acceleration over the limit: {qdd.tolist()}"
        return f"jerk over the limit: {((qdd - prev.qdd) / self.dt_s).tolist()}"

    def _clearance_problem(self, q: np.ndarray, q_prev: np.ndarray, nearest: float) -> str:
        """A pair inside its clearance at ``q`` [rad], described, or ''. A table or self pair already inside at
        ``q_prev`` passes while it moves out (its rows allow nothing else)."""
        s = self.config.safety
        if nearest >= max(s.obstacle_clearance_m, s.table_clearance_m, s.self_clearance_m):
            return ""
        _, near = self.collision.near_pairs(q, s.influence_m)
        inside = [p for p in near if p.distance < self._need[p.info.kind]]
        if not inside:
            return ""
        before = None
        for pair in inside:
            if pair.info.kind != "obstacle":
                if before is None:
                    before = self.collision.all_distances(q_prev).distance
                if pair.distance >= before[pair.index] - 1e-9:
                    continue
            need = self._need[pair.info.kind]
            return f"{pair.info.capsule}-{pair.info.other} at {pair.distance:.4g} m (< {need} m)"
        return ""
