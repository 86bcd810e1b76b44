"""A simulated arm in PyBullet behind the :class:`Backend` interface, for closed-loop tests of the loop.

The world is :class:`ippo_ctrl.sim.PyBulletSim` (robot, table, target marker, obstacles of any shape) with one
physics step of the control period (``SimConfig(time_step_s=dt_s)``, as :mod:`ippo_ctrl.sim.closed_loop` runs
it). :meth:`PyBulletBackend.send` sets the joint position targets (PyBullet's ``POSITION_CONTROL`` on
``command.q``, effort limits as forces, gains 1: each motor asks for the velocity that lands on the command
in one step); :meth:`PyBulletBackend.read_state` steps the physics by one period and reads the joints (the
first read after :meth:`~PyBulletBackend.connect` returns the start state at ``t = 0`` without a step). So
read ``k`` is the arm at ``t = k dt_s``, after the command sent in cycle ``k - 1``.

:meth:`~PyBulletBackend.stop` makes the arm stop on its own: the last command sent still gets its physics
step, then the targets follow :func:`~ippo_ctrl.hardware.backend.brake_step` from it at
``stop_deceleration_rad_s2`` until rest (physics still advances one period per read).

pybullet is imported in :meth:`~PyBulletBackend.connect`, not at import: ``ippo_ctrl.hardware`` imports
where no simulator is installed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from ippo_ctrl.control import JointCommand, RobotState
from ippo_ctrl.exceptions import ConfigurationError, IppoCtrlError
from ippo_ctrl.hardware.backend import Backend, BackendHealth, brake_step
from ippo_ctrl.hardware.errors import BackendError, ConnectionLostError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Obstacle

if TYPE_CHECKING:
    from ippo_ctrl.sim import PyBulletSim


class PyBulletBackend(Backend):
    """PyBullet physics at the control period; see the module docs.

    Args:
        robot: The kinematic model whose URDF the simulation loads (the controller's ``robot``).
        q0: Start joint positions [rad] (default :data:`ippo_ctrl.scene.sampling.START_Q`).
        dt_s: The control period = one physics step [s].
        solver_iterations: PyBullet constraint-solver iterations per step.
        stop_deceleration_rad_s2: Deceleration of the arm's own stop [rad/s^2].
        target: Target marker position [m] (visual only), or ``None``.
        obstacles: Obstacles placed in the world (:mod:`ippo_ctrl.scene.shapes`; they collide with the arm).
    """

    def __init__(
        self,
        robot: RobotModel,
        q0: Iterable[float] = START_Q,
        dt_s: float = 0.002,
        solver_iterations: int = 50,
        stop_deceleration_rad_s2: float = 8.0,
        target: Sequence[float] | None = None,
        obstacles: Sequence[Obstacle] = (),
    ) -> None:
        if not (isinstance(dt_s, int | float) and math.isfinite(dt_s) and dt_s > 0):
            raise ConfigurationError(f"dt_s must be a finite number > 0 [s]. Got: {dt_s!r}")
        d = stop_deceleration_rad_s2
        if not (isinstance(d, int | float) and math.isfinite(d) and d > 0):
            raise ConfigurationError(f"stop_deceleration_rad_s2 must be a finite number > 0. Got: {d!r}")
        self.robot = robot
        self.q0 = robot.check_q(np.asarray(list(q0), dtype=float), "q0").copy()
        self.dt_s = float(dt_s)
        self.solver_iterations = solver_iterations
        self.stop_deceleration_rad_s2 = float(d)
        self._target = None if target is None else np.asarray(target, dtype=float)
        self._obstacles = tuple(obstacles)
        self._sim: PyBulletSim | None = None
        self._reset_counters()
        self._t = 0.0
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # last commanded (q, qd)
        self._braking = False
        self._pending = False  # a command was sent and has not had its physics step yet

    @property
    def sim(self) -> PyBulletSim:
        """The simulation (contacts, clearances, images); raises :class:`ConnectionLostError` before connect."""
        if self._sim is None or self._sim.closed:
            raise ConnectionLostError("PyBulletBackend is not connected (call connect() first)")
        return self._sim

    def set_scene(self, target: Sequence[float] | None, obstacles: Sequence[Obstacle]) -> None:
        """Place the target marker [m] and the obstacles (now, or at connect)."""
        self._target = None if target is None else np.asarray(target, dtype=float)
        self._obstacles = tuple(obstacles)
        if self._sim is not None and not self._sim.closed:
            self._place_scene(self._sim)

    def _place_scene(self, sim: PyBulletSim) -> None:
        if self._target is not None:
            sim.set_target(self._target)
        sim.set_obstacles(self._obstacles)

    # -- Backend ----------------------------------------------------------------------------------------------

    def connect(self) -> None:
        """Create the PyBullet world with the arm at ``q0``, at rest (idempotent while connected)."""
        if self._sim is not None and not self._sim.closed:
            return
        from ippo_ctrl.sim import PyBulletSim, SimConfig  # lazy: pybullet only when used

        try:
            sim = PyBulletSim(
                self.robot, config=SimConfig(time_step_s=self.dt_s, solver_iterations=self.solver_iterations)
            )
        except IppoCtrlError as exc:
            raise self._fail(ConnectionLostError(f"cannot start PyBullet: {exc}")) from exc
        self._place_scene(sim)
        sim.reset_joints(self.q0)
        self._sim = sim
        self._reads, self._t, self._last, self._braking, self._pending = 0, 0.0, None, False, False

    def read_state(self) -> RobotState:
        """Step the physics one period (not on the first read) and read the joints [rad], [rad/s]."""
        sim = self._sim
        if sim is None or sim.closed:
            raise self._fail(ConnectionLostError("PyBulletBackend is not connected (call connect() first)"))
        if self._reads > 0:
            # Braking: the command sent last still gets its step; the brake profile starts after it.
            if self._braking and self._last is not None and not self._pending:
                q, qd = self._last
                decel = np.full(q.shape, self.stop_deceleration_rad_s2)
                self._last = brake_step(q, qd, decel, self.dt_s)
                sim.set_joint_targets(self._last[0])
            sim.step()
            self._pending = False
            self._t += self.dt_s
        self._reads += 1
        q, qd = sim.joint_states()
        return RobotState(q, qd, self._t)

    def send(self, command: JointCommand) -> None:
        """Set the joint position targets to ``command.q`` [rad]."""
        sim = self._sim
        if sim is None or sim.closed:
            raise self._fail(ConnectionLostError("PyBulletBackend is not connected (call connect() first)"))
        try:
            q = self.robot.check_q(np.asarray(command.q, dtype=float), "command.q")
            qd = self.robot.check_q(np.asarray(command.qd, dtype=float), "command.qd")
        except (IppoCtrlError, AttributeError, TypeError, ValueError) as exc:
            raise self._fail(BackendError(f"PyBulletBackend: malformed command: {exc}")) from exc
        sim.set_joint_targets(q)
        self._last = (q.copy(), qd.copy())
        self._pending = True
        self._braking = False
        self._sends += 1

    def stop(self) -> None:
        """From now on the targets brake from the last command to rest at ``stop_deceleration_rad_s2``."""
        self._stops += 1
        self._braking = True

    def close(self) -> None:
        """Disconnect PyBullet (idempotent)."""
        if self._sim is not None:
            self._sim.close()
            self._sim = None

    def health(self) -> BackendHealth:
        """Connected while the PyBullet client is up; the counters."""
        return self._health(self._sim is not None and not self._sim.closed, ())
