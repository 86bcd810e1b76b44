"""The Controller in closed loop with MuJoCo: the Sim-to-Sim counterpart of :mod:`ippo_ctrl.sim.closed_loop`.

One episode (:meth:`MuJoCoClosedLoop.run`) on one scene, the way :class:`~ippo_ctrl.sim.closed_loop.ClosedLoop`
runs it against PyBullet: reset the arm to the start pose and the controller to the scene (target and
obstacles), then every 2 ms cycle read the simulated joint state, call :meth:`Controller.step`, send the
command to MuJoCo's joint servos (:class:`~ippo_ctrl.sim.MuJoCoSim`) and advance the physics by one 2 ms step.

The MuJoCo world holds the robot alone: the controller is given the scene's obstacles and keeps its clearances
by itself, and contacts are PyBullet's to check (:mod:`ippo_ctrl.sim.closed_loop`). So the trace's simulator
clearances are ``inf`` and its contacts ``False``; success is "error below the threshold at some cycle".

**Tracking.** MuJoCo's servos are second order (stiffness and damping, gravity compensated; see
:mod:`ippo_ctrl.sim.mujoco_sim`), unlike PyBullet's velocity-level motors that land on the command in one
step; the commanded velocity is therefore always sent as the servo's velocity set-point (feed-forward), and
the joints lag the command by up to ~1e-3 rad while they accelerate, ~1e-12 rad at rest.

Only :mod:`ippo_ctrl.sim` imports mujoco; this module uses it through :class:`~ippo_ctrl.sim.MuJoCoSim`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np

from ippo_ctrl.control import Controller, RobotState
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.scene.sampling import START_Q, Scene
from ippo_ctrl.sim import MuJoCoSim, MuJoCoSimConfig
from ippo_ctrl.sim.closed_loop import ClosedLoopConfig, EpisodeResult, SimLoop, TraceRecorder, summarize


class MuJoCoClosedLoop(SimLoop):
    """Runs a :class:`Controller` against a MuJoCo arm, one 2 ms physics step per control cycle.

    Args:
        controller: The controller; its robot model is the URDF MuJoCo's model is built from.
        config: Episode settings (``duration_s``, ``thresholds_mm``, ``warm_up_cycles``); the PyBullet-only
            fields (``velocity_feedforward``, ``clearance_range_m``, ``solver_iterations``) are not used.
        sim_config: MuJoCo's physics and servo settings; its ``time_step_s`` is set to the controller's cycle.
    """

    def __init__(
        self,
        controller: Controller,
        config: ClosedLoopConfig | None = None,
        sim_config: MuJoCoSimConfig | None = None,
    ) -> None:
        super().__init__(controller, config)
        sim_config = MuJoCoSimConfig() if sim_config is None else sim_config
        if not isinstance(sim_config, MuJoCoSimConfig):
            raise ConfigurationError(f"sim_config must be a MuJoCoSimConfig. Got: {type(sim_config).__name__}")
        self.sim = MuJoCoSim(self.robot, dataclasses.replace(sim_config, time_step_s=self.dt_s))

    def run(self, scene: Scene, seed: int | None = None, q_start: Sequence[float] = START_Q) -> EpisodeResult:
        """One episode on ``scene`` (static obstacles) from ``q_start`` [rad]; the summary and its trace."""
        ctrl, sim, cfg, dt = self.controller, self.sim, self.config, self.dt_s
        n, nq = self.cycles, self.robot.nq
        q0 = self.robot.check_q(np.asarray(q_start, dtype=float), "q_start")
        if not self._warm:
            self._warm_up(scene, q0)
        ctrl.reset()
        ctrl.set_target(scene.target)
        ctrl.set_obstacles(scene.obstacles)
        sim.reset_joints(q0)

        log = TraceRecorder(n, nq, scene.target, len(scene.obstacles))
        wall = time.perf_counter()
        q, qd = sim.joint_states()
        for k in range(n):
            started = time.perf_counter()
            cmd = ctrl.step(RobotState(q, qd, k * dt))
            latency = time.perf_counter() - started
            sim.set_joint_targets(cmd.q, cmd.qd)
            sim.step()
            q, qd = sim.joint_states()
            log.record(k, q, qd, cmd, sim.tcp_position(q), latency, scene.obstacles)
        return summarize(
            log.trace(dt),
            cfg.thresholds_mm,
            ctrl.config.tracking_tolerance_rad,
            seed=seed,
            mode=ctrl.config.mode,
            stop_reason=log.stop_reason,
            wall_s=time.perf_counter() - wall,
        )
