"""One MuJoCo world: the robot from the same URDF Pinocchio and PyBullet load, for Sim-to-Sim checks.

The model is built programmatically from the URDF (no hand-written MJCF to drift from it):

* MuJoCo's URDF importer reads the file with ``fusestatic="false"`` (every URDF link, ``tool0`` and ``tcp``
  included, stays a body whose frame is the URDF link frame), the visuals discarded and the inertias taken
  from the file (``balanceinertia`` only repairs ones that violate the triangle inequality);
* a 2 ms timestep (the controller's cycle), gravity along -z, the ``implicitfast`` integrator (the actuators'
  damping is integrated implicitly, so stiff servos are stable at 2 ms);
* contacts off: there are no obstacles or table in this world (the controller keeps its clearances by itself
  and PyBullet checks contacts in the closed-loop tests), and neighbouring capsules overlap by construction;
* per joint a servo ``tau = kp (q_cmd - q) + kv (qd_cmd - qd)`` made of a MuJoCo position actuator (stiffness
  ``kp`` [N m/rad]) and a velocity actuator (damping ``kv`` [N m s/rad]), each clamped to the joint's effort
  limit, and gravity compensated on every body (MuJoCo's ``gravcomp``), the way a UR's joint controller holds
  its pose. Unlike PyBullet's velocity-level motors, this servo is a second-order system: the measured joints
  lag the command a little while they accelerate (see :class:`MuJoCoSimConfig`).

Joint values are in [rad], positions in [m], in the robot's base frame = MuJoCo's world frame.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.sim.pybullet_sim import SimError

#: What the URDF importer is told: keep every link a body, drop the visuals.
_COMPILER = '<mujoco><compiler fusestatic="false" discardvisual="true" balanceinertia="true"/></mujoco>'


@dataclass(frozen=True)
class MuJoCoSimConfig:
    """Physics and servo settings of a :class:`MuJoCoSim`.

    Attributes:
        time_step_s: One physics step [s]; 2 ms is the controller's cycle.
        gravity: Gravitational acceleration along -z [m/s^2].
        kp: Servo stiffness [N m/rad], every joint.
        kv: Servo damping [N m s/rad], every joint (acts on ``qd_cmd - qd``).
        armature: Reflected rotor inertia added to every joint [kg m^2]; 0.1 as in MuJoCo Menagerie's UR5e.
            Without it the wrist (a few 1e-3 kg m^2 of link inertia) chatters against its 28 N m limit.

    With the defaults and velocity set-points, joints following a 0.8 rad/s^2 sine lag it by < 2e-3 rad and
    hold a pose to ~1e-12 rad (gravity compensated).
        gravity_compensation: Cancel gravity on every body (a UR controller's gravity model).
    """

    time_step_s: float = 0.002
    gravity: float = 9.81
    kp: float = 2.0e4
    kv: float = 4.0e2
    armature: float = 0.1
    gravity_compensation: bool = True

    def __post_init__(self) -> None:
        if not (np.isfinite(self.time_step_s) and 0.0 < self.time_step_s <= 0.05):
            raise ConfigurationError(f"MuJoCoSimConfig.time_step_s must be in (0, 0.05] s. Got: {self.time_step_s!r}")
        for name in ("gravity", "armature"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ConfigurationError(f"MuJoCoSimConfig.{name} must be a finite number >= 0. Got: {value!r}")
        for name in ("kp", "kv"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ConfigurationError(f"MuJoCoSimConfig.{name} must be a finite number > 0. Got: {value!r}")


def build_spec(robot: RobotModel, config: MuJoCoSimConfig = MuJoCoSimConfig()) -> mujoco.MjSpec:
    """The MuJoCo specification of ``robot``'s URDF with the servos, timestep, gravity and options of
    ``config`` (not compiled: :meth:`mujoco.MjSpec.compile` gives the model)."""
    try:
        text = robot.urdf_path.read_text()
    except OSError as exc:
        raise SimError(f"cannot read {robot.urdf_path}: {exc}") from exc
    text, count = re.subn(r"(<robot\b[^>]*>)", lambda m: m.group(1) + _COMPILER, text, count=1)
    if count != 1:
        raise SimError(f"{robot.urdf_path} has no <robot> element")
    try:
        spec = mujoco.MjSpec.from_string(text)
    except ValueError as exc:
        raise SimError(f"MuJoCo cannot load {robot.urdf_path}: {exc}") from exc
    spec.option.timestep = config.time_step_s
    spec.option.gravity = [0.0, 0.0, -config.gravity]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    if config.gravity_compensation:
        for body in spec.bodies:
            body.gravcomp = 1.0
    joints = {j.name: j for j in spec.joints}
    missing = [name for name in robot.joint_names if name not in joints]
    if missing:
        raise SimError(f"MuJoCo's model lacks joints {missing}. Expected: {list(robot.joint_names)}")
    for name, effort in zip(robot.joint_names, robot.limits.effort.tolist(), strict=True):
        joints[name].armature = config.armature  # the URDF's damping and friction are 0 and stay so
        for kind in ("position", "velocity"):
            act = spec.add_actuator()
            act.name = f"{name}_{kind}"
            act.target = name
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            if kind == "position":
                act.set_to_position(kp=config.kp, kv=0.0)
            else:
                act.set_to_velocity(kv=config.kv)
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-effort, effort]
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    return spec


class MuJoCoSim:
    """The robot in MuJoCo, joint servos commanded like :class:`~ippo_ctrl.sim.PyBulletSim`'s motors.

    Args:
        robot: The kinematic model whose URDF, joint names and limits the simulation uses.
        config: Physics and servo settings.

    Methods mirror :class:`~ippo_ctrl.sim.PyBulletSim`'s: :meth:`reset_joints`, :meth:`set_joint_targets`,
    :meth:`step`, :meth:`joint_states`, :meth:`link_pose`; :meth:`tcp_position` is Pinocchio's forward
    kinematics at the measured joints (a Data of its own; the robot's stays untouched).
    """

    def __init__(self, robot: RobotModel, config: MuJoCoSimConfig = MuJoCoSimConfig()) -> None:
        if not isinstance(config, MuJoCoSimConfig):
            raise ConfigurationError(f"config must be a MuJoCoSimConfig. Got: {type(config).__name__}")
        self.robot = robot
        self.config = config
        self.spec = build_spec(robot, config)
        try:
            self.model: mujoco.MjModel = self.spec.compile()
        except ValueError as exc:
            raise SimError(f"MuJoCo cannot compile {robot.urdf_path}: {exc}") from exc
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        m = self.model
        joint_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name) for name in robot.joint_names]
        self._qpos = np.array([m.jnt_qposadr[j] for j in joint_ids])
        self._qvel = np.array([m.jnt_dofadr[j] for j in joint_ids])
        nq = robot.nq
        self._pos_ctrl = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{n}_position") for n in robot.joint_names]
        )
        self._vel_ctrl = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{n}_velocity") for n in robot.joint_names]
        )
        if len(self._qpos) != nq:
            raise SimError(f"MuJoCo's model has {len(self._qpos)} robot joints. Expected: {nq}")
        #: Body index by name (URDF link names; ``world`` is the base's parent).
        self.body_index: dict[str, int] = {m.body(i).name: i for i in range(m.nbody)}
        self._pin_data = robot.model.createData()
        self._tcp_id = robot.model.getFrameId(robot.tcp_frame)
        self.reset_joints(np.zeros(nq))

    # -- commanding -------------------------------------------------------------------------------------------

    def reset_joints(self, q: object, qd: object | None = None) -> None:
        """Set the joints to ``q`` [rad] with velocities ``qd`` [rad/s] (default 0), not through physics; the
        servos then hold ``q`` (with ``qd`` as their velocity command)."""
        q_arr = self.robot.check_q(q)
        qd_arr = np.zeros(self.robot.nq) if qd is None else self.robot.check_q(qd, "qd")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qpos] = q_arr
        self.data.qvel[self._qvel] = qd_arr
        mujoco.mj_forward(self.model, self.data)
        self.set_joint_targets(q_arr, qd_arr)

    def set_joint_targets(self, q_target: object, qd_target: object | None = None) -> None:
        """Command the servos: position set-points ``q_target`` [rad] and velocity set-points ``qd_target``
        [rad/s] (default 0: the servo damps the measured speed), held during the following physics steps."""
        q_arr = self.robot.check_q(q_target, "q_target")
        qd_arr = np.zeros(self.robot.nq) if qd_target is None else self.robot.check_q(qd_target, "qd_target")
        self.data.ctrl[self._pos_ctrl] = q_arr
        self.data.ctrl[self._vel_ctrl] = qd_arr

    def command(self, q_target: object, qd_target: object | None = None) -> None:
        """Alias of :meth:`set_joint_targets`."""
        self.set_joint_targets(q_target, qd_target)

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` steps of ``config.time_step_s``."""
        if not (isinstance(n, int) and n >= 0):
            raise ConfigurationError(f"n must be an int >= 0. Got: {n!r}")
        for _ in range(n):
            mujoco.mj_step(self.model, self.data)
        if n and not np.all(np.isfinite(self.data.qpos)):
            raise SimError("MuJoCo's state diverged (non-finite joint positions); lower kp or time_step_s")

    # -- reading ----------------------------------------------------------------------------------------------

    def joint_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions [rad] and velocities [rad/s], each of shape (nq,), in the model's joint order."""
        return self.data.qpos[self._qpos].copy(), self.data.qvel[self._qvel].copy()

    def joint_positions(self) -> np.ndarray:
        """Joint positions [rad], shape (nq,)."""
        return self.data.qpos[self._qpos].copy()

    @property
    def time_s(self) -> float:
        """Simulated time since the last :meth:`reset_joints` [s]."""
        return float(self.data.time)

    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo's origin [m] and orientation (quaternion x, y, z, w) of the body of URDF link ``link``, at
        the state of the last step or reset."""
        if link not in self.body_index:
            raise SimError(f"MuJoCo's model has no body {link!r}. Expected one of: {sorted(self.body_index)}")
        i = self.body_index[link]
        w, x, y, z = self.data.xquat[i]
        return self.data.xpos[i].copy(), np.array([x, y, z, w])

    def link_positions(self) -> dict[str, np.ndarray]:
        """MuJoCo's origin [m] of every body but the world, keyed by link name."""
        return {name: self.data.xpos[i].copy() for name, i in self.body_index.items() if i > 0}

    def tcp_position(self, q: object | None = None) -> np.ndarray:
        """TCP position [m], shape (3,): Pinocchio's forward kinematics at ``q`` [rad] (default: the measured
        joint positions)."""
        q_arr = self.joint_positions() if q is None else self.robot.check_q(q)
        model = self.robot.model
        pin.forwardKinematics(model, self._pin_data, q_arr)
        return pin.updateFramePlacement(model, self._pin_data, self._tcp_id).translation.copy()

    def close(self) -> None:
        """Nothing to release (MuJoCo's model and data are plain memory); for symmetry with PyBulletSim."""

    def __enter__(self) -> MuJoCoSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
