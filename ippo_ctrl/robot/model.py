"""The kinematic model of a shipped UR arm (or any URDF of revolute joints) on Pinocchio: forward kinematics,
Jacobians and joint limits.

A shipped model is loaded from ``robots/<model>/<name>.urdf``, the same file PyBullet loads, so simulation and
control agree on every link frame. All positions are in the robot's base frame [m]; joint values in [rad].

A ``RobotModel`` owns one Pinocchio ``Data`` and is therefore not thread-safe: give each thread its own
(``RobotModel.from_name`` is cheap).
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ippo_ctrl import _validate
from ippo_ctrl._resources import data_dir
from ippo_ctrl.exceptions import DataFileError, InvalidInputError
from ippo_ctrl.robot.geometry import CapsuleGeometry, CollisionLayout


class ShippedRobot(NamedTuple):
    """Where a shipped robot's description lives: ``robots/<folder>/<urdf>``, its TCP frame, and the tool on its
    flange (``None`` for the bare arm, TCP ``tool0``)."""

    folder: str
    urdf: str
    tcp_frame: str
    gripper: str | None


def _shipped_robots() -> dict[str, ShippedRobot]:
    """Every robot in ``robots/``: each folder with a ``limits.json`` is an arm (``"ur10e"``), and each tool that
    file lists is a variant of it (``"ur10e_2f140"``)."""
    try:
        root = data_dir("robots")
    except DataFileError:
        return {}
    robots = {}
    for limits in sorted(root.glob("*/limits.json")):
        arm = limits.parent.name
        robots[arm] = ShippedRobot(arm, f"{arm}.urdf", "tool0", None)
        try:
            grippers = json.loads(limits.read_text()).get("grippers", {})
        except (OSError, ValueError):
            continue  # RobotModel reports the broken file when the arm is loaded
        for gripper, spec in sorted(grippers.items()):
            robots[f"{arm}_{gripper}"] = ShippedRobot(arm, f"{arm}_{gripper}.urdf", str(spec["tcp_frame"]), gripper)
    return robots


def _urdf_robots() -> dict[str, Path]:
    """Arms whose URDF comes from another package: each ``robots/<name>/robot.json`` (read by :meth:`from_name`)."""
    try:
        root = data_dir("robots")
    except DataFileError:
        return {}
    return {path.parent.name: path for path in sorted(root.glob("*/robot.json"))}


#: Arms loaded by name from another package's URDF (``robots/<name>/robot.json``): ``"panda"`` (the Franka
#: Emika Panda of ``example-robot-data``, the ``panda`` extra).
URDF_ROBOTS: dict[str, Path] = _urdf_robots()

#: Robot descriptions that ship with the package, by name: the UR e-Series arms (``"ur3e"``, ``"ur5e"``,
#: ``"ur10e"``, ``"ur16e"``, ``"ur20"``, ``"ur30"``) and each with each shipped tool (``"ur5e_2f140"``, ...).
ROBOTS: dict[str, ShippedRobot] = _shipped_robots()

#: UR's joint names, base to wrist.
JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)


@dataclass(frozen=True, eq=False)
class JointLimits:
    """Per-joint limits, each of shape (nq,).

    Attributes:
        lower, upper: Position range [rad].
        velocity: Speed limit [rad/s] (UR's, such as 180 deg/s on every UR5e joint).
        acceleration: Our default acceleration limit [rad/s^2] (UR publishes none).
        jerk: Our default jerk limit [rad/s^3].
        effort: Torque limit [N m].
    """

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    effort: np.ndarray

    def __post_init__(self) -> None:
        n = np.asarray(self.lower).shape[0]
        for name in ("lower", "upper", "velocity", "acceleration", "jerk", "effort"):
            arr = _validate.vector(getattr(self, name), n, f"JointLimits.{name}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if np.any(self.lower >= self.upper):
            raise InvalidInputError(
                f"JointLimits.lower must be below upper. Got: {self.lower.tolist()} vs {self.upper.tolist()}"
            )
        for name in ("velocity", "acceleration", "jerk", "effort"):
            if np.any(getattr(self, name) <= 0):
                raise InvalidInputError(f"JointLimits.{name} must be > 0. Got: {getattr(self, name)}")


class RobotModel:
    """Kinematics of one robot description: a shipped robot (:meth:`from_name`) or any arm of revolute joints
    from its URDF (:meth:`from_urdf`).

    Args:
        urdf_path: The URDF to load (revolute joints only).
        limits_path: JSON with the acceleration and jerk limits, the collision capsules (the arm's under
            ``"capsules"``, each tool's under ``"grippers"``) and the collision layout (``"collision"``, see
            :class:`CollisionLayout`), written with the URDF by ``robots/make_urdf.py``.
        tcp_frame: Name of the frame whose origin is the tool centre point.
        gripper: The tool of ``limits_path``'s ``"grippers"`` that the URDF carries on its flange, whose
            capsules join the arm's; ``None`` for the bare arm.
    """

    def __init__(self, urdf_path: Path, limits_path: Path, tcp_frame: str, gripper: str | None = None) -> None:
        if not Path(urdf_path).is_file():
            raise DataFileError(f"URDF not found: {urdf_path}")
        try:
            spec = json.loads(Path(limits_path).read_text())
            accel, jerk = spec["acceleration"], spec["jerk"]
            grippers = spec.get("grippers", {})
            if gripper is not None:
                _validate.known_name(gripper, grippers, f"gripper of {limits_path}")
            capsules = [
                CapsuleGeometry(c["link"], c["name"], tuple(c["a"]), tuple(c["b"]), float(c["radius"]))
                for c in (*spec["capsules"], *(grippers[gripper]["capsules"] if gripper is not None else ()))
            ]
            layout = CollisionLayout.from_json(spec["collision"])
            home = spec["home"]
        except (OSError, KeyError, TypeError, ValueError) as exc:
            raise DataFileError(f"cannot read limits and capsules from {limits_path}: {exc}") from exc
        model = pin.buildModelFromUrdf(str(urdf_path))
        self._setup(model, Path(urdf_path), tcp_frame, accel, jerk, capsules, layout, home)

    def _setup(
        self,
        model: pin.Model,
        urdf_path: Path,
        tcp_frame: str,
        acceleration: object,
        jerk: object,
        capsules: list[CapsuleGeometry],
        layout: CollisionLayout,
        home: object = None,
    ) -> None:
        self.urdf_path = urdf_path
        self.model: pin.Model = model
        self.data: pin.Data = model.createData()
        self.nq: int = model.nq
        self.joint_names: tuple[str, ...] = tuple(model.names[1:])
        self.frame_names: tuple[str, ...] = tuple(f.name for f in model.frames)
        self.link_names: tuple[str, ...] = tuple(f.name for f in model.frames if f.type == pin.FrameType.BODY)
        self.tcp_frame = _validate.known_name(tcp_frame, self.frame_names, "TCP frame")
        self._tcp_id = model.getFrameId(tcp_frame)
        self.limits = JointLimits(
            lower=model.lowerPositionLimit.copy(),
            upper=model.upperPositionLimit.copy(),
            velocity=model.velocityLimit.copy(),
            acceleration=acceleration,
            jerk=jerk,
            effort=model.effortLimit.copy(),
        )
        #: A start configuration [rad], shape (nq,): the shipped UR arms' paper start pose, a ``robot.json``'s
        #: ``home``, else the middle of each joint's range.
        self.home: np.ndarray = (
            (self.limits.lower + self.limits.upper) / 2 if home is None else _validate.vector(home, self.nq, "home")
        )
        self.home.setflags(write=False)
        #: Collision capsules of the links present in this model, in URDF order.
        self.capsules: tuple[CapsuleGeometry, ...] = tuple(c for c in capsules if c.link in self.link_names)
        #: Which capsule pairs the collision model checks (:class:`CollisionLayout`).
        self.collision_layout = layout
        #: ``frame_support[f, i]`` is 1 when velocity ``i`` moves frame ``f`` (its joint supports the frame), else
        #: 0: a world-frame joint Jacobian times this row is the frame's Jacobian (the distance rows use it).
        self.frame_support = np.zeros((len(model.frames), model.nv))
        for f, frame in enumerate(model.frames):
            for j in model.supports[frame.parentJoint]:
                if j > 0:
                    self.frame_support[f, model.idx_vs[j] : model.idx_vs[j] + model.nvs[j]] = 1.0

    @classmethod
    def from_urdf(
        cls, path: str | Path, srdf: str | Path | None = None, tcp_frame: str | None = None, **options: object
    ) -> RobotModel:
        """Any arm of revolute joints from its URDF (and SRDF).

        ``options``: ``home`` (a start configuration [rad]; default the middle of each joint's range) and
        everything :func:`ippo_ctrl.robot.urdf.read` takes: ``acceleration`` and ``jerk`` (the limits a URDF
        cannot hold), ``collision`` (capsules instead of the URDF's shapes), ``locked_joints``,
        ``package_dirs``, ``samples``, ``seed``.
        """
        from ippo_ctrl.robot import urdf

        home = options.pop("home", None)
        arm = urdf.read(path, srdf, tcp_frame, **options)  # type: ignore[arg-type]
        robot = cls.__new__(cls)
        robot._setup(arm.model, arm.path, arm.tcp_frame, arm.acceleration, arm.jerk, arm.capsules, arm.layout, home)
        return robot

    @classmethod
    def from_name(cls, name: str = "ur5e", gripper: str | None = None) -> RobotModel:
        """Load a shipped robot (:data:`ROBOTS`, :data:`URDF_ROBOTS`).

        Args:
            name: A UR e-Series arm, ``"ur3e"``, ``"ur5e"``, ``"ur10e"``, ``"ur16e"``, ``"ur20"`` or ``"ur30"``
                (TCP at the flange, ``tool0``), or an arm with its tool, such as ``"ur5e_2f140"``; or
                ``"panda"``, the Franka Emika Panda with its hand (TCP ``panda_hand_tcp``, fingers locked open;
                the ``panda`` extra).
            gripper: A tool for the arm ``name``: ``"2f140"`` (a Robotiq 2F-140-sized gripper, TCP ``tcp``
                0.20 m past the flange). ``from_name("ur10e", gripper="2f140")`` is ``from_name("ur10e_2f140")``.
        """
        if name in URDF_ROBOTS and gripper is None:
            return cls._from_robot_json(name, URDF_ROBOTS[name])
        if gripper is not None:
            arms = [robot for robot, shipped in ROBOTS.items() if shipped.gripper is None]
            _validate.known_name(name, arms, "robot arm (a gripper goes on a bare arm)")
            tools = sorted(s.gripper for s in ROBOTS.values() if s.folder == name and s.gripper is not None)
            _validate.known_name(gripper, tools, f"gripper for {name!r}")
            name = f"{name}_{gripper}"
        shipped = ROBOTS[_validate.known_name(name, [*ROBOTS, *URDF_ROBOTS], "robot")]
        root = data_dir("robots") / shipped.folder
        return cls(root / shipped.urdf, root / "limits.json", shipped.tcp_frame, shipped.gripper)

    @classmethod
    def _from_robot_json(cls, name: str, path: Path) -> RobotModel:
        """An arm of :data:`URDF_ROBOTS`: its ``robot.json`` names the package, the URDF and SRDF in it, the
        TCP frame, the locked joints, the limits a URDF cannot hold and the home pose."""
        from importlib import metadata

        try:
            spec = json.loads(path.read_text())
            package = str(spec["package"])
        except (OSError, KeyError, ValueError) as exc:
            raise DataFileError(f"cannot read {path}: {exc}") from exc
        try:
            dist = metadata.distribution(package)
        except metadata.PackageNotFoundError as exc:
            raise DataFileError(
                f"robot {name!r} loads its URDF from the {package!r} package: pip install 'ippo-ctrl[{name}]'"
            ) from exc
        srdf = spec.get("srdf")
        return cls.from_urdf(
            Path(str(dist.locate_file(spec["urdf"]))),
            None if srdf is None else Path(str(dist.locate_file(srdf))),
            spec["tcp_frame"],
            acceleration=spec["acceleration"],
            jerk=spec["jerk"],
            locked_joints=spec.get("locked_joints"),
            home=spec.get("home"),
        )

    # -- input checks -------------------------------------------------------------------------------------

    def check_q(self, q: object, name: str = "q") -> np.ndarray:
        """``q`` as a finite float64 array of shape (nq,) [rad], or :class:`InvalidInputError`."""
        return _validate.vector(q, self.nq, name)

    def frame_id(self, frame: str) -> int:
        """Pinocchio index of a frame (link or joint name), or :class:`UnknownNameError`."""
        _validate.known_name(frame, self.frame_names, "frame")
        return self.model.getFrameId(frame)

    def within_limits(self, q: np.ndarray, tol: float = 0.0) -> bool:
        """Whether ``q`` [rad] lies inside the position range, widened by ``tol`` [rad]."""
        q = self.check_q(q)
        return bool(np.all(q >= self.limits.lower - tol) and np.all(q <= self.limits.upper + tol))

    def reach_gap(self, point: object) -> float:
        """How far ``point`` [m] lies beyond every TCP position the arm can have [m]; <= 0 for a point that may
        be reachable (a conservative test: a positive gap proves the point unreachable).

        The first joint turns the second joint's origin on a circle about its axis; every later joint origin,
        and the TCP, lies within the sum of the (configuration-independent) distances between consecutive
        joint origins and the TCP from it. The gap is the point's distance from that circle less that sum.
        """
        x = _validate.vector(point, 3, "point")
        origin, axis, height, radius, reach = self._reach_bound
        rel = x - origin
        along = float(rel @ axis)
        across = float(np.linalg.norm(rel - along * axis))
        return math.hypot(along - height, across - radius) - reach

    @functools.cached_property
    def _reach_bound(self) -> tuple[np.ndarray, np.ndarray, float, float, float]:
        """For :meth:`reach_gap`: the first joint's origin and axis, the second joint origin's height along
        and distance from that axis [m], and the sum of the distances from it to the TCP [m]."""
        model, data = self.model, self.model.createData()
        pin.computeJointJacobians(model, data, pin.neutral(model))
        pin.updateFramePlacements(model, data)
        chain = [j for j in model.supports[model.frames[self._tcp_id].parentJoint] if j > 0]
        points = [data.oMi[j].translation.copy() for j in chain] + [data.oMf[self._tcp_id].translation.copy()]
        axis = data.J[3:, model.idx_vs[chain[0]]].copy()  # the first joint's angular velocity per rad/s
        axis /= np.linalg.norm(axis)
        origin = points[0]
        rel = points[1] - origin
        height = float(rel @ axis)
        radius = float(np.linalg.norm(rel - height * axis))
        reach = float(sum(np.linalg.norm(b - a) for a, b in itertools.pairwise(points[1:])))
        return origin, axis, height, radius, reach

    # -- kinematics ------------------------------------------------------------------------------------------

    def forward(self, q: object) -> None:
        """Run forward kinematics for ``q`` into ``self.data`` (joint placements only).

        The ``*_now`` readers below use what this computed; the public methods that take ``q`` call it
        themselves. Hot paths that need several quantities at one ``q`` call ``forward`` once.
        """
        pin.forwardKinematics(self.model, self.data, self.check_q(q))

    def tcp_position_now(self) -> np.ndarray:
        """TCP position [m], shape (3,), at the configuration of the last :meth:`forward`."""
        return pin.updateFramePlacement(self.model, self.data, self._tcp_id).translation.copy()

    def tcp_position(self, q: object) -> np.ndarray:
        """TCP position in the base frame [m], shape (3,)."""
        self.forward(q)
        return self.tcp_position_now()

    def tcp_pose(self, q: object) -> np.ndarray:
        """TCP pose in the base frame as a homogeneous matrix, shape (4, 4)."""
        return self.frame_pose(q, self.tcp_frame)

    def frame_pose(self, q: object, frame: str) -> np.ndarray:
        """Pose of ``frame`` in the base frame as a homogeneous matrix, shape (4, 4)."""
        fid = self.frame_id(frame)
        self.forward(q)
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous.copy()

    def link_positions(self, q: object) -> dict[str, np.ndarray]:
        """Origin [m] of every link frame (and ``tool0``/``tcp``), keyed by name."""
        self.forward(q)
        pin.updateFramePlacements(self.model, self.data)
        return {name: self.data.oMf[self.model.getFrameId(name)].translation.copy() for name in self.link_names}

    def frame_jacobian(self, q: object, frame: str) -> np.ndarray:
        """Jacobian of ``frame``, shape (6, nq): rows 0-2 the linear velocity of its origin [m/s per rad/s],
        rows 3-5 its angular velocity [rad/s per rad/s], both in base-frame axes (Pinocchio's
        LOCAL_WORLD_ALIGNED)."""
        fid = self.frame_id(frame)
        q = self.check_q(q)
        return pin.computeFrameJacobian(self.model, self.data, q, fid, pin.LOCAL_WORLD_ALIGNED).copy()

    def point_jacobian(self, q: object, frame: str, point: object) -> np.ndarray:
        """Linear-velocity Jacobian, shape (3, nq), of a point rigidly attached to ``frame``.

        Args:
            point: The point's position in the base frame [m] at configuration ``q``, shape (3,).

        ``v_p = v_o + w x (p - o) = (J_v - [p - o]_x J_w) dq``, with ``o`` the frame origin.
        """
        p = _validate.vector(point, 3, "point")
        jac = self.frame_jacobian(q, frame)
        origin = pin.updateFramePlacement(self.model, self.data, self.frame_id(frame)).translation
        offset = p - origin
        return jac[:3] - _skew(offset) @ jac[3:]


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
