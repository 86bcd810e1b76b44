"""The :class:`~ippo_ctrl.control.controller.Controller`'s configuration (:class:`ControllerConfig`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.safety import SafetyConfig

#: The controller's modes.
MODES = ("policy", "hybrid", "model", "shield")
#: The modes that run without a policy.
MODELESS = ("model", "shield")


def _check_number(value: object, name: str, low: float = 0.0, high: float = math.inf, open_low: bool = True) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if open_low else value >= low) and value <= high
    if not ok:
        bound = f"in ({low}, {high}]" if open_low else f"in [{low}, {high}]"
        raise ConfigurationError(f"ControllerConfig.{name} must be a finite number {bound}. Got: {value!r}")


@dataclass(frozen=True)
class ControllerConfig:
    """Configuration of :class:`Controller`.

    Attributes:
        control_rate_hz: Control rate [Hz]; 500 (the UR e-Series servo rate). ``safety.dt_s`` must match.
        policy_rate_hz: Policy rate [Hz]; ``None`` takes the rate the policy was trained at
            (1 / ``env_kwargs["dt_s"]``, 20 Hz by default). ``control_rate_hz / policy_rate_hz`` must be whole.
        mode: ``"policy"`` (the paper's setting), ``"hybrid"`` (differential IK near the target), ``"model"``
            (no policy: the task term leads the whole reach, through the same smoother, filter and guard) or
            ``"shield"`` (no policy and no target: the caller's own joint commands, see
            :class:`~ippo_ctrl.control.Shield`).
        velocity_scale, acceleration_scale, jerk_scale: Fractions (0, 1] of the robot's limits to enforce.
        safety: Clearances [m], influence distance [m], margins and QP solver (:class:`SafetyConfig`).
        tracking_tolerance_rad: Largest gap between the measured position and the last command at rest [rad].
        tracking_lag_s: A servo that trails its command by this long [s] trails it by ``lag * |qd|`` at the
            command's speed ``qd``: each joint may be ``tracking_tolerance_rad + tracking_lag_s * |qd_i|`` from
            the last command before the state counts as a fault. 0.1 s is ur_rtde's default ``servoJ``
            lookahead; a UR at full speed (pi rad/s) then trails by up to 0.36 rad.
        hybrid_radius_m: The task term takes over within this TCP distance to the target [m] and keeps the lead
            until the TCP is ``HYBRID_EXIT_FACTOR`` times as far (hysteresis: no chattering at the boundary
            where the policy and the task term disagree).
        task_gain_per_s: Desired TCP velocity ``v = k (p_t - p_e)`` [1/s] of the task term.
        task_speed_m_s: Cap on that velocity [m/s]; 0.25, the default tool speed of UR's ``movel``: fast
            enough that a reach which slides along an obstacle ends within the closed loop's 10 s.
        task_damping: Damping ``lambda`` of the task term's least squares [m] (robust near singularities).
        task_turn_speed_rad_s: With a target orientation, the cap on the tool's turning rate ``w = k e``
            [rad/s] toward it (``e`` the rotation vector of the orientation error, ``k`` ``task_gain_per_s``).
        orientation_length_m: The length [m] that weighs the task's orientation rows against its position
            rows (an error of 1 rad counts as one of this many metres): about a tool's length.
        task_weight: Weight [(s/m)^2] of the task in the safety filter's objective when the task's own joint
            velocity is blocked (against 1 [(s/rad)^2] on the distance to that velocity): high, so that the
            filter trades the task's least-squares joint motion for any safe one that still moves the TCP
            toward the target; 0: the plain projection of the task's joint velocity.
        stall_s: Hybrid mode: when the TCP has not come ``stall_progress_m`` closer to the target for this
            long [s], the policy has stalled (typically held by the safety filter in front of an obstacle)
            and the task term leads for the rest of the reach, wherever the TCP is; ``None``: never.
        stall_progress_m: The progress [m] that counts as not stalled.
        far_distance_m: The ``d_obs`` value given to the policy for obstacle slots left empty [m] (with the
            ``"geometry"`` obstacle features, such a slot's obstacle sits this far above the TCP and the arm);
            ``None`` takes the policy's (``spec.observation.far_distance_m``: 1.0 for the shipped policies).
        auto_resume: A stop the world causes (an obstacle inside a clearance, a safety QP with no solution, a
            target out of reach, under the table or inside an obstacle) is a pause (status ``"paused"``) that
            ends by itself once the world is clear again (``resume_margin_m``, ``resume_after_s``); ``False``
            latches it like a fault, until ``resume()``. Faults (a bad or implausible state, a final-guard
            failure, a policy or smoother error, ``request_stop``) always latch.
        resume_margin_m: A pause ends only with every obstacle this far [m] beyond its clearance (hysteresis).
        resume_after_s: ... and with the world clear (that margin, a valid target, a feasible safety QP) for
            this long in a row [s].
        plausible_speed_factor: A measured joint speed over this many times the joint's velocity limit is a
            sensor fault (no arm moves that fast).
        max_state_gap_s: Largest step [s] between the timestamps of successive states; a larger one, or a
            timestamp that goes backwards, is a fault (an unchanged one is allowed: a caller without timestamps).
            0.5 s: far beyond a loop's own stale-state watchdog (``ControlLoop``: 5 cycles), so it catches a
            caller that lost the robot for good, not one slow cycle.
    """

    control_rate_hz: float = 500.0
    policy_rate_hz: float | None = None
    mode: str = "policy"
    velocity_scale: float = 1.0
    acceleration_scale: float = 1.0
    jerk_scale: float = 1.0
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    tracking_tolerance_rad: float = 0.05
    tracking_lag_s: float = 0.1
    hybrid_radius_m: float = 0.05
    task_gain_per_s: float = 5.0
    task_speed_m_s: float = 0.25
    task_damping: float = 0.02
    task_weight: float = 100.0
    task_turn_speed_rad_s: float = 1.0
    orientation_length_m: float = 0.1
    stall_s: float | None = 1.0
    stall_progress_m: float = 0.005
    far_distance_m: float | None = None
    auto_resume: bool = True
    resume_margin_m: float = 0.01
    resume_after_s: float = 0.2
    plausible_speed_factor: float = 1.5
    max_state_gap_s: float = 0.5

    def __post_init__(self) -> None:
        _check_number(self.control_rate_hz, "control_rate_hz")
        if self.policy_rate_hz is not None:
            _check_number(self.policy_rate_hz, "policy_rate_hz", high=self.control_rate_hz)
        if self.mode not in MODES:
            raise ConfigurationError(f"ControllerConfig.mode must be one of {', '.join(MODES)}. Got: {self.mode!r}")
        for name in ("velocity_scale", "acceleration_scale", "jerk_scale"):
            _check_number(getattr(self, name), name, high=1.0)
        for name in ("tracking_tolerance_rad", "hybrid_radius_m", "task_gain_per_s", "task_speed_m_s"):
            _check_number(getattr(self, name), name)
        _check_number(self.task_damping, "task_damping")
        _check_number(self.task_turn_speed_rad_s, "task_turn_speed_rad_s")
        _check_number(self.orientation_length_m, "orientation_length_m")
        _check_number(self.tracking_lag_s, "tracking_lag_s", open_low=False)
        _check_number(self.task_weight, "task_weight", open_low=False)
        if self.stall_s is not None:
            _check_number(self.stall_s, "stall_s")
        _check_number(self.stall_progress_m, "stall_progress_m")
        if self.far_distance_m is not None:
            _check_number(self.far_distance_m, "far_distance_m")
        if not isinstance(self.auto_resume, bool):
            raise ConfigurationError(f"ControllerConfig.auto_resume must be a bool. Got: {self.auto_resume!r}")
        _check_number(self.resume_margin_m, "resume_margin_m", open_low=False)
        _check_number(self.resume_after_s, "resume_after_s", open_low=False)
        _check_number(self.plausible_speed_factor, "plausible_speed_factor", low=1.0, open_low=False)
        _check_number(self.max_state_gap_s, "max_state_gap_s")
        if not isinstance(self.safety, SafetyConfig):
            raise ConfigurationError(f"ControllerConfig.safety must be a SafetyConfig. Got: {self.safety!r}")
        if abs(self.safety.dt_s * self.control_rate_hz - 1.0) > 1e-9:
            raise ConfigurationError(
                f"ControllerConfig.safety.dt_s must be 1 / control_rate_hz = {1 / self.control_rate_hz} s. "
                f"Got: {self.safety.dt_s}"
            )
