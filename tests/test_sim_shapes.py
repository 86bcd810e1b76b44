"""Every obstacle shape in the simulators: PyBullet's and MuJoCo's geometry of a box, capsule, cylinder, convex
mesh and half-space is Coal's (``CollisionModel``), for the obstacle alone (a small probe sphere around it) and
for the arm near it; a pose update moves the body it already has; the closed loop, its episode record and the
demo's figure take every shape."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pybullet as p
import pytest

from ippo_ctrl.control import Controller, ControllerConfig
from ippo_ctrl.demo import plot, projected_outline
from ippo_ctrl.robot import CollisionModel, RobotModel
from ippo_ctrl.scene.sampling import START_Q, Scene
from ippo_ctrl.scene.shapes import Box, Capsule, ConvexMesh, Cylinder, HalfSpace, Obstacle, Sphere, shape_from_dict
from ippo_ctrl.sim import PyBulletSim
from ippo_ctrl.sim.closed_loop import ClosedLoop, ClosedLoopConfig
from ippo_ctrl.sim.episode_record import episode_info
from ippo_ctrl.sim.mujoco_sim import MuJoCoSim, build_spec, obstacle_pose

ROBOT = RobotModel.from_name("ur5e")
Q0 = np.array(START_Q)
TCP = ROBOT.tcp_position(Q0)
#: Not symmetric, so a rotation applied transposed puts the shape elsewhere.
TURN = pin.rpy.rpyToMatrix(0.4, -0.7, 1.1)
BELOW = TCP + np.array([0.0, 0.0, -0.12])
#: A wall beyond the TCP, tilted: the solid lies on the far side from the base.
WALL_NORMAL = np.array([-0.3, 1.0, -0.2]) / np.linalg.norm([-0.3, 1.0, -0.2])
PROBE_RADIUS = 1e-3
#: PyBullet keeps a 1 mm collision margin on boxes, cylinders, meshes and the arm's links: its distances
#: are up to about 2 mm less, and at rounded edges up to 1 mm more, than the exact ones.
PYBULLET_BELOW_M, PYBULLET_ABOVE_M = 2.5e-3, 1.0e-3


def _shapes() -> dict[str, Obstacle]:
    rng = np.random.default_rng(7)
    hull = rng.normal(size=(12, 3)) * np.array([0.06, 0.04, 0.03]) + np.array([0.02, 0.0, 0.01])
    return {
        "box": Box(BELOW, [0.16, 0.06, 0.03], TURN),
        "capsule": Capsule(BELOW, 0.03, 0.2, TURN),
        "cylinder": Cylinder(BELOW, 0.04, 0.2, TURN),
        "mesh": ConvexMesh(hull, BELOW, TURN),
        "wall": HalfSpace(WALL_NORMAL, float(WALL_NORMAL @ (TCP + np.array([0.0, -0.1, 0.0])))),
    }


SHAPES = _shapes()


@pytest.fixture(scope="module")
def pybullet_sim() -> Iterator[PyBulletSim]:
    with PyBulletSim(ROBOT) as sim:
        yield sim


def _probe_points(shape: Obstacle, n: int, seed: int) -> np.ndarray:
    """``n`` points around ``shape``, uniform in its own bounding box grown by 3 cm on every side (within
    15 cm of the TCP for a half-space)."""
    rng = np.random.default_rng(seed)
    if isinstance(shape, HalfSpace):
        return TCP + rng.uniform(-0.15, 0.15, size=(n, 3))
    if isinstance(shape, Box):
        half = shape.size / 2
    elif isinstance(shape, Capsule | Cylinder):
        end = shape.length / 2 + (shape.radius if isinstance(shape, Capsule) else 0.0)
        half = np.array([shape.radius, shape.radius, end])
    elif isinstance(shape, ConvexMesh):
        low, high = shape.vertices.min(axis=0), shape.vertices.max(axis=0)
        local = rng.uniform(low - 0.03, high + 0.03, size=(n, 3))
        return shape.center + local @ shape.rotation.T
    else:
        half = np.full(3, shape.bounding_radius)
    local = rng.uniform(-(half + 0.03), half + 0.03, size=(n, 3))
    return shape.center + local @ shape.rotation.T


def _coal_point_distances(shape: Obstacle, points: np.ndarray) -> np.ndarray:
    model = CollisionModel(ROBOT, [shape], table=None, self_collision=False)
    return np.array([model.surface_distances(x)[0] for x in points])


def _configurations(shape: Obstacle, count: int, seed: int) -> list[tuple[np.ndarray, float]]:
    """``count`` configurations near ``shape`` (the arm from 5 cm inside it to 10 cm away, not within 3 mm of
    its surface), each with Coal's smallest arm-obstacle distance [m]."""
    model = CollisionModel(ROBOT, [shape])
    rng = np.random.default_rng(seed)
    found = []
    for _ in range(2000):
        q = Q0 + rng.uniform(-0.5, 0.5, size=ROBOT.nq)
        d = model.all_distances(q)
        obstacle = min(x for x, pair in zip(d.distance, d.pairs, strict=True) if pair.kind == "obstacle")
        if -0.05 < obstacle < 0.1 and abs(obstacle) > 3e-3:
            found.append((q, obstacle))
            if len(found) == count:
                return found
    raise AssertionError(f"only {len(found)} configurations near {shape!r}")


