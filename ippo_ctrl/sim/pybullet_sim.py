"""One PyBullet world: the robot on a table, a target marker and obstacles of any shape.

World layout (PyBullet's world frame is the robot's base frame, z up, [m]):

* the robot from the same URDF Pinocchio loads, fixed base at the origin, inertias from the file;
* a table, a static box whose top is the plane ``z = 0`` the robot stands on, large enough
  (``SimConfig.table_half_extents``) that no pose of the arm reaches past its edge, so it matches the
  half-space ``z <= 0`` of :class:`ippo_ctrl.robot.CollisionModel`;
* a ground plane under the table (scenery: nothing reaches it);
* a target marker (a small visual-only sphere) and static obstacles, one body each
  (:meth:`PyBulletSim.set_obstacles`): spheres, boxes, capsules and cylinders as PyBullet's primitives of the
  same size, convex meshes as PyBullet's hull of their vertices, half-spaces as static planes, point clouds as
  a triangle mesh of their voxel cubes (:func:`obstacle_geometry`).

The URDF writes every collision capsule as a cylinder plus a sphere at each end, whose union is exactly the
capsule Coal uses, so PyBullet's contacts and Coal's distances describe the same geometry. Contacts are
checked for the same pairs as Coal's: robot-obstacle (every link), robot-table (all but the links that stand
on the table by design) and self-collision (wrist and tool against base, shoulder and upper arm); every other
pair of robot links is filtered out (neighbouring capsules overlap at the joints by construction).

Joints are position-controlled with the model's effort limits as the motor forces and its velocity limits as
PyBullet's joint velocity clamp. :meth:`PyBulletSim.move_to` spreads a joint-space move over several physics
steps along a straight line (the way a 500 Hz controller receives interpolated set-points); with
``position_gain = velocity_gain = 1`` each motor asks for exactly the velocity that reaches its set-point in
one step, so the joints follow the line unless an effort or velocity limit or a contact holds them back.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple
from xml.etree import ElementTree

import numpy as np
import pinocchio as pin
import pybullet as p

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError, IppoCtrlError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene import PointCloud
from ippo_ctrl.scene.shapes import Box, Capsule, ConvexMesh, Cylinder, HalfSpace, Obstacle, Sphere, check_obstacles

#: Colours (RGBA) of the scenery.
TARGET_RGBA = (0.1, 0.8, 0.1, 0.9)
OBSTACLE_RGBA = (0.85, 0.15, 0.1, 1.0)
TABLE_RGBA = (0.55, 0.42, 0.3, 1.0)
#: Half size [m] of the square slab that shows a half-space's boundary (its collision shape is unbounded).
HALFSPACE_VISUAL_HALF_SIZE = 1.0
#: Thickness [m] of that slab, drawn on the solid side of the boundary.
HALFSPACE_VISUAL_THICKNESS = 0.01
_Z = np.array([0.0, 0.0, 1.0])


class SimError(IppoCtrlError, RuntimeError):
    """PyBullet refused a request (no display for the GUI, a file it cannot load)."""


@dataclass(frozen=True)
class SimConfig:
    """Physics settings of a :class:`PyBulletSim`.

    Attributes:
        time_step_s: One physics step [s]. PyBullet's default is 1/240 s; the envs use 1/80 s (4 steps per
            0.05 s env step), which keeps the motors and contacts stable at a third of the cost.
        solver_iterations: Constraint-solver iterations per physics step (PyBullet's default 50). Fewer
            leave up to ~3e-4 rad of coupling error between the joints after a 0.05 rad move.
        gravity: Gravitational acceleration along -z [m/s^2].
        position_gain, velocity_gain: PyBullet's motor gains (its ``positionGain``/``velocityGain``), in
            (0, 1]. 1 and 1 ask for the velocity that reaches the set-point in one physics step.
        table_half_extents: Half sizes of the table box [m]; its top is at z = 0.
        table_height: Distance from the table top down to the ground plane [m] (scenery only).
    """

    time_step_s: float = 1.0 / 80.0
    solver_iterations: int = 50
    gravity: float = 9.81
    position_gain: float = 1.0
    velocity_gain: float = 1.0
    table_half_extents: tuple[float, float] = (1.5, 1.5)
    table_height: float = 0.75

    def __post_init__(self) -> None:
        if not (np.isfinite(self.time_step_s) and 0.0 < self.time_step_s <= 0.05):
            raise ConfigurationError(f"SimConfig.time_step_s must be in (0, 0.05] s. Got: {self.time_step_s!r}")
        if not (isinstance(self.solver_iterations, int) and self.solver_iterations >= 1):
            raise ConfigurationError(
                f"SimConfig.solver_iterations must be an int >= 1. Got: {self.solver_iterations!r}"
            )
        if not (np.isfinite(self.gravity) and self.gravity >= 0.0):
            raise ConfigurationError(f"SimConfig.gravity must be a finite number >= 0. Got: {self.gravity!r}")
        for name in ("position_gain", "velocity_gain"):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0.0 < value <= 1.0):
                raise ConfigurationError(f"SimConfig.{name} must be in (0, 1]. Got: {value!r}")
        if len(self.table_half_extents) != 2 or not all(h > 0.0 for h in self.table_half_extents):
            raise ConfigurationError(
                f"SimConfig.table_half_extents must be two sizes > 0 [m]. Got: {self.table_half_extents!r}"
            )
        if not self.table_height > 0.0:
            raise ConfigurationError(f"SimConfig.table_height must be > 0. Got: {self.table_height!r}")


class Clearances(NamedTuple):
    """Closest distances between the robot and the world, from PyBullet's own geometry
    (:meth:`PyBulletSim.clearances`); a check independent of Coal.

    Attributes:
        obstacles: Smallest surface distance [m] between the robot and each obstacle, in obstacle order;
            ``inf`` when farther than the query's ``max_distance_m``, negative when they overlap.
        table: Smallest surface distance [m] between the links checked against the table and its top.
    """

    obstacles: tuple[float, ...] = ()
    table: float = math.inf

    @property
    def obstacle(self) -> float:
        """The smallest of :attr:`obstacles` [m] (``inf`` without obstacles or none in range)."""
        return min(self.obstacles, default=math.inf)


class Contacts(NamedTuple):
    """The robot's contacts after the last physics step (or :meth:`PyBulletSim.detect_contacts`).

    Attributes:
        obstacles: Indices of the obstacles the robot touches, ascending.
        table: Whether a link (other than base and shoulder) touches the table.
        self_collision: Whether the wrist or tool touches the base, shoulder or upper arm.
    """

    obstacles: tuple[int, ...] = ()
    table: bool = False
    self_collision: bool = False

    @property
    def any(self) -> bool:
        """Whether there is any contact at all."""
        return bool(self.obstacles) or self.table or self.self_collision


class _ObstacleBody(NamedTuple):
    """An obstacle's PyBullet body and the :func:`body_key` it was made for."""

    body: int
    key: tuple


def body_key(obstacle: Obstacle) -> tuple:
    """What an obstacle's PyBullet body depends on beyond its pose: the obstacle's ``geometry_key``, and for
    a half-space only its kind (its plane is placed by a pose, :func:`obstacle_pose`)."""
    return ("halfspace",) if isinstance(obstacle, HalfSpace) else obstacle.geometry_key


def obstacle_pose(obstacle: Obstacle) -> tuple[list[float], list[float]]:
    """The base position [m] and orientation (quaternion x, y, z, w) of an obstacle's body: its ``center`` and
    ``rotation``; for a half-space the point of its boundary nearest the origin, turned so that the body's z
    axis is the outward normal."""
    if isinstance(obstacle, HalfSpace):
        quaternion = pin.Quaternion.FromTwoVectors(_Z, np.asarray(obstacle.normal))
        return obstacle.center.tolist(), quaternion.coeffs().tolist()
    return obstacle.center.tolist(), pin.Quaternion(np.asarray(obstacle.rotation)).coeffs().tolist()


def obstacle_geometry(obstacle: Obstacle) -> tuple[dict[str, Any], dict[str, Any]]:
    """The keyword arguments of ``createCollisionShape`` and ``createVisualShape`` for an obstacle, in its
    body's frame (:func:`obstacle_pose`).

    PyBullet's conventions, measured with closest-point queries: a capsule's ``height`` is the length of its
    segment between the cap centres (:attr:`Capsule.length`), a cylinder's is its full length, a box takes
    half extents. A convex mesh is PyBullet's convex hull of the vertices; a half-space is a ``GEOM_PLANE``
    (Bullet's static plane, the solid below it) whose normal is the body's z axis, shown as a slab of
    :data:`HALFSPACE_VISUAL_HALF_SIZE`. Spheres, capsules and planes are exact; PyBullet's 1 mm collision
    margin rounds a box's and a cylinder's edges (distances near them up to 0.7 mm more than the exact ones)
    and grows a mesh's hull (distances 1 mm less). A point cloud is a static concave mesh of its voxel cubes.
    """
    if isinstance(obstacle, Sphere):
        args: dict[str, Any] = {"shapeType": p.GEOM_SPHERE, "radius": obstacle.radius}
        return args, dict(args)
    if isinstance(obstacle, Box):
        args = {"shapeType": p.GEOM_BOX, "halfExtents": (obstacle.size / 2).tolist()}
        return args, dict(args)
    if isinstance(obstacle, Capsule):
        if obstacle.length == 0.0:
            args = {"shapeType": p.GEOM_SPHERE, "radius": obstacle.radius}
            return args, dict(args)
        collision = {"shapeType": p.GEOM_CAPSULE, "radius": obstacle.radius, "height": obstacle.length}
        return collision, {"shapeType": p.GEOM_CAPSULE, "radius": obstacle.radius, "length": obstacle.length}
    if isinstance(obstacle, Cylinder):
        collision = {"shapeType": p.GEOM_CYLINDER, "radius": obstacle.radius, "height": obstacle.length}
        return collision, {"shapeType": p.GEOM_CYLINDER, "radius": obstacle.radius, "length": obstacle.length}
    if isinstance(obstacle, ConvexMesh):
        vertices = obstacle.vertices.tolist()
        collision = {"shapeType": p.GEOM_MESH, "vertices": vertices}
        return collision, {"shapeType": p.GEOM_MESH, "vertices": vertices, "indices": obstacle.faces.ravel().tolist()}
    if isinstance(obstacle, PointCloud):  # its cubes (PointCloud.cube_mesh): a compound holds 16 spheres at most
        vertices, faces = obstacle.cube_mesh()
        mesh = {"shapeType": p.GEOM_MESH, "vertices": vertices.tolist(), "indices": faces.ravel().tolist()}
        return {**mesh, "flags": p.GEOM_FORCE_CONCAVE_TRIMESH}, mesh
    if isinstance(obstacle, HalfSpace):
        half = HALFSPACE_VISUAL_HALF_SIZE
        t = HALFSPACE_VISUAL_THICKNESS
        visual = {
            "shapeType": p.GEOM_BOX,
            "halfExtents": [half, half, t / 2],
            "visualFramePosition": [0.0, 0.0, -t / 2],
        }
        return {"shapeType": p.GEOM_PLANE, "planeNormal": [0.0, 0.0, 1.0]}, visual
    raise InvalidInputError(f"not an obstacle shape: {type(obstacle).__name__}")


def _links_without_inertia(urdf_path: Path) -> list[str]:
    """Names of the URDF's links that have no ``<inertial>`` element."""
    try:
        root = ElementTree.parse(urdf_path).getroot()
    except (OSError, ElementTree.ParseError) as exc:
        raise SimError(f"cannot read {urdf_path}: {exc}") from exc
    return [link.get("name", "") for link in root.iter("link") if link.find("inertial") is None]


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level stdout (PyBullet's URDF importer prints warnings for links without inertia)."""
    fd = 1  # the C library writes to descriptor 1 whatever sys.stdout is (pytest replaces it, for one)
    try:
        sys.stdout.flush()
        saved = os.dup(fd)
    except (OSError, ValueError):
        yield
        return
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


class PyBulletSim:
    """A PyBullet world with the robot, table, plane, target marker and obstacles (:mod:`ippo_ctrl.scene.shapes`).

    Args:
        robot: The kinematic model whose URDF, joint names and limits the simulation uses.
        gui: Open PyBullet's GUI (needs a display) instead of the headless DIRECT mode.
        config: Physics settings.

    Each instance owns one physics client; :meth:`close` (or the context manager) disconnects it. Joint
    values are in [rad], positions in [m], in the robot's base frame = PyBullet's world frame.
    """

    def __init__(self, robot: RobotModel, gui: bool = False, config: SimConfig = SimConfig()) -> None:
        self.robot = robot
        self.config = config
        self.gui = bool(gui)
        if self.gui and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            # PyBullet would end the whole process ("cannot connect to X server"); fail politely instead.
            raise SimError("the PyBullet GUI needs a display. Got: DISPLAY unset; use DIRECT (gui=False)")
        client = p.connect(p.GUI if self.gui else p.DIRECT)
        if client < 0:
            raise SimError(f"cannot connect to PyBullet in {'GUI' if gui else 'DIRECT'} mode (is there a display?)")
        self.client: int = client
        self._closed = False
        try:
            self._build()
        except Exception:
            self.close()
            raise

    # -- construction -----------------------------------------------------------------------------------------

    def _build(self) -> None:
        cid, cfg = self.client, self.config
        if self.gui:
            p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=cid)
        p.setGravity(0.0, 0.0, -cfg.gravity, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=cfg.time_step_s,
            numSubSteps=1,
            numSolverIterations=cfg.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=cid,
        )
        flags = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_SELF_COLLISION
        with _quiet_stdout():
            body = p.loadURDF(
                str(self.robot.urdf_path), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], useFixedBase=True, flags=flags,
                physicsClientId=cid,
            )  # fmt: skip
        if body < 0:
            raise SimError(f"PyBullet cannot load {self.robot.urdf_path}")
        self.body: int = body

        # Link and joint indices by name (link index = index of the joint that carries it; the base is -1).
        self.link_index: dict[str, int] = {p.getBodyInfo(body, physicsClientId=cid)[0].decode(): -1}
        joint_index: dict[str, int] = {}
        for j in range(p.getNumJoints(body, physicsClientId=cid)):
            info = p.getJointInfo(body, j, physicsClientId=cid)
            joint_index[info[1].decode()] = j
            self.link_index[info[12].decode()] = j
        for name in _links_without_inertia(self.robot.urdf_path):
            if self.link_index.get(name, -1) >= 0:
                # PyBullet gives a frame without <inertial> (tool0) 1 kg; Pinocchio gives it none. Match Pinocchio.
                p.changeDynamics(body, self.link_index[name], mass=1e-6, localInertiaDiagonal=[1e-9] * 3,
                                 physicsClientId=cid)  # fmt: skip
        missing = [name for name in self.robot.joint_names if name not in joint_index]
        if missing:
            raise SimError(f"PyBullet's model lacks joints {missing}. Expected: {list(self.robot.joint_names)}")
        self.joint_indices: tuple[int, ...] = tuple(joint_index[name] for name in self.robot.joint_names)
        self._joint_list = list(self.joint_indices)
        self._link_by_index = {index: name for name, index in self.link_index.items()}
        limits = self.robot.limits
        self._forces = limits.effort.tolist()
        self._kp = [cfg.position_gain] * self.robot.nq
        self._kd = [cfg.velocity_gain] * self.robot.nq
        for j, v_max in zip(self.joint_indices, limits.velocity.tolist(), strict=True):
            p.changeDynamics(
                body, j, maxJointVelocity=v_max, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                physicsClientId=cid,
            )  # fmt: skip

        # Scenery: table (top at z = 0) and the ground plane under it.
        hx, hy = cfg.table_half_extents
        hz = cfg.table_height / 2
        table_shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[hx, hy, hz], physicsClientId=cid)
        table_visual = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[hx, hy, hz], rgbaColor=TABLE_RGBA, physicsClientId=cid
        )
        self.table: int = p.createMultiBody(0.0, table_shape, table_visual, [0.0, 0.0, -hz], physicsClientId=cid)
        plane_shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        plane_visual = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[3 * hx, 3 * hy, 0.001], rgbaColor=(0.85, 0.85, 0.85, 1), physicsClientId=cid
        )
        self.plane: int = p.createMultiBody(
            0.0, plane_shape, plane_visual, [0.0, 0.0, -cfg.table_height], physicsClientId=cid
        )
        target_visual = p.createVisualShape(p.GEOM_SPHERE, radius=0.02, rgbaColor=TARGET_RGBA, physicsClientId=cid)
        self.target_marker: int = p.createMultiBody(0.0, -1, target_visual, [0.0, 0.0, -1.0], physicsClientId=cid)

        # Collision filters: the pairs Coal checks, no others.
        layout = self.robot.collision_layout
        self._table_exempt = frozenset(self.link_index[name] for name in layout.table_exempt if name in self.link_index)
        for link in self._table_exempt:
            p.setCollisionFilterPair(body, self.table, link, -1, 0, physicsClientId=cid)
        for link in self.link_index.values():
            p.setCollisionFilterPair(body, self.plane, link, -1, 0, physicsClientId=cid)
        links = sorted(self.link_index.items(), key=lambda item: item[1])
        for i, (name_a, a) in enumerate(links):
            for name_b, b in links[i + 1 :]:
                if not layout.checks_self(name_a, name_b):
                    p.setCollisionFilterPair(body, body, a, b, 0, physicsClientId=cid)

        self._obstacle_bodies: list[_ObstacleBody] = []
        self._obstacles: tuple[Obstacle, ...] = ()
        self._obstacle_index: dict[int, int] = {}
        self.reset_joints(np.zeros(self.robot.nq))

    # -- scene ------------------------------------------------------------------------------------------------

    def set_target(self, target: object) -> None:
        """Place the target marker at ``target`` [m] (visual only: it collides with nothing)."""
        t = _validate.vector(target, 3, "target")
        p.resetBasePositionAndOrientation(self.target_marker, t.tolist(), [0, 0, 0, 1], physicsClientId=self.client)

    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Place the obstacles, each a static body (:func:`obstacle_geometry`), in obstacle order.

        An obstacle with the geometry of the body already at its index (:func:`body_key`: same kind and
        size) moves that body (``resetBasePositionAndOrientation``, no new body); any other gets a new body,
        and bodies beyond the new count are removed.

        Raises:
            InvalidInputError: An entry is not an obstacle shape.
        """
        obstacles = check_obstacles(obstacles)
        cid = self.client
        bodies = self._obstacle_bodies
        for i, obs in enumerate(obstacles):
            key = body_key(obs)
            if i < len(bodies) and bodies[i].key == key:
                position, quaternion = obstacle_pose(obs)
                p.resetBasePositionAndOrientation(bodies[i].body, position, quaternion, physicsClientId=cid)
                continue
            if i < len(bodies):
                self._remove_obstacle_body(bodies[i])
                bodies[i] = self._make_obstacle_body(obs, key)
            else:
                bodies.append(self._make_obstacle_body(obs, key))
        for extra in bodies[len(obstacles) :]:
            self._remove_obstacle_body(extra)
        del bodies[len(obstacles) :]
        # The obstacles are kept: a ConvexMesh's key is its vertex array's id, valid while the array lives.
        self._obstacles = obstacles
        self._obstacle_index = {b.body: i for i, b in enumerate(bodies)}

    @property
    def obstacle_bodies(self) -> tuple[int, ...]:
        """PyBullet's body id of each obstacle, in obstacle order."""
        return tuple(b.body for b in self._obstacle_bodies)

    def _make_obstacle_body(self, obstacle: Obstacle, key: tuple) -> _ObstacleBody:
        cid = self.client
        collision_args, visual_args = obstacle_geometry(obstacle)
        shape = p.createCollisionShape(**collision_args, physicsClientId=cid)
        visual = p.createVisualShape(**visual_args, rgbaColor=OBSTACLE_RGBA, physicsClientId=cid)
        if shape < 0 or visual < 0:
            raise SimError(f"PyBullet cannot make a body for {obstacle!r}")
        position, quaternion = obstacle_pose(obstacle)
        body = p.createMultiBody(0.0, shape, visual, position, quaternion, physicsClientId=cid)
        # The table and the plane are static too, so PyBullet never pairs them with an obstacle.
        return _ObstacleBody(body, key)

    def _remove_obstacle_body(self, entry: _ObstacleBody) -> None:
        p.removeBody(entry.body, physicsClientId=self.client)

    # -- joints -----------------------------------------------------------------------------------------------

    def reset_joints(self, q: object, qd: object | None = None) -> None:
        """Set the joints to ``q`` [rad] with velocities ``qd`` [rad/s] (default 0), not through physics; the
        motors then hold ``q``."""
        q_arr = self.robot.check_q(q)
        qd_arr = np.zeros(self.robot.nq) if qd is None else self.robot.check_q(qd, "qd")
        p.resetJointStatesMultiDof(
            self.body, self._joint_list, [[v] for v in q_arr.tolist()], [[v] for v in qd_arr.tolist()],
            physicsClientId=self.client,
        )  # fmt: skip
        self.set_joint_targets(q_arr)

    def set_joint_targets(self, q_target: object, qd_target: object | None = None) -> None:
        """Command position set-points [rad]; the motors chase them during the following physics steps.

        ``qd_target`` [rad/s] (default: none) is PyBullet's ``targetVelocity``: each motor then asks for
        ``kp (q_target - q) / dt + kd (qd_target - qd)`` on top of the velocity it has, so with the default
        gains of 1 a joint ends a step ``qd_target * dt`` *past* ``q_target`` (measured: a 1.5e-3 rad lead at
        0.8 rad/s and 2 ms steps, against 1e-6 rad without it). Without ``qd_target`` the motor asks for the
        velocity that lands on ``q_target`` in one step.
        """
        q_arr = self.robot.check_q(q_target, "q_target")
        if qd_target is None:
            self._command(q_arr.tolist())
        else:
            self._command(q_arr.tolist(), self.robot.check_q(qd_target, "qd_target").tolist())

    def _command(self, targets: list[float], velocities: list[float] | None = None) -> None:
        if velocities is None:
            p.setJointMotorControlArray(
                self.body, self._joint_list, p.POSITION_CONTROL, targetPositions=targets, forces=self._forces,
                positionGains=self._kp, velocityGains=self._kd, physicsClientId=self.client,
            )  # fmt: skip
        else:
            p.setJointMotorControlArray(
                self.body, self._joint_list, p.POSITION_CONTROL, targetPositions=targets,
                targetVelocities=velocities, forces=self._forces, positionGains=self._kp, velocityGains=self._kd,
                physicsClientId=self.client,
            )  # fmt: skip

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` steps of ``config.time_step_s``."""
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)

    def move_to(self, q_target: object, steps: int, start: object | None = None) -> None:
        """Move toward ``q_target`` [rad] over ``steps`` physics steps: set-point ``k`` of ``steps`` lies
        ``k / steps`` of the way along the line from ``start`` [rad] (default: the joint positions now) to
        ``q_target``; the last one is ``q_target`` itself."""
        goal = self.robot.check_q(q_target, "q_target")
        if steps < 1:
            raise ConfigurationError(f"steps must be >= 1. Got: {steps}")
        start = self.joint_positions() if start is None else self.robot.check_q(start, "start")
        delta = goal - start
        cid = self.client
        for k in range(1, steps + 1):
            self._command((start + (k / steps) * delta).tolist() if k < steps else goal.tolist())
            p.stepSimulation(physicsClientId=cid)

    def joint_positions(self) -> np.ndarray:
        """Joint positions [rad], shape (nq,), in the model's joint order."""
        return np.array([s[0] for s in p.getJointStates(self.body, self._joint_list, physicsClientId=self.client)])

    def joint_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions [rad] and velocities [rad/s], each of shape (nq,)."""
        states = p.getJointStates(self.body, self._joint_list, physicsClientId=self.client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    # -- reading the world ------------------------------------------------------------------------------------

    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """Origin [m] and orientation (quaternion x, y, z, w) of the URDF frame of ``link``."""
        index = self.link_index[_validate.known_name(link, self.link_index, "link")]
        if index == -1:
            # PyBullet reports the base's centre of mass; take the URDF frame back out of it.
            com_pos, com_quat = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
            local_pos, local_quat = p.getDynamicsInfo(self.body, -1, physicsClientId=self.client)[3:5]
            inv_pos, inv_quat = p.invertTransform(local_pos, local_quat)
            pos, quat = p.multiplyTransforms(com_pos, com_quat, inv_pos, inv_quat)
        else:
            state = p.getLinkState(self.body, index, computeForwardKinematics=True, physicsClientId=self.client)
            pos, quat = state[4], state[5]
        return np.array(pos), np.array(quat)

    def link_positions(self) -> dict[str, np.ndarray]:
        """Origin [m] of every link's URDF frame, keyed by link name."""
        return {name: self.link_pose(name)[0] for name in self.link_index}

    def detect_contacts(self) -> Contacts:
        """Run collision detection at the current state (e.g. after :meth:`reset_joints`) and read it."""
        p.performCollisionDetection(physicsClientId=self.client)
        return self.contacts()

    def contacts(self, tolerance: float = 0.0) -> Contacts:
        """The robot's contacts found by the last physics step, counting points closer than ``tolerance``
        [m] (PyBullet also reports points a little apart, up to its contact-breaking threshold)."""
        points = p.getContactPoints(bodyA=self.body, physicsClientId=self.client)
        if not points:
            return Contacts()
        obstacles: set[int] = set()
        table = self_collision = False
        for point in points:
            if point[8] > tolerance:
                continue
            other = point[2]
            if other == self.body:
                self_collision = True
            elif other == self.table:
                table = True
            elif other in self._obstacle_index:
                obstacles.add(self._obstacle_index[other])
        return Contacts(tuple(sorted(obstacles)), table, self_collision)

    def clearances(self, max_distance_m: float = 0.1) -> Clearances:
        """Closest distances [m] robot-obstacle (every link) and robot-table (the links Coal checks against
        it), by PyBullet's ``getClosestPoints`` at the current state; pairs farther than ``max_distance_m``
        [m] are not searched (PyBullet's cost grows with it: ~30 us for three obstacles at 0.05 m)."""
        if not (math.isfinite(max_distance_m) and max_distance_m > 0.0):
            raise ConfigurationError(f"max_distance_m must be a finite number > 0. Got: {max_distance_m!r}")
        cid, body = self.client, self.body
        obstacles = []
        for other in self._obstacle_bodies:
            points = p.getClosestPoints(body, other.body, max_distance_m, physicsClientId=cid)
            obstacles.append(min((pt[8] for pt in points), default=math.inf))
        points = p.getClosestPoints(body, self.table, max_distance_m, physicsClientId=cid)
        # getClosestPoints ignores the collision filters: leave out the links that stand on the table.
        table = min((pt[8] for pt in points if pt[3] not in self._table_exempt), default=math.inf)
        return Clearances(tuple(obstacles), table)

    # -- images -----------------------------------------------------------------------------------------------

    def render(
        self,
        width: int = 480,
        height: int = 360,
        target: Sequence[float] = (0.0, -0.35, 0.15),
        distance: float = 1.5,
        yaw_deg: float = 45.0,
        pitch_deg: float = -30.0,
        fov_deg: float = 50.0,
    ) -> np.ndarray:
        """An RGB image, shape (height, width, 3) uint8, from PyBullet's TinyRenderer (needs no display).

        The camera looks at ``target`` [m] from ``distance`` [m] at ``yaw_deg``/``pitch_deg`` [deg].
        """
        if width < 1 or height < 1:
            raise ConfigurationError(f"image size must be >= 1 pixel. Got: {width} x {height}")
        view = p.computeViewMatrixFromYawPitchRoll(list(target), distance, yaw_deg, pitch_deg, 0.0, 2)
        projection = p.computeProjectionMatrixFOV(fov_deg, width / height, 0.05, 10.0)
        _, _, rgba, _, _ = p.getCameraImage(
            width, height, view, projection, renderer=p.ER_TINY_RENDERER, physicsClientId=self.client
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()

    # -- lifetime ---------------------------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has disconnected the client."""
        return self._closed

    def close(self) -> None:
        """Disconnect from PyBullet (idempotent)."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(p.error):
                p.disconnect(physicsClientId=self.client)

    def __enter__(self) -> PyBulletSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()
