"""One MuJoCo world: the robot from the same URDF Pinocchio and PyBullet load, on a table among the scene's
obstacles, with UR-like servos if asked; for Sim-to-Sim checks.

The model is built programmatically from the URDF (no hand-written MJCF to drift from it):

* MuJoCo's URDF importer reads the file with ``fusestatic="false"`` (every URDF link, ``tool0`` and ``tcp``
  included, stays a body whose frame is the URDF link frame), the visuals discarded and the inertias taken
  from the file (``balanceinertia`` only repairs ones that violate the triangle inequality);
* a 2 ms timestep (the controller's cycle), gravity along -z, the ``implicitfast`` integrator (the actuators'
  damping is integrated implicitly, so stiff servos are stable at 2 ms);
* :class:`~ippo_ctrl.sim.PyBulletSim`'s world: a table, the plane ``z = 0`` (MuJoCo's planes collide as the
  half-space below them, the table of :class:`ippo_ctrl.robot.CollisionModel`), and static obstacles, one
  mocap body each (:meth:`MuJoCoSim.set_obstacles`) holding a geom of the obstacle's shape
  (:func:`add_obstacle_geom`): a sphere, box, capsule or cylinder of the same size, a convex mesh as a mesh
  asset of its hull, a half-space as a plane;
* contacts for the pairs Coal and PyBullet check and no others: every robot geom against every obstacle, the
  robot's geoms but those of its ``collision_layout.table_exempt`` links against the table
  (``contype``/``conaffinity`` bits), and the self pairs of ``collision_layout.self_pairs`` (explicit contact
  pairs). Neighbouring capsules,
  which overlap at the joints by construction, are never paired. The URDF writes each capsule as a cylinder
  and two end spheres, whose union is the capsule Coal uses;
* per joint a servo ``tau = kp (q_ref - q) + kv (qd_ref - qd)`` made of a MuJoCo position actuator (stiffness
  ``kp`` [N m/rad]) and a velocity actuator (damping ``kv`` [N m s/rad]), each clamped to the joint's effort
  limit, and gravity compensated on every body (MuJoCo's ``gravcomp``), the way a UR's joint controller holds
  its pose. Unlike PyBullet's velocity-level motors, this servo is a second-order system: the joints lag the
  reference a little while they accelerate (see :class:`MuJoCoSimConfig`).

**The servo response** (``MuJoCoSimConfig.servo``, a :class:`~ippo_ctrl.hardware.mock.ServoResponse`, the
model :class:`~ippo_ctrl.hardware.MockBackend` runs): a command given to :meth:`MuJoCoSim.set_joint_targets`
comes into force ``command_delay_cycles`` physics steps after the next; each step the reference ``q_ref``
follows the command in force with the first-order lag ``time_constant_s`` (``qd_ref`` its mean velocity over
the step, fed forward), and the servos track the reference. :meth:`MuJoCoSim.measured_state` is what a
controller reads: the joints ``state_delay_cycles`` steps ago, with Gaussian noise (seeded,
``MuJoCoSimConfig.noise_seed``). The default is ideal (the command is the reference, readings are exact);
:data:`UR_SERVO` is a UR e-Series streamed with ``servoj`` over RTDE.

Measured by MuJoCo itself, independent of Coal: :meth:`MuJoCoSim.detect_contacts` (MuJoCo's collision
detection at the current state) and :meth:`MuJoCoSim.clearances` (``mj_geomDistance``, robot-obstacle and
robot-table).

Joint values are in [rad], positions in [m], in the robot's base frame = MuJoCo's world frame.
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
import pinocchio as pin

from ippo_ctrl.control import RobotState
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError
from ippo_ctrl.hardware.mock import ServoResponse
from ippo_ctrl.robot.geometry import CollisionLayout
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene import PointCloud
from ippo_ctrl.scene.shapes import Box, Capsule, ConvexMesh, Cylinder, HalfSpace, Obstacle, Sphere, check_obstacles
from ippo_ctrl.sim.pybullet_sim import Clearances, Contacts, SimError, body_key
from ippo_ctrl.sim.pybullet_sim import obstacle_pose as pybullet_pose

#: What the URDF importer is told: keep every link a body, drop the visuals.
_COMPILER = '<mujoco><compiler fusestatic="false" discardvisual="true" balanceinertia="true"/></mujoco>'
#: Contact bits: robot geoms checked against the table carry ``_TABLE_BIT``, the others ``_EXEMPT_BIT``; robot
#: geoms have no affinity (no robot-robot contact but the explicit self pairs); obstacles pair with both bits.
_TABLE_BIT, _EXEMPT_BIT = 1, 2

#: A UR e-Series arm streamed with ``servoj`` over RTDE at 500 Hz, as a servo response:
#:
#: * ``time_constant_s = 0.03``: ``servoj`` projects the position ``lookahead_time`` ahead at the current
#:   velocity and corrects what is left with its gain (UR's ``servoj`` article), so it follows a ramp
#:   ``lookahead_time`` behind whatever the gain, as does a first-order lag of ``tau = lookahead_time``.
#:   0.03 s is the shortest lookahead (REFERENCE §3: 0.03 to 0.2 s); a UR10e streamed every 2 ms with
#:   ``servoj(q, 0, 0, 0.002, 0.03, 1200)`` showed ~34 ms from target to actual position, 4-6 ms of it the
#:   link (Universal_Robots_Client_Library issue 86). ur-rtde's default lookahead (0.1 s,
#:   :class:`~ippo_ctrl.hardware.ServoConfig`'s) would make it 0.1 s.
#: * ``command_delay_cycles = state_delay_cycles = 1``: that link's round trip, 2-3 periods in the same
#:   measurement: a target written during a controller cycle is used from the next one, and the state read
#:   was sampled a period before.
#: * ``noise_rad = 1e-5``, ``noise_rad_s = 1e-3``: an assumed order of encoder reading noise, not a
#:   measurement. The Controller reads the measured state only for its first command and its tracking check
#:   (``tracking_tolerance_rad``, 0.05 rad), so noise of this order cannot change a command.
UR_SERVO = ServoResponse(
    time_constant_s=0.03, command_delay_cycles=1, state_delay_cycles=1, noise_rad=1e-5, noise_rad_s=1e-3
)


@dataclass(frozen=True)
class MuJoCoSimConfig:
    """Physics, servo and measurement settings of a :class:`MuJoCoSim`.

    Attributes:
        time_step_s: One physics step [s] = one control period of the servo response; 2 ms is the
            controller's cycle.
        gravity: Gravitational acceleration along -z [m/s^2].
        kp: Servo stiffness [N m/rad], every joint.
        kv: Servo damping [N m s/rad], every joint (acts on ``qd_ref - qd``).
        armature: Reflected rotor inertia added to every joint [kg m^2]; 0.1 as in MuJoCo Menagerie's UR5e.
            Without it the wrist (a few 1e-3 kg m^2 of link inertia) chatters against its 28 N m limit.
        gravity_compensation: Cancel gravity on every body (a UR controller's gravity model).
        servo: How the reference follows the commands and how the joints are read (module docstring);
            ideal by default, :data:`UR_SERVO` for a UR over RTDE.
        noise_seed: Seed of the measurement noise (:meth:`MuJoCoSim.reset_joints` restarts it).

    With the defaults and velocity set-points, joints following a 0.8 rad/s^2 sine lag it by < 2e-3 rad and
    hold a pose to ~1e-12 rad (gravity compensated).
    """

    time_step_s: float = 0.002
    gravity: float = 9.81
    kp: float = 2.0e4
    kv: float = 4.0e2
    armature: float = 0.1
    gravity_compensation: bool = True
    servo: ServoResponse = field(default_factory=ServoResponse)
    noise_seed: int = 0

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
        if not isinstance(self.servo, ServoResponse):
            raise ConfigurationError(f"MuJoCoSimConfig.servo must be a ServoResponse. Got: {type(self.servo).__name__}")
        if not (isinstance(self.noise_seed, int) and not isinstance(self.noise_seed, bool)):
            raise ConfigurationError(f"MuJoCoSimConfig.noise_seed must be an int. Got: {self.noise_seed!r}")


def build_spec(
    robot: RobotModel, config: MuJoCoSimConfig = MuJoCoSimConfig(), obstacles: Sequence[Obstacle] = ()
) -> mujoco.MjSpec:
    """The MuJoCo specification of ``robot``'s URDF with the servos, timestep, gravity and options of
    ``config``, the table and one mocap body ``obstacle_<i>`` with a geom ``obstacle_<i>`` of the shape of each
    of ``obstacles`` (:func:`add_obstacle_geom`; the bodies at the origin: :meth:`MuJoCoSim.set_obstacles`
    places them), contacts as in the module docstring (not compiled: :meth:`mujoco.MjSpec.compile` gives the
    model)."""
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
    _add_world(spec, robot.collision_layout, check_obstacles(obstacles))
    return spec


def add_obstacle_geom(spec: mujoco.MjSpec, body: mujoco.MjsBody, obstacle: Obstacle, name: str) -> mujoco.MjsGeom:
    """A geom ``name`` of ``obstacle``'s shape in ``body``, in the obstacle's own frame (the body's pose is the
    obstacle's: :func:`obstacle_pose`).

    MuJoCo's sizes: a sphere's radius, a box's half sizes, a capsule's radius and half the length of its
    segment, a cylinder's radius and half its length. A convex mesh is a mesh asset ``name`` of its hull
    (vertices and outward faces; MuJoCo collides with the hull of a mesh); a half-space a plane whose normal
    is the body's z axis (MuJoCo's planes collide as the solid below them). A point cloud is refused for now:
    MuJoCo collides with a mesh's convex hull, and a geom a voxel would need its own contact and clearance
    bookkeeping (:class:`~ippo_ctrl.sim.PyBulletSim` takes one, as a concave mesh of its voxel cubes).
    """
    if isinstance(obstacle, PointCloud):
        raise InvalidInputError("MuJoCoSim: point clouds are not supported here yet (PyBulletSim takes them)")
    geom = body.add_geom()
    geom.name = name
    if isinstance(obstacle, Sphere):
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_SPHERE, [obstacle.radius, 0.0, 0.0]
    elif isinstance(obstacle, Box):
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_BOX, (obstacle.size / 2).tolist()
    elif isinstance(obstacle, Capsule):
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_CAPSULE, [obstacle.radius, obstacle.length / 2, 0.0]
    elif isinstance(obstacle, Cylinder):
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_CYLINDER, [obstacle.radius, obstacle.length / 2, 0.0]
    elif isinstance(obstacle, ConvexMesh):
        mesh = spec.add_mesh()
        mesh.name = name
        mesh.uservert = obstacle.vertices.ravel().tolist()
        mesh.userface = obstacle.faces.ravel().tolist()
        geom.type, geom.meshname = mujoco.mjtGeom.mjGEOM_MESH, name
    elif isinstance(obstacle, HalfSpace):
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_PLANE, [1.0, 1.0, 0.1]
    else:
        raise ConfigurationError(f"MuJoCoSim has no geom for {type(obstacle).__name__}")
    return geom


def obstacle_pose(obstacle: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    """An obstacle body's position [m] and orientation (quaternion w, x, y, z, MuJoCo's order): its ``center``
    and ``rotation``; for a half-space the point of its boundary nearest the origin, turned so that the body's
    z axis is the outward normal."""
    position, (x, y, z, w) = pybullet_pose(obstacle)
    return np.array(position), np.array([w, x, y, z])


def _add_world(spec: mujoco.MjSpec, layout: CollisionLayout, obstacles: tuple[Obstacle, ...]) -> None:
    """The contact bits of the robot's geoms, the self pairs, the table and the obstacles (module docstring)."""
    by_link: dict[str, list[str]] = {}
    for body in spec.bodies:
        for k, geom in enumerate(body.geoms):
            if not geom.name:
                geom.name = f"{body.name}_geom{k}"
            geom.contype = _EXEMPT_BIT if body.name in layout.table_exempt else _TABLE_BIT
            geom.conaffinity = 0
            by_link.setdefault(body.name, []).append(geom.name)
    for link_a, link_b in layout.self_pairs:
        for a in by_link.get(link_a, ()):
            for b in by_link.get(link_b, ()):
                pair = spec.add_pair()
                pair.name, pair.geomname1, pair.geomname2 = f"self:{a}:{b}", a, b
    world = spec.worldbody
    table = world.add_geom()
    table.name, table.type, table.size = "table", mujoco.mjtGeom.mjGEOM_PLANE, [1.5, 1.5, 0.1]
    table.contype, table.conaffinity = 0, _TABLE_BIT
    for i, obstacle in enumerate(obstacles):
        body = world.add_body()
        body.name, body.mocap = f"obstacle_{i}", True
        geom = add_obstacle_geom(spec, body, obstacle, f"obstacle_{i}")
        geom.contype, geom.conaffinity = 0, _TABLE_BIT | _EXEMPT_BIT