@pytest.mark.parametrize("name", list(SHAPES))
def test_pybullet_shape_is_coals(pybullet_sim: PyBulletSim, name: str) -> None:
    """A 1 mm probe sphere at 150 points around the shape: PyBullet's distance is Coal's within its margin
    outside, negative inside (a capsule's full length for its segment, a box's full extents for half extents,
    or a transposed rotation would be centimetres off)."""
    shape, sim = SHAPES[name], pybullet_sim
    points = _probe_points(shape, 150, seed=11)
    expected = _coal_point_distances(shape, points)
    sim.set_obstacles([shape, Sphere(points[0], PROBE_RADIUS)])
    body, probe = sim.obstacle_bodies
    got = np.empty(len(points))
    for k, x in enumerate(points):
        sim.set_obstacles([shape, Sphere(x, PROBE_RADIUS)])  # same geometry: only the probe moves
        assert sim.obstacle_bodies == (body, probe)
        closest = p.getClosestPoints(body, probe, 1.0, physicsClientId=sim.client)
        got[k] = min(c[8] for c in closest) + PROBE_RADIUS
    outside = expected > 0
    error = got[outside] - expected[outside]
    assert np.all(error >= -PYBULLET_BELOW_M) and np.all(error <= PYBULLET_ABOVE_M), (
        f"{name}: PyBullet - Coal from {1e3 * error.min():.2f} to {1e3 * error.max():.2f} mm"
    )
    # Inside, PyBullet's penetration depth (EPA) is a few mm off at a cylinder's end: only its sign counts.
    assert np.all(got[expected < -PYBULLET_ABOVE_M] < 0), name
    assert outside.sum() > 20 and (expected < -0.005).sum() > 5  # points inside and outside
    sim.set_obstacles([])


@pytest.mark.parametrize("name", list(SHAPES))
def test_pybullet_arm_distances_and_contacts_are_coals(pybullet_sim: PyBulletSim, name: str) -> None:
    """20 configurations of the arm near the shape: PyBullet's closest distance arm-obstacle agrees with Coal's
    (min over the capsule pairs) where they are apart, and it reports a contact where they overlap (Coal's
    distance below -3 mm) and none where they are apart (above 3 mm)."""
    shape, sim = SHAPES[name], pybullet_sim
    sim.set_obstacles([Sphere([2.0, 2.0, 2.0], 0.02), shape])
    apart = touching = 0
    for q, expected in _configurations(shape, 20, seed=3):
        sim.reset_joints(q)
        got = sim.clearances(max_distance_m=0.2).obstacles[1]
        contacts = sim.detect_contacts()
        if expected > 0:
            apart += 1
            assert expected - PYBULLET_BELOW_M <= got <= expected + PYBULLET_ABOVE_M, (name, q.tolist())
            assert contacts.obstacles == (), (name, q.tolist())
        else:
            touching += 1
            assert got < 0 and contacts.obstacles == (1,), (name, q.tolist())
    assert apart >= 5 and touching >= 1, (apart, touching)
    sim.set_obstacles([])


