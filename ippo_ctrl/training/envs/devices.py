"""Training devices of the reaching envs: settings that shape what a policy meets in training and that
evaluation turns off (:data:`TRAINING_ONLY`). Each is off by default; the shipped policies use both.

* ``focus_targets`` (:class:`FocusTargets`): that share of the resets draws its target from the far, low shell
  of the workspace (:data:`FOCUS_WORKSPACE`), where reaching out across the table is hardest and which the
  uniform draw rarely gives (about 5 % of its targets). ``ur5e_reach`` was fine-tuned with 0.5.
* ``projection_m`` (:class:`Projection`, with ``projection_penalty`` and ``projection_rows``): each step's
  joint increment is replaced by the nearest one whose first-order distances keep that clearance [m], and the
  reward loses ``projection_penalty`` per ``max_delta_rad`` of change. ``projection_rows="observation"``
  makes it the policy's own last layer (:class:`ippo_ctrl.policy.clearance.ClearanceLayer`, exported with the
  policy, which then applies it itself: ``ur5e_reach_obstacles``); ``"pairs"`` keeps every pair in reach of
  the collision model (:class:`ippo_ctrl.policy.clearance.StepProjection`), in training only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ippo_ctrl.policy.clearance import ClearanceLayer, StepProjection, step_bounds
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q, SceneSampler, Workspace
from ippo_ctrl.training.envs.config import ReachConfig

#: Settings that only shape training, and the values evaluation resets them to
#: (:func:`ippo_ctrl.training.rl.evaluate.eval_env_kwargs`).
TRAINING_ONLY: dict[str, Any] = {"projection_m": 0.0, "focus_targets": 0.0}

#: Where ``focus_targets`` draws targets: 0.80-0.95 m from the base, 5-15 cm above the table [m].
FOCUS_WORKSPACE = Workspace(r_min=0.80, r_max=0.95, z_min=0.05, z_max=0.15)


class FocusTargets:
    """``focus_targets``: the sampler of a reset without options, :data:`FOCUS_WORKSPACE`'s with probability
    ``share``.

    Args:
        robot: The env's robot model.
        n_obstacles: Obstacles per scene.
        share: The probability, in [0, 1].
    """

    def __init__(self, robot: RobotModel, n_obstacles: int, share: float) -> None:
        self.share = float(share)
        self.sampler = SceneSampler(robot, n_obstacles=n_obstacles, workspace=FOCUS_WORKSPACE, q_start=START_Q)

    def pick(self, usual: SceneSampler, rng: np.random.Generator) -> SceneSampler:
        """This reset's sampler (draws one uniform number from ``rng``)."""
        return self.sampler if rng.random() < self.share else usual


class Projection:
    """``projection_m``: one env's step projection (see the module docstring).

    Args:
        config: The env's settings (``projection_m > 0``).
        robot: The env's robot model.
        collision: The env's collision model (obstacles, table and self pairs), for ``"pairs"``.
    """

    def __init__(self, config: ReachConfig, robot: RobotModel, collision: CollisionModel) -> None:
        limits = robot.limits
        self.lower, self.upper = limits.lower.copy(), limits.upper.copy()
        #: The step bound [rad]: ``max_delta_rad`` (delta actions) or each joint's ``v_max dt_s`` (absolute).
        self.bound: float | np.ndarray = (
            config.max_delta_rad if config.action_mode == "delta" else limits.velocity * config.dt_s
        )
        self.penalty = config.projection_penalty
        self.max_delta_rad = config.max_delta_rad
        #: The clearance layer a policy trained here applies itself (``projection_rows="observation"``), else None.
        self.layer = (
            ClearanceLayer(
                config.projection_m,
                config.max_delta_rad,
                tuple(self.lower.tolist()),
                tuple(self.upper.tolist()),
                config.n_obstacles,
                robot=config.robot,
            )
            if config.projection_rows == "observation"
            else None
        )
        #: The pair projection (``projection_rows="pairs"``), else None.
        self.pairs = StepProjection(robot, collision, config.projection_m) if self.layer is None else None

    def __call__(self, q: np.ndarray, q_target: np.ndarray, obs64: np.ndarray) -> tuple[np.ndarray, bool, float]:
        """The projected joint target [rad] for joint positions ``q`` [rad], joint target ``q_target`` and the
        observation ``obs64`` at ``q``; whether it differs from ``q_target``; and the reward's penalty."""
        dq = q_target - q
        lb, ub = step_bounds(q, dq, self.lower, self.upper, self.bound)
        if self.layer is not None:
            safe = self.layer.increment(obs64, dq, lb, ub)
        else:
            assert self.pairs is not None
            safe = self.pairs(q, dq, lb, ub)
        if safe is dq:
            return q_target, False, 0.0
        change = float(np.linalg.norm(safe - dq))
        return q + safe, change > 0.0, self.penalty * change / self.max_delta_rad