class MuJoCoSim:
    """The robot in MuJoCo among a scene's obstacles, joint servos commanded like
    :class:`~ippo_ctrl.sim.PyBulletSim`'s motors, behind a servo response (module docstring).

    Args:
        robot: The kinematic model whose URDF, joint names and limits the simulation uses.
        config: Physics, servo and measurement settings.

    Methods mirror :class:`~ippo_ctrl.sim.PyBulletSim`'s: :meth:`set_obstacles`, :meth:`reset_joints`,
    :meth:`set_joint_targets`, :meth:`step`, :meth:`joint_states`, :meth:`link_pose`, :meth:`detect_contacts`,
    :meth:`clearances`; :meth:`measured_state` is what a controller reads; :meth:`tcp_position` is Pinocchio's
    forward kinematics at the joints (a Data of its own; the robot's stays untouched).
    """

    def __init__(self, robot: RobotModel, config: MuJoCoSimConfig = MuJoCoSimConfig()) -> None:
        if not isinstance(config, MuJoCoSimConfig):
            raise ConfigurationError(f"config must be a MuJoCoSimConfig. Got: {type(config).__name__}")
        self.robot = robot
        self.config = config
        self._pin_data = robot.model.createData()
        self._tcp_id = robot.model.getFrameId(robot.tcp_frame)
        self._compile(())
        self._keep_obstacles(())
        self.reset_joints(np.zeros(robot.nq))

    def _compile(self, obstacles: tuple[Obstacle, ...]) -> None:
        """Build and compile the world with geoms of the shapes of ``obstacles`` (at the origin until
        :meth:`_place_obstacles`); the joint state and the servo response's state carry over (if there was a
        model before)."""
        robot = self.robot
        self.spec = build_spec(robot, self.config, obstacles)
        try:
            model: mujoco.MjModel = self.spec.compile()
        except ValueError as exc:
            raise SimError(f"MuJoCo cannot compile {robot.urdf_path} with obstacles {list(obstacles)}: {exc}") from exc
        data = mujoco.MjData(model)
        old = getattr(self, "data", None)
        if old is not None:
            data.qpos[:], data.qvel[:], data.ctrl[:], data.time = old.qpos, old.qvel, old.ctrl, old.time
        self.model, self.data = model, data
        m = model

        def ids(kind: mujoco.mjtObj, names: Sequence[str]) -> np.ndarray:
            return np.array([mujoco.mj_name2id(m, kind, name) for name in names], dtype=int)

        joint_ids = ids(mujoco.mjtObj.mjOBJ_JOINT, robot.joint_names)
        self._qpos, self._qvel = m.jnt_qposadr[joint_ids], m.jnt_dofadr[joint_ids]
        self._pos_ctrl = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, [f"{n}_position" for n in robot.joint_names])
        self._vel_ctrl = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, [f"{n}_velocity" for n in robot.joint_names])
        #: Body index by name (URDF link names; ``world`` is the base's parent; ``obstacle_<i>``).
        self.body_index: dict[str, int] = {m.body(i).name: i for i in range(m.nbody)}
        n = len(obstacles)
        self._keys = tuple(body_key(o) for o in obstacles)
        self._mocap = np.array([m.body_mocapid[self.body_index[f"obstacle_{i}"]] for i in range(n)], int)
        self._obstacle_geoms = ids(mujoco.mjtObj.mjOBJ_GEOM, [f"obstacle_{i}" for i in range(n)])
        self._table_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
        links = set(robot.link_names)
        self._robot_geoms = np.array([g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name in links], int)
        self._table_checked = self._robot_geoms[m.geom_contype[self._robot_geoms] == _TABLE_BIT]
        self._robot_set = frozenset(self._robot_geoms.tolist())
        self._obstacle_of = {int(g): i for i, g in enumerate(self._obstacle_geoms)}
        self._kinematics_stale = True

    # -- scene ------------------------------------------------------------------------------------------------

    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Place static obstacles of any shape (:func:`add_obstacle_geom`). The model is rebuilt when their
        count or geometry changes (``geometry_key``; any half-space is the same plane, placed by its pose), the
        joint state carrying over; else their bodies are moved.

        Raises:
            InvalidInputError: An entry is not an obstacle shape.
        """
        obstacles = check_obstacles(obstacles)
        if tuple(body_key(o) for o in obstacles) != self._keys:
            self._compile(obstacles)
        self._keep_obstacles(obstacles)
        self._place_obstacles()

    def _keep_obstacles(self, obstacles: tuple[Obstacle, ...]) -> None:
        """The obstacles' poses and bounds, for :meth:`_place_obstacles` and :meth:`clearances`."""
        # Kept, also for a ConvexMesh's key (its vertex array's id, valid while the array lives).
        self._obstacles = obstacles
        poses = [obstacle_pose(o) for o in obstacles]
        self._positions = np.array([pos for pos, _ in poses], dtype=float).reshape(-1, 3)
        self._quaternions = np.array([quat for _, quat in poses], dtype=float).reshape(-1, 4)
        self._halfspace = np.array([isinstance(o, HalfSpace) for o in obstacles], dtype=bool)
        self._normals = np.array([getattr(o, "normal", np.zeros(3)) for o in obstacles], dtype=float).reshape(-1, 3)
        self._offsets = np.array([getattr(o, "offset", 0.0) for o in obstacles], dtype=float)
        self._bounds = np.array([0.0 if isinstance(o, HalfSpace) else o.bounding_radius for o in obstacles])

    def _place_obstacles(self) -> None:
        if self._mocap.size:
            self.data.mocap_pos[self._mocap] = self._positions
            self.data.mocap_quat[self._mocap] = self._quaternions
        self._kinematics_stale = True

    # -- commanding -------------------------------------------------------------------------------------------

    def reset_joints(self, q: object, qd: object | None = None, noise_seed: object = None) -> None:
        """Set the joints to ``q`` [rad] with velocities ``qd`` [rad/s] (default 0), not through physics; the
        servos then hold ``q`` (with ``qd`` as their velocity command), no command is pending, the readings
        of the last ``state_delay_cycles`` steps are this state, and the noise restarts from ``noise_seed``
        (anything :func:`numpy.random.default_rng` takes; default ``config.noise_seed``)."""
        q_arr = self.robot.check_q(q)
        qd_arr = np.zeros(self.robot.nq) if qd is None else self.robot.check_q(qd, "qd")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qpos] = q_arr
        self.data.qvel[self._qvel] = qd_arr
        self._place_obstacles()
        mujoco.mj_forward(self.model, self.data)
        self._kinematics_stale = False
        self.data.ctrl[self._pos_ctrl] = q_arr
        self.data.ctrl[self._vel_ctrl] = qd_arr
        servo, dt = self.config.servo, self.config.time_step_s
        self._steps = 0
        self._pending: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        self._command = (q_arr.copy(), qd_arr.copy())
        self._reference = q_arr.copy()
        self._history: deque[RobotState] = deque(maxlen=servo.state_delay_cycles + 1)
        for j in range(servo.state_delay_cycles, -1, -1):
            self._history.append(RobotState(q_arr.copy(), qd_arr.copy(), -j * dt))
        seed = self.config.noise_seed if noise_seed is None else noise_seed
        self._rng = np.random.default_rng(seed)  # type: ignore[arg-type]

    def set_joint_targets(self, q_target: object, qd_target: object | None = None) -> None:
        """Command the servos: position ``q_target`` [rad] and velocity ``qd_target`` [rad/s] (default 0: the
        servo damps the measured speed). The command comes into force ``servo.command_delay_cycles`` physics
        steps after the next (at the next one without delay; the last command given before a step wins) and
        holds until a later one does."""
        q_arr = self.robot.check_q(q_target, "q_target")
        qd_arr = np.zeros(self.robot.nq) if qd_target is None else self.robot.check_q(qd_target, "qd_target")
        self._pending.append((self._steps + self.config.servo.command_delay_cycles, q_arr, qd_arr))

    def command(self, q_target: object, qd_target: object | None = None) -> None:
        """Alias of :meth:`set_joint_targets`."""
        self.set_joint_targets(q_target, qd_target)

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` steps of ``config.time_step_s``, the servo response one period each."""
        if not (isinstance(n, int) and n >= 0):
            raise ConfigurationError(f"n must be an int >= 0. Got: {n!r}")
        m, d, servo, dt = self.model, self.data, self.config.servo, self.config.time_step_s
        for _ in range(n):
            while self._pending and self._pending[0][0] <= self._steps:
                _, q_cmd, qd_cmd = self._pending.popleft()
                self._command = (q_cmd, qd_cmd)
            self._reference, qd_ref = servo.track(self._reference, *self._command, dt)
            d.ctrl[self._pos_ctrl] = self._reference
            d.ctrl[self._vel_ctrl] = qd_ref
            mujoco.mj_step(m, d)
            self._steps += 1
            self._history.append(RobotState(d.qpos[self._qpos].copy(), d.qvel[self._qvel].copy(), d.time))
        if n:
            self._kinematics_stale = True
            if not np.all(np.isfinite(d.qpos)):
                raise SimError("MuJoCo's state diverged (non-finite joint positions); lower kp or time_step_s")

    # -- reading ----------------------------------------------------------------------------------------------

    def joint_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions [rad] and velocities [rad/s] now (exact), each of shape (nq,), in the model's joint
        order."""
        return self.data.qpos[self._qpos].copy(), self.data.qvel[self._qvel].copy()

    def joint_positions(self) -> np.ndarray:
        """Joint positions [rad] now (exact), shape (nq,)."""
        return self.data.qpos[self._qpos].copy()

    def measured_state(self) -> RobotState:
        """What a controller reads: the joints ``servo.state_delay_cycles`` steps ago (positions [rad],
        velocities [rad/s], their time [s]) with the servo response's noise."""
        truth = self._history[0]
        q, qd = self.config.servo.measure(truth.q, truth.qd, self._rng)
        return RobotState(q, qd, truth.t)

    @property
    def reference(self) -> np.ndarray:
        """The servos' position reference [rad], shape (nq,): the lagged command in force."""
        return self._reference.copy()

    @property
    def time_s(self) -> float:
        """Simulated time since the last :meth:`reset_joints` [s]."""
        return float(self.data.time)

    def _kinematics(self) -> None:
        """Body and geom poses at the current joints (``mj_step`` leaves those of the step's start)."""
        if self._kinematics_stale:
            mujoco.mj_kinematics(self.model, self.data)
            self._kinematics_stale = False

    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo's origin [m] and orientation (quaternion x, y, z, w) of the body of URDF link ``link`` now."""
        if link not in self.body_index:
            raise SimError(f"MuJoCo's model has no body {link!r}. Expected one of: {sorted(self.body_index)}")
        self._kinematics()
        i = self.body_index[link]
        w, x, y, z = self.data.xquat[i]
        return self.data.xpos[i].copy(), np.array([x, y, z, w])

    def link_positions(self) -> dict[str, np.ndarray]:
        """MuJoCo's origin [m] of every robot body now, keyed by link name."""
        self._kinematics()
        return {name: self.data.xpos[i].copy() for name, i in self.body_index.items() if name in self.robot.link_names}

    def tcp_position(self, q: object | None = None) -> np.ndarray:
        """TCP position [m], shape (3,): Pinocchio's forward kinematics at ``q`` [rad] (default: the joint
        positions now)."""
        q_arr = self.joint_positions() if q is None else self.robot.check_q(q)
        model = self.robot.model
        pin.forwardKinematics(model, self._pin_data, q_arr)
        return pin.updateFramePlacement(model, self._pin_data, self._tcp_id).translation.copy()

    def detect_contacts(self, tolerance: float = 0.0) -> Contacts:
        """MuJoCo's collision detection at the joints now: the robot's contacts closer than ``tolerance`` [m]
        (negative distance: penetration), by kind."""
        self._kinematics()
        mujoco.mj_collision(self.model, self.data)
        n = self.data.ncon
        if n == 0:
            return Contacts()
        contact = self.data.contact
        obstacles: set[int] = set()
        table = self_collision = False
        for (g1, g2), dist in zip(contact.geom[:n].tolist(), contact.dist[:n].tolist(), strict=True):
            if dist > tolerance:
                continue
            other = g2 if g1 in self._robot_set else g1
            if g1 in self._robot_set and g2 in self._robot_set:
                self_collision = True
            elif other == self._table_geom:
                table = True
            elif other in self._obstacle_of:
                obstacles.add(self._obstacle_of[other])
        return Contacts(tuple(sorted(obstacles)), table, self_collision)

    def clearances(self, max_distance_m: float = 0.1) -> Clearances:
        """Closest distances [m] robot-obstacle (every robot geom) and robot-table (the geoms checked against
        it) at the joints now, by MuJoCo's ``mj_geomDistance`` (negative: penetration); ``inf`` beyond
        ``max_distance_m`` [m]. Geoms whose bounding sphere is farther than that are not queried."""
        if not (math.isfinite(max_distance_m) and max_distance_m > 0.0):
            raise ConfigurationError(f"max_distance_m must be a finite number > 0. Got: {max_distance_m!r}")
        self._kinematics()
        m, d = self.model, self.data
        robot = self._robot_geoms
        centers, bounds = d.geom_xpos[robot], m.geom_rbound[robot]

        def nearest(geoms: np.ndarray, other: int) -> float:
            best = min(
                (mujoco.mj_geomDistance(m, d, int(g), other, max_distance_m, None) for g in geoms), default=math.inf
            )
            return best if best < max_distance_m else math.inf

        # A lower bound of each robot geom's distance to each obstacle: between bounding spheres, or for a
        # half-space from the geom's bounding sphere to the plane.
        diff = centers[:, None, :] - self._positions[None, :, :]
        apart = np.sqrt(np.einsum("gok,gok->go", diff, diff)) - self._bounds[None, :]
        above = centers @ self._normals.T - self._offsets[None, :]
        gaps = np.where(self._halfspace[None, :], above, apart) - bounds[:, None]
        near = gaps <= max_distance_m
        obstacles = tuple(nearest(robot[near[:, i]], int(geom)) for i, geom in enumerate(self._obstacle_geoms))
        checked = self._table_checked
        low = d.geom_xpos[checked, 2] - m.geom_rbound[checked]
        table = nearest(checked[low <= max_distance_m], self._table_geom)
        return Clearances(obstacles, table)

    def close(self) -> None:
        """Nothing to release (MuJoCo's model and data are plain memory); for symmetry with PyBulletSim."""

    def __enter__(self) -> MuJoCoSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