def test_pybullet_pose_update_moves_the_body(pybullet_sim: PyBulletSim) -> None:
    """Moving obstacles of the same geometry resets their bodies' poses; a new geometry makes a new body."""
    sim = pybullet_sim
    box, wall = SHAPES["box"], SHAPES["wall"]
    sim.set_obstacles([box, wall])
    bodies = sim.obstacle_bodies
    turn = pin.rpy.rpyToMatrix(-0.2, 0.5, 0.3)
    moved = [box.moved_to(box.center + np.array([0.05, -0.02, -0.1]), turn), HalfSpace.table_top(-0.2)]
    sim.set_obstacles(moved)
    assert sim.obstacle_bodies == bodies
    position, quaternion = p.getBasePositionAndOrientation(bodies[0], physicsClientId=sim.client)
    np.testing.assert_allclose(position, moved[0].center, atol=1e-12)
    np.testing.assert_allclose(np.reshape(p.getMatrixFromQuaternion(quaternion), (3, 3)), turn, atol=1e-9)
    points = _probe_points(moved[0], 20, seed=5)
    expected = _coal_point_distances(moved[0], points)
    for x, d in zip(points, expected, strict=True):
        sim.set_obstacles([*moved, Sphere(x, PROBE_RADIUS)])
        closest = p.getClosestPoints(bodies[0], sim.obstacle_bodies[2], 1.0, physicsClientId=sim.client)
        assert d - PYBULLET_BELOW_M <= min(c[8] for c in closest) + PROBE_RADIUS <= d + PYBULLET_ABOVE_M
    sim.set_obstacles(moved)
    sim.reset_joints(Q0)
    np.testing.assert_allclose(
        sim.clearances(1.0).obstacles, _coal_obstacle_distances(moved, Q0), atol=PYBULLET_BELOW_M
    )
    sim.set_obstacles([Box(box.center, [0.1, 0.2, 0.3]), moved[1]])  # a new size: a new body (PyBullet may reuse ids)
    dimensions = p.getCollisionShapeData(sim.obstacle_bodies[0], -1, physicsClientId=sim.client)[0][3]
    np.testing.assert_allclose(dimensions, [0.1, 0.2, 0.3])  # PyBullet reports a box's full extents
    assert sim.obstacle_bodies[1] == bodies[1]
    sim.set_obstacles([])
    assert sim.obstacle_bodies == ()


def _coal_obstacle_distances(obstacles: list[Obstacle], q: np.ndarray) -> list[float]:
    """Coal's smallest arm distance to each obstacle at ``q`` [m]."""
    d = CollisionModel(ROBOT, obstacles, self_collision=False).all_distances(q)
    return [
        min(x for x, pair in zip(d.distance, d.pairs, strict=True) if pair.obstacle == i) for i in range(len(obstacles))
    ]


def _mujoco_probe_distances(shape: Obstacle, points: np.ndarray) -> np.ndarray:
    """MuJoCo's ``mj_geomDistance`` between the shape's geom and a 1 mm probe sphere at each point."""
    model = build_spec(ROBOT, obstacles=[shape, Sphere(np.zeros(3), PROBE_RADIUS)]).compile()
    data = mujoco.MjData(model)
    position, quaternion = obstacle_pose(shape)
    body, probe = (model.body(f"obstacle_{i}").mocapid[0] for i in range(2))
    data.mocap_pos[body], data.mocap_quat[body] = position, quaternion
    geoms = [model.geom(f"obstacle_{i}").id for i in range(2)]
    out = np.empty(len(points))
    for k, x in enumerate(points):
        data.mocap_pos[probe] = x
        mujoco.mj_kinematics(model, data)
        out[k] = mujoco.mj_geomDistance(model, data, geoms[0], geoms[1], 1.0, None) + PROBE_RADIUS
    return out


@pytest.mark.parametrize("name", list(SHAPES))
def test_mujoco_shape_is_coals(name: str) -> None:
    """The probe around each shape in MuJoCo: the exact distance, as Coal's, outside the shape."""
    shape = SHAPES[name]
    points = _probe_points(shape, 150, seed=13)
    expected = _coal_point_distances(shape, points)
    got = _mujoco_probe_distances(shape, points)
    outside = expected > 0
    np.testing.assert_allclose(got[outside], expected[outside], atol=1e-5, err_msg=name)
    assert np.all(got[~outside] < 1e-5), name
    assert outside.sum() > 20 and (~outside).sum() > 5


