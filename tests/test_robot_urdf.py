"""Any arm from its URDF (``RobotModel.from_urdf``), the Panda by name, and the model-only controller.

The URDFs are read again here with ElementTree, not through Pinocchio: joint limits and collision shapes come
from the XML, and every shape's surface points are checked against the capsules the library made of it.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ElementTree
from importlib import metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from ippo_ctrl.control import Controller, ControllerConfig, RobotState
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.geometry import CapsuleGeometry
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import SafetyConfig
from ippo_ctrl.scene.shapes import Sphere
from tests.clearance_oracle import PANDA_SELF, PANDA_TABLE_EXEMPT, ClearanceOracle

PANDA_SHARE = "cmeel.prefix/share/example-robot-data/robots/panda_description"
#: Franka's published joint acceleration and jerk limits (libfranka's rate limiter), typed in again.
PANDA_ACCEL = (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)
PANDA_JERK = (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)


def _panda_folder() -> Path:
    try:
        return Path(str(metadata.distribution("example-robot-data").locate_file(PANDA_SHARE)))
    except metadata.PackageNotFoundError:
        pytest.skip("example-robot-data is not installed (the panda extra)")


def _panda_urdf(urdf: str, **options: object) -> RobotModel:
    """The Panda from one of example-robot-data's URDFs with Franka's limits, no SRDF."""
    folder = _panda_folder()
    return RobotModel.from_urdf(
        folder / "urdf" / urdf, tcp_frame="panda_hand_tcp", acceleration=PANDA_ACCEL, jerk=PANDA_JERK, **options
    )


@pytest.fixture(scope="module")
def panda() -> RobotModel:
    _panda_folder()
    return RobotModel.from_name("panda")


def _rpy(values: str) -> np.ndarray:
    r, p, y = (float(v) for v in values.split())
    return pin.rpy.rpyToMatrix(r, p, y)


def _origin(element: ElementTree.Element) -> pin.SE3:
    origin = element.find("origin")
    if origin is None:
        return pin.SE3.Identity()
    xyz = np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
    return pin.SE3(_rpy(origin.get("rpy", "0 0 0")), xyz)


def _surface_points(geometry: ElementTree.Element, rng: np.random.Generator) -> np.ndarray:
    """Points on the surface of a URDF sphere or cylinder, in its own frame."""
    shape = geometry[0]
    u = rng.normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    if shape.tag == "sphere":
        return u * float(shape.get("radius"))
    assert shape.tag == "cylinder", shape.tag
    r, length = float(shape.get("radius")), float(shape.get("length"))
    angle = rng.uniform(0, 2 * math.pi, 400)
    z = rng.uniform(-length / 2, length / 2, 400)
    z[:100] = np.sign(z[:100]) * length / 2  # the rims of both caps
    return np.stack([r * np.cos(angle), r * np.sin(angle), z], axis=1)


def _inside(capsules: list[CapsuleGeometry], points: np.ndarray) -> np.ndarray:
    """How far each point lies outside the union of ``capsules`` [m] (<= 0 inside)."""
    worst = np.full(len(points), np.inf)
    for c in capsules:
        a, b = np.asarray(c.a), np.asarray(c.b)
        ab = b - a
        t = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-18), 0.0, 1.0)
        d = np.linalg.norm(points - (a + t[:, None] * ab), axis=1) - c.radius
        worst = np.minimum(worst, d)
    return worst


def test_the_panda_loads_with_its_urdf_limits_and_franka_s_acceleration_and_jerk(panda: RobotModel) -> None:
    root = ElementTree.parse(_panda_folder() / "urdf" / "panda_collision.urdf").getroot()
    limits = {j.get("name"): j.find("limit") for j in root.iter("joint") if j.get("type") == "revolute"}
    assert panda.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    for i, name in enumerate(panda.joint_names):
        assert panda.limits.lower[i] == pytest.approx(float(limits[name].get("lower")), abs=1e-12)
        assert panda.limits.upper[i] == pytest.approx(float(limits[name].get("upper")), abs=1e-12)
        assert panda.limits.velocity[i] == pytest.approx(float(limits[name].get("velocity")), abs=1e-12)
    np.testing.assert_array_equal(panda.limits.acceleration, PANDA_ACCEL)
    np.testing.assert_array_equal(panda.limits.jerk, PANDA_JERK)
    assert panda.tcp_frame == "panda_hand_tcp"


def test_every_collision_shape_of_the_panda_lies_inside_its_capsules(panda: RobotModel) -> None:
    root = ElementTree.parse(_panda_folder() / "urdf" / "panda_collision.urdf").getroot()
    rng = np.random.default_rng(31)
    checked = 0
    for link in root.iter("link"):
        name = link.get("name")
        mine = [c for c in panda.capsules if c.link == name]
        for collision in link.iter("collision"):
            points = _surface_points(collision.find("geometry"), rng)
            placed = np.array([_origin(collision).act(p) for p in points])
            outside = _inside(mine, placed)
            assert outside.max() <= 1e-9, f"{name}: a point of its collision shape is {outside.max():.2e} m out"
            checked += 1
    assert checked >= 30  # every link's cylinder and its two end spheres
    assert len(panda.capsules) < checked / 2  # a cylinder and its end spheres became one capsule


def test_a_ur_urdf_read_as_any_urdf_gives_the_shipped_capsules() -> None:
    shipped = RobotModel.from_name("ur10e")
    generic = RobotModel.from_urdf(shipped.urdf_path, tcp_frame="tool0", acceleration=8.0, jerk=100.0, samples=200)
    by_link: dict[str, list[CapsuleGeometry]] = {}
    for c in generic.capsules:
        by_link.setdefault(c.link, []).append(c)
    for c in shipped.capsules:
        match = [
            g
            for g in by_link[c.link]
            if abs(g.radius - c.radius) < 1e-9
            and (
                (np.allclose(g.a, c.a, atol=1e-9) and np.allclose(g.b, c.b, atol=1e-9))
                or (np.allclose(g.a, c.b, atol=1e-9) and np.allclose(g.b, c.a, atol=1e-9))
            )
        ]
        assert match, f"{c.name} on {c.link}: no capsule of from_urdf equals it"
    assert len(generic.capsules) == len(shipped.capsules)
    q = np.random.default_rng(3).uniform(shipped.limits.lower, shipped.limits.upper)
    np.testing.assert_allclose(generic.tcp_position(q), shipped.tcp_position(q), atol=1e-12)


def test_the_panda_s_layout_is_the_srdf_s_and_the_table_s(panda: RobotModel) -> None:
    layout = panda.collision_layout
    assert set(layout.table_exempt) == set(PANDA_TABLE_EXEMPT)
    assert {frozenset(p) for p in layout.self_pairs} == {frozenset(p) for p in PANDA_SELF}
    srdf = ElementTree.parse(_panda_folder() / "srdf" / "panda.srdf").getroot()
    disabled = {frozenset((e.get("link1"), e.get("link2"))) for e in srdf.iter("disable_collisions")}
    assert not disabled & {frozenset(p) for p in layout.self_pairs}
    assert "panda_link0" not in {link for group in layout.feature_links.values() for link in group}


def test_without_an_srdf_the_sampling_drops_only_what_always_overlaps() -> None:
    fingers = {"panda_finger_joint1": 0.04, "panda_finger_joint2": 0.04}
    robot = _panda_urdf("panda_collision.urdf", locked_joints=fingers, samples=300)
    pairs = {frozenset(p) for p in robot.collision_layout.self_pairs}
    assert {frozenset(p) for p in PANDA_SELF} <= pairs  # more pairs than the SRDF keeps, never fewer
    assert frozenset(("panda_link3", "panda_link4")) not in pairs  # neighbours on the chain
    assert frozenset(("panda_hand", "panda_leftfinger")) not in pairs  # one rigid body with locked fingers


def test_limits_a_urdf_cannot_hold_default_to_ur_s_ratios_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    shipped = RobotModel.from_name("ur5e")
    with caplog.at_level(logging.WARNING, logger="ippo_ctrl"):
        robot = RobotModel.from_urdf(shipped.urdf_path, tcp_frame="tool0", samples=50)
    assert "no acceleration and jerk limits given" in caplog.text
    np.testing.assert_allclose(robot.limits.acceleration, 2.5 * robot.limits.velocity)
    np.testing.assert_allclose(robot.limits.jerk, 12.5 * robot.limits.acceleration)


def test_bad_urdf_arguments_are_named() -> None:
    shipped = RobotModel.from_name("ur5e")
    with pytest.raises(InvalidInputError, match="locked_joints names no joint"):
        RobotModel.from_urdf(shipped.urdf_path, tcp_frame="tool0", locked_joints={"nope": 0.0}, samples=10)
    with pytest.raises(Exception, match="TCP frame"):
        RobotModel.from_urdf(shipped.urdf_path, tcp_frame="nope", samples=10)


def test_a_mesh_collision_shape_becomes_a_capsule_holding_every_vertex() -> None:
    trimesh = pytest.importorskip("trimesh")
    folder = _panda_folder()
    robot = _panda_urdf("panda.urdf", package_dirs=[folder.parents[2]], samples=50)
    root = ElementTree.parse(folder / "urdf" / "panda.urdf").getroot()
    checked = 0
    for link in root.iter("link"):
        for collision in link.iter("collision"):
            mesh = collision.find("geometry/mesh")
            if mesh is None:
                continue
            path = folder / "meshes" / "collision" / Path(mesh.get("filename")).name
            vertices = np.asarray(trimesh.load(path, force="mesh").vertices)
            placed = np.array([_origin(collision).act(v) for v in vertices])
            mine = [c for c in robot.capsules if c.link == link.get("name")]
            assert _inside(mine, placed).max() <= 1e-9, link.get("name")
            checked += 1
    assert checked >= 8


@pytest.mark.parametrize(("name", "rate"), [("ur5e", 500.0), ("panda", 1000.0)])
def test_model_mode_reaches_a_target_around_an_obstacle_without_a_policy(name: str, rate: float) -> None:
    if name == "panda":
        _panda_folder()
    robot = RobotModel.from_name(name)
    config = ControllerConfig(mode="model", control_rate_hz=rate, safety=SafetyConfig(dt_s=1.0 / rate))
    controller = Controller(None, robot, config)
    oracle = ClearanceOracle(name)
    q, qd = robot.home.copy(), np.zeros(robot.nq)
    tcp = robot.tcp_position(q)
    target = tcp + np.array([0.0, -0.25, -0.05])
    sphere = Sphere(tcp + np.array([0.0, -0.12, -0.03]), 0.03)
    controller.set_target(target)
    controller.set_obstacles([sphere])
    need = config.safety.obstacle_clearance_m
    for k in range(int(8 * rate)):
        out = controller.step(RobotState(q, qd, k / rate))
        q, qd = out.q, out.qd
        assert oracle.clearances(q, [sphere]).obstacle >= need - 1e-6
    assert np.linalg.norm(robot.tcp_position(q) - target) < 1e-3
    assert out.status in ("ok", "limited") and out.diagnostics.policy_queried is False


def test_a_policy_free_controller_needs_the_model_mode_and_a_robot() -> None:
    robot = RobotModel.from_name("ur5e")
    with pytest.raises(ConfigurationError, match="needs a policy"):
        Controller(None, robot)
    with pytest.raises(ConfigurationError, match="needs its robot"):
        Controller(None, None, ControllerConfig(mode="model"))


def test_the_collision_model_of_any_arm_keeps_the_table_pairs_of_its_moving_links(panda: RobotModel) -> None:
    model = CollisionModel(panda)
    table_links = {p.link for p in model.pairs if p.kind == "table"}
    assert table_links == {c.link for c in panda.capsules} - set(PANDA_TABLE_EXEMPT)


def test_pybullet_loads_the_panda_s_urdf_and_agrees_with_pinocchio(panda: RobotModel) -> None:
    pb = pytest.importorskip("pybullet")
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(panda.urdf_path), useFixedBase=True, physicsClientId=cid)
        infos = [
            pb.getJointInfo(body, i, physicsClientId=cid) for i in range(pb.getNumJoints(body, physicsClientId=cid))
        ]
        joint = {info[1].decode(): info[0] for info in infos}
        link = {info[12].decode(): info[0] for info in infos}
        rng = np.random.default_rng(47)
        worst = 0.0
        for _ in range(200):
            q = rng.uniform(panda.limits.lower, panda.limits.upper)
            for name, value in zip(panda.joint_names, q, strict=True):
                pb.resetJointState(body, joint[name], value, physicsClientId=cid)
            for finger in ("panda_finger_joint1", "panda_finger_joint2"):  # as RobotModel locks them
                pb.resetJointState(body, joint[finger], 0.04, physicsClientId=cid)
            state = pb.getLinkState(body, link["panda_hand_tcp"], computeForwardKinematics=True, physicsClientId=cid)
            worst = max(worst, float(np.linalg.norm(np.array(state[4]) - panda.tcp_position(q))))
    finally:
        pb.disconnect(cid)
    assert worst < 1e-6