def test_mujoco_arm_distances_and_contacts_are_coals() -> None:
    """Every shape at once in MuJoCo: its clearance to each is Coal's where apart, its contacts where Coal's
    distance is negative; moving them keeps the compiled model."""
    sim = MuJoCoSim(ROBOT)
    for name, shape in SHAPES.items():
        sim.set_obstacles([Sphere([2.0, 2.0, 2.0], 0.02), shape])
        for q, expected in _configurations(shape, 20, seed=3):
            sim.reset_joints(q)
            got = sim.clearances(max_distance_m=0.2).obstacles[1]
            contacts = sim.detect_contacts()
            if expected > 0:
                assert got == pytest.approx(expected, abs=1e-5), (name, q.tolist())
                assert contacts.obstacles == (), (name, q.tolist())
            else:
                assert got < 0 and contacts.obstacles == (1,), (name, q.tolist())
    box, wall = SHAPES["box"], SHAPES["wall"]
    sim.set_obstacles([box.moved_to(box.center + np.array([0.0, 0.0, 0.3]), np.eye(3)), HalfSpace.table_top(-0.2)])
    model = sim.model  # rebuilt: a box where a sphere was
    moved = [box, wall]
    sim.set_obstacles(moved)
    assert sim.model is model  # the same kinds and sizes: only moved
    sim.reset_joints(Q0)
    np.testing.assert_allclose(sim.clearances(1.0).obstacles, _coal_obstacle_distances(moved, Q0), atol=1e-5)


def test_closed_loop_among_every_shape(tmp_path: Path) -> None:
    """A short model-mode episode among a box, capsule, cylinder, mesh and wall: PyBullet's clearance at the
    end is Coal's, the episode's settings hold every shape (``shape_to_dict``) and the demo's figure draws
    them."""
    controller = Controller(None, ROBOT, ControllerConfig(mode="model"))
    scene = Scene(
        TCP + np.array([0.1, -0.05, -0.1]),
        (
            Box(TCP + np.array([0.15, 0.1, -0.2]), [0.1, 0.05, 0.05], TURN),
            Capsule(TCP + np.array([-0.15, 0.0, -0.15]), 0.03, 0.15, TURN),
            Cylinder(TCP + np.array([0.0, 0.2, -0.3]), 0.03, 0.1),
            ConvexMesh(SHAPES["mesh"].vertices / 2, TCP + np.array([0.2, -0.1, 0.1])),
            SHAPES["wall"].moved_to(TCP + np.array([0.0, -0.25, 0.0])),
        ),
    )
    with ClosedLoop(controller, ClosedLoopConfig(duration_s=0.2, warm_up_cycles=2, clearance_range_m=1.0)) as loop:
        result = loop.run(scene)
    trace = result.trace
    assert not result.contact and np.all(np.isfinite(trace.sim_obstacle_clearance_m))
    expected = min(_coal_obstacle_distances(list(scene.obstacles), trace.q[-1]))
    got = trace.sim_obstacle_clearance_m[-1]
    assert expected - PYBULLET_BELOW_M <= got <= expected + PYBULLET_ABOVE_M
    np.testing.assert_allclose(trace.obstacle_centers[-1], [o.center for o in scene.obstacles])
    info = episode_info(controller, scene, loop.cycles, (2.0,), None, False, False)
    written = json.loads(json.dumps(info))["obstacles"]
    assert [d["type"] for d in written] == ["box", "capsule", "cylinder", "mesh", "halfspace"]
    for data, obstacle in zip(written, scene.obstacles, strict=True):
        assert shape_from_dict(data).geometry_key[0] == obstacle.geometry_key[0]
    plot([result], [scene], tmp_path / "demo.png", ROBOT.limits.velocity)
    assert (tmp_path / "demo.png").stat().st_size > 0


def test_projected_outlines() -> None:
    """The demo's outlines: a box seen along one of its axes is its face, a capsule's and a cylinder's the
    rectangle (with round ends for the capsule) of their side view."""
    box = projected_outline(Box([0.1, 0.2, 0.3], [0.2, 0.4, 0.6]), 0, 1)
    np.testing.assert_allclose(box, [[0.0, 0.0], [0.2, 0.0], [0.2, 0.4], [0.0, 0.4]], atol=1e-12)
    side = pin.rpy.rpyToMatrix(np.pi / 2, 0.0, 0.0)  # the axis along -y: seen from the top (x, y) side on
    capsule = projected_outline(Capsule([0.0, 0.0, 0.0], 0.05, 0.2, side), 0, 1)
    np.testing.assert_allclose(capsule.min(axis=0), [-0.05, -0.15], atol=1e-12)
    np.testing.assert_allclose(capsule.max(axis=0), [0.05, 0.15], atol=1e-12)
    cylinder = projected_outline(Cylinder([0.0, 0.0, 0.0], 0.05, 0.2, side), 0, 1)
    np.testing.assert_allclose(cylinder.min(axis=0), [-0.05, -0.1], atol=1e-12)
    np.testing.assert_allclose(cylinder.max(axis=0), [0.05, 0.1], atol=1e-12)
