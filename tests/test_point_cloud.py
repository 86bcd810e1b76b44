"""Point-cloud obstacles (:class:`~ippo_ctrl.scene.shapes.PointCloud`): the voxelisation, every capsule's distance,
witness points and normal against a brute-force oracle, the collision model's queries agreeing with each other and
with the oracle (with and without the broadphase), a new cloud swapped in without a rebuild, and a Controller
reaching past a cloud keeping its clearance on every cycle.

The oracle is independent of the library's distance code: it bins the points into voxels itself (``floor(p / res)``,
rows made unique in Python), places the capsules by :class:`~tests.clearance_oracle.ClearanceOracle` (its own
RobotModel and Pinocchio's frame placements) and takes plain numpy point-segment distances to every sphere.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ippo_ctrl import Controller, ControllerConfig, PointCloud, RobotModel, Sphere
from ippo_ctrl.control import RobotState
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot import collision as collision_module
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.scene.shapes import Box, check_obstacles, shape_from_dict, shape_to_dict
from tests.clearance_oracle import ClearanceOracle

#: The feature links (``d_obs``), typed again: a UR's five moving links (the tool counts as wrist 3).
FEATURE_LINKS = ("upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link", "tool_link")
#: The bench start pose (``benchmarks/bench_scaling.py``): the arm folded on the -x side, TCP near (-0.49, -0.13).
REACH_START = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
REACH_TARGET = np.array([0.45, -0.35, 0.35])


# -- the oracle -------------------------------------------------------------------------------------------------------


def oracle_voxels(points: np.ndarray, resolution_m: float) -> np.ndarray:
    """The centres [m] of the occupied cubes of the grid of edge ``resolution_m`` whose corners are its multiples."""
    cells = {tuple(row) for row in np.floor(points / resolution_m).astype(np.int64).tolist()}
    return (np.array(sorted(cells), dtype=float) + 0.5) * resolution_m


def oracle_radius(resolution_m: float, inflation_m: float) -> float:
    """A voxel's circumscribed sphere, grown by the inflation [m]."""
    return resolution_m * math.sqrt(3.0) / 2 + inflation_m


class Nearest:
    """Per capsule (k capsules): the signed distance [m] to the nearest sphere, the witness on the capsule and on the
    sphere [m], the unit normal from the capsule toward the sphere, and how much farther the second-nearest sphere's
    centre is [m] (a tie makes the witness ambiguous)."""

    def __init__(self, a: np.ndarray, b: np.ndarray, radius: np.ndarray, centers: np.ndarray, sphere: float) -> None:
        u = b - a
        uu = np.einsum("ki,ki->k", u, u)
        w = centers[None, :, :] - a[:, None, :]  # (k, m, 3)
        t = np.clip(np.einsum("kmi,ki->km", w, u) / np.where(uu > 0, uu, 1.0)[:, None], 0.0, 1.0)
        closest = a[:, None, :] + t[..., None] * u[:, None, :]
        gap = np.linalg.norm(centers[None] - closest, axis=2)
        order = np.argsort(gap, axis=1)
        rows = np.arange(len(a))
        j = order[:, 0]
        g = gap[rows, j]
        self.distance = g - radius - sphere
        self.normal = (centers[j] - closest[rows, j]) / g[:, None]
        self.point_robot = closest[rows, j] + radius[:, None] * self.normal
        self.point_other = centers[j] - sphere * self.normal
        self.margin = gap[rows, order[:, 1]] - g if centers.shape[0] > 1 else np.full(len(a), np.inf)


def to_points(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Each capsule's smallest surface distance [m] to the raw points."""
    return Nearest(a, b, radius, points, 0.0).distance


# -- clouds -----------------------------------------------------------------------------------------------------------


def box_surface(n: int, center: np.ndarray, size: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``n`` points [m] on five faces of a box (no bottom), with 3 mm of noise: what a camera sees of a crate."""
    half = size / 2
    faces = [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, 1.0)]
    area = np.array([np.prod(np.delete(size, axis)) for axis, _ in faces])
    pick = rng.choice(len(faces), n, p=area / area.sum())
    out = rng.uniform(-1.0, 1.0, (n, 3)) * half
    for i, (axis, side) in enumerate(faces):
        out[pick == i, axis] = side * half[axis]
    return center + out + rng.normal(0.0, 0.003, (n, 3))


def random_cloud(rng: np.random.Generator, n: int = 1500) -> tuple[PointCloud, np.ndarray]:
    """A lump of points somewhere around the arm, at a random resolution and inflation, and the oracle's voxels."""
    center = rng.uniform([-0.6, -0.6, 0.1], [0.6, 0.6, 0.8])
    points = center + rng.normal(0.0, rng.uniform(0.05, 0.2), (n, 3))
    res = float(rng.uniform(0.01, 0.05))
    return PointCloud(points, res, float(rng.choice([0.0, rng.uniform(0.0, 0.02)]))), oracle_voxels(points, res)


# -- the voxelisation -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_voxel_spheres_are_the_occupied_cubes_and_hold_every_point(seed: int) -> None:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1.0, 1.0, (4000, 3)) * rng.uniform(0.05, 0.5, 3) + rng.uniform(-0.5, 0.5, 3)
    res, inflation = float(rng.uniform(0.005, 0.05)), float(rng.uniform(0.0, 0.03))
    cloud = PointCloud(points, res, inflation)
    want = oracle_voxels(points, res)
    got = cloud.sphere_centers
    assert cloud.voxel_count == len(want) == len(got) and cloud.point_count == len(points)
    np.testing.assert_allclose(got[np.lexsort(got.T[::-1])], want, atol=1e-12)
    assert cloud.sphere_radius == pytest.approx(oracle_radius(res, inflation), abs=1e-15)
    # Every point lies inside some sphere, at least the inflation inside its surface.
    nearest = np.min(np.linalg.norm(points[:, None, :] - got[None, :, :], axis=2), axis=1)
    assert np.all(nearest <= cloud.sphere_radius - inflation + 1e-12)
    # The cells partition the spheres, the blocks the cells; each one's sphere holds its voxel spheres.
    np.testing.assert_array_equal(cloud.cell_start[[0, -1]], [0, cloud.voxel_count])
    np.testing.assert_array_equal(cloud.block_start[[0, -1]], [0, len(cloud.cell_radii)])
    assert np.all(np.diff(cloud.cell_start) > 0) and np.all(np.diff(cloud.block_start) > 0)
    for i in range(len(cloud.cell_radii)):
        inside = got[cloud.cell_start[i] : cloud.cell_start[i + 1]]
        far = np.linalg.norm(inside - cloud.cell_centers[i], axis=1) + cloud.sphere_radius
        assert np.all(far <= cloud.cell_radii[i] + 1e-12)
    for i in range(len(cloud.block_radii)):
        inside = got[cloud.cell_start[cloud.block_start[i]] : cloud.cell_start[cloud.block_start[i + 1]]]
        far = np.linalg.norm(inside - cloud.block_centers[i], axis=1) + cloud.sphere_radius
        assert np.all(far <= cloud.block_radii[i] + 1e-12)
    assert np.all(np.linalg.norm(got - cloud.center, axis=1) + cloud.sphere_radius <= cloud.bounding_radius + 1e-12)


def test_a_cloud_moves_rigidly_round_trips_through_its_dict_and_is_an_obstacle() -> None:
    rng = np.random.default_rng(4)
    cloud = PointCloud(rng.normal([0.4, 0.1, 0.3], 0.05, (500, 3)), 0.02, 0.01, velocity=[0.1, 0.0, 0.0])
    assert check_obstacles([cloud]) == (cloud,)
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    moved = cloud.moved_to(np.array([0.5, 0.0, 0.4]), turn)
    assert moved.geometry_key == cloud.geometry_key  # the same spheres, placed anew
    np.testing.assert_allclose(moved.sphere_centers, (cloud.sphere_centers - cloud.center) @ turn.T + [0.5, 0.0, 0.4])
    np.testing.assert_allclose(moved.velocity, [0.1, 0.0, 0.0])
    assert moved.bounding_radius == cloud.bounding_radius
    fast = moved.with_velocity(np.array([0.0, 0.0, -0.5]))
    np.testing.assert_allclose(fast.velocity, [0.0, 0.0, -0.5])
    assert fast.sphere_centers is moved.sphere_centers
    for shape in (cloud, moved):
        data = shape_to_dict(shape)
        assert data["type"] == "cloud" and data["radius"] == pytest.approx(shape.sphere_radius)
        back = shape_from_dict(data)
        assert isinstance(back, PointCloud) and back.geometry_key != shape.geometry_key  # a new cloud
        np.testing.assert_allclose(back.sphere_centers, shape.sphere_centers, atol=1e-12)
        assert (back.resolution_m, back.inflation_m) == (shape.resolution_m, shape.inflation_m)
        np.testing.assert_allclose(back.velocity, shape.velocity)
    # Another cloud of the same points has its own key (a simulator must rebuild its bodies for it).
    assert PointCloud(rng.normal(size=(10, 3))).geometry_key != PointCloud(rng.normal(size=(10, 3))).geometry_key


def test_bad_clouds_are_refused_with_what_was_expected() -> None:
    good = np.zeros((5, 3))
    with pytest.raises(InvalidInputError, match="empty"):
        PointCloud(np.zeros((0, 3)))
    with pytest.raises(InvalidInputError, match="finite"):
        PointCloud(np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]))
    with pytest.raises(InvalidInputError, match="finite"):
        PointCloud(np.array([[np.inf, 0.0, 0.0]]))
    with pytest.raises(InvalidInputError, match=r"shape \(n, 3\)"):
        PointCloud(np.zeros((5, 2)))
    with pytest.raises(InvalidInputError, match=r"shape \(n, 3\)"):
        PointCloud(np.zeros(3))
    with pytest.raises(InvalidInputError, match="array of numbers"):
        PointCloud([["a", "b", "c"]])
    for res in (0.0, -0.01, np.nan, "x"):
        with pytest.raises(InvalidInputError, match="resolution_m"):
            PointCloud(good, res)
    for inflation in (-0.001, np.inf):
        with pytest.raises(InvalidInputError, match="inflation_m"):
            PointCloud(good, 0.02, inflation)
    with pytest.raises(InvalidInputError, match="velocity"):
        PointCloud(good, velocity=[0.0, 1.0])
    with pytest.raises(InvalidInputError, match="too many voxels"):
        PointCloud(np.array([[0.0, 0.0, 0.0], [1e5, 1e5, 1e5]]), 1e-3)
    data = shape_to_dict(PointCloud(good))
    with pytest.raises(InvalidInputError, match="radius"):
        shape_from_dict({**data, "radius": 0.5})
    with pytest.raises(InvalidInputError, match="missing resolution_m"):
        shape_from_dict({"type": "cloud", "voxels": [[0.0, 0.0, 0.0]]})


# -- distances --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["ur5e", "ur5e_2f140", "panda"])
def test_every_capsule_distance_witness_and_normal_match_the_oracle(name: str) -> None:
    """Rows ``c * n + k`` of ``all_distances`` for a cloud among other obstacles (k = 1 of 3): distance, both
    witness points and the normal of every capsule, against the oracle's nearest sphere."""
    rng = np.random.default_rng(len(name))
    oracle = ClearanceOracle(name)
    robot = RobotModel.from_name(name)
    checked = 0
    for _ in range(6):
        cloud_points = rng.uniform(-0.6, 0.6, 3) + rng.normal(0.0, 0.15, (1200, 3))
        res, inflation = float(rng.uniform(0.015, 0.04)), float(rng.uniform(0.0, 0.01))
        cloud = PointCloud(cloud_points, res, inflation)
        sphere = Sphere(rng.uniform([-0.5, -0.5, 0.1], [0.5, 0.5, 1.1]), 0.05)
        obstacles = [sphere, cloud, Box([0.5, 0.5, 0.2], [0.1] * 3)]
        model = CollisionModel(robot, obstacles)
        n = len(obstacles)
        centers = oracle_voxels(cloud_points, res)
        for _ in range(8):
            q = rng.uniform(robot.model.lowerPositionLimit, robot.model.upperPositionLimit)
            every = model.all_distances(q)
            a, b = oracle.segments(q)
            want = Nearest(a, b, oracle.radius, centers, oracle_radius(res, inflation))
            rows = np.arange(len(a)) * n + 1
            assert [model.pairs[r].capsule for r in rows] == list(oracle.names)
            assert all(model.pairs[r].obstacle == 1 and model.pairs[r].other == "obstacle_1" for r in rows)
            np.testing.assert_allclose(every.distance[rows], want.distance, atol=1e-9)
            clear = want.margin > 1e-6  # a unique nearest sphere: its witnesses are the oracle's
            np.testing.assert_allclose(every.point_robot[rows][clear], want.point_robot[clear], atol=1e-8)
            np.testing.assert_allclose(every.point_other[rows][clear], want.point_other[clear], atol=1e-8)
            np.testing.assert_allclose(every.normal[rows][clear], want.normal[clear], atol=1e-8)
            assert np.all(to_points(cloud_points, a, b, oracle.radius) >= every.distance[rows] - 1e-9)  # conservative
            checked += int(clear.sum())
    assert checked > 6 * 8 * len(robot.capsules) * 0.9


@pytest.mark.parametrize("count", [2, collision_module.BROADPHASE_FROM + 4])
def test_the_queries_agree_with_each_other_and_the_oracle_with_and_without_the_broadphase(count: int) -> None:
    """``min_distance``, ``near_set`` (with per-obstacle and per-pair widening), ``all_distances``,
    ``obstacle_distances`` (``d_obs``) and ``surface_distances`` on a scene of clouds and spheres."""
    rng = np.random.default_rng(100 + count)
    name = "ur5e_2f140"
    oracle = ClearanceOracle(name)
    robot = RobotModel.from_name(name)
    feature = np.array([link in FEATURE_LINKS for link in oracle.links])
    for _ in range(4):
        clouds, voxels = zip(*(random_cloud(rng) for _ in range(2)), strict=True)
        spheres = [Sphere(rng.uniform([-0.8, -0.8, 0.05], [0.8, 0.8, 1.0]), 0.03) for _ in range(count - 2)]
        obstacles = [clouds[0], *spheres, clouds[1]]
        model = CollisionModel(robot, obstacles)
        assert (len(obstacles) > collision_module.BROADPHASE_FROM) == (count > collision_module.BROADPHASE_FROM)
        for _ in range(10):
            q = rng.uniform(-np.pi, np.pi, robot.nq)
            a, b = oracle.segments(q)
            to_cloud = [
                Nearest(a, b, oracle.radius, v, oracle_radius(c.resolution_m, c.inflation_m)).distance
                for c, v in zip(clouds, voxels, strict=True)
            ]
            every = model.all_distances(q)
            n = len(obstacles)
            for k, d in zip((0, n - 1), to_cloud, strict=True):
                np.testing.assert_allclose(every.distance[np.arange(len(a)) * n + k], d, atol=1e-9)
            smallest = float(every.distance.min())
            assert model.min_distance(q) == pytest.approx(smallest, abs=1e-9)
            widen = rng.uniform(0.0, 0.05, n)
            per_pair = rng.uniform(0.0, 0.05, len(model.pairs))
            for influence, obstacle_reach, pair_reach in ((0.1, None, None), (0.15, widen, per_pair)):
                nearest, near = model.near_set(q, influence, obstacle_reach_m=obstacle_reach, pair_reach_m=pair_reach)
                reach = np.full(len(model.pairs), influence)
                obstacle_of = np.array([p.obstacle for p in model.pairs])
                if obstacle_reach is not None:
                    reach[obstacle_of >= 0] += obstacle_reach[obstacle_of[obstacle_of >= 0]]
                if pair_reach is not None:
                    reach += pair_reach
                inside = np.flatnonzero(every.distance < reach)
                assert sorted(near.index.tolist()) == inside.tolist()
                order = np.argsort(near.index)
                np.testing.assert_allclose(near.distance[order], every.distance[inside], atol=1e-12)
                np.testing.assert_allclose(near.point_robot[order], every.point_robot[inside], atol=1e-12)
                np.testing.assert_allclose(near.normal[order], every.normal[inside], atol=1e-12)
                if inside.size:
                    assert nearest == pytest.approx(smallest, abs=1e-9)
                else:
                    assert nearest <= smallest + 1e-9
            d_obs = model.obstacle_distances(q)
            for k, d in zip((0, n - 1), to_cloud, strict=True):
                assert d_obs[k] == pytest.approx(float(d[feature].min()), abs=1e-9)
        point = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0])
        surface = model.surface_distances(point)
        for k, cloud, v in zip((0, n - 1), clouds, voxels, strict=True):
            want = np.linalg.norm(v - point, axis=1).min() - oracle_radius(cloud.resolution_m, cloud.inflation_m)
            assert surface[k] == pytest.approx(want, abs=1e-12)


def test_the_compiled_kinematics_and_pinocchio_s_placements_give_the_same_distances() -> None:
    """A model whose joints the compiled forward kinematics does not know reads Pinocchio's placements instead;
    both ways must agree."""
    rng = np.random.default_rng(8)
    robot = RobotModel.from_name("ur5e")
    cloud = PointCloud(rng.normal([0.3, 0.2, 0.4], 0.2, (2000, 3)), 0.02)
    compiled, read = CollisionModel(robot, [cloud]), CollisionModel(robot, [cloud])
    assert compiled._segments.compiled
    read._segments.compiled = False
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, robot.nq)
        np.testing.assert_allclose(compiled.all_distances(q).distance, read.all_distances(q).distance, atol=1e-12)


def test_a_new_cloud_is_swapped_in_without_a_rebuild() -> None:
    rng = np.random.default_rng(9)
    robot = RobotModel.from_name("ur5e")
    oracle = ClearanceOracle("ur5e")
    sphere = Sphere([0.3, -0.3, 0.5], 0.05)
    first = PointCloud(rng.normal([0.4, 0.3, 0.3], 0.1, (3000, 3)))
    model = CollisionModel(robot, [sphere, first])
    pairs, robot_gm, sphere_gm = model.pairs, model._robot_gm, model._obstacle_groups[0].gm
    points = rng.normal([0.2, 0.4, 0.5], 0.1, (3000, 3))
    second = PointCloud(points, 0.03, 0.01)
    model.set_obstacles([sphere.moved_to(np.array([0.3, -0.3, 0.45])), second])
    assert model.pairs is pairs and model._robot_gm is robot_gm and model._obstacle_groups[0].gm is sphere_gm
    q = np.array(REACH_START)
    a, b = oracle.segments(q)
    want = Nearest(a, b, oracle.radius, oracle_voxels(points, 0.03), oracle_radius(0.03, 0.01)).distance
    np.testing.assert_allclose(model.all_distances(q).distance[np.arange(len(a)) * 2 + 1], want, atol=1e-9)
    model.set_obstacles([second, sphere])  # another kind in each place: rebuilt
    assert model.pairs is not pairs
    controller = Controller(None, robot, ControllerConfig(mode="model"))
    controller.set_obstacles([first])
    before = controller.collision.pairs
    controller.set_obstacles([second])
    assert controller.collision.pairs is before


# -- the controller ---------------------------------------------------------------------------------------------------


def test_a_controller_reaching_past_a_cloud_keeps_its_clearance_on_every_cycle() -> None:
    """Model mode, the UR5e reaching past a crate seen as a cloud that the camera refreshes at 30 Hz (a new noisy
    cloud every 17 cycles): every command keeps the obstacle clearance to the voxel spheres by the oracle (and so to
    the points), and the arm comes close enough that the filter has to hold it there."""
    rng = np.random.default_rng(21)
    robot = RobotModel.from_name("ur5e")
    oracle = ClearanceOracle("ur5e")
    controller = Controller(None, robot, ControllerConfig(mode="model"))
    clearance = controller.config.safety.obstacle_clearance_m
    res, inflation = 0.02, 0.005
    radius = oracle_radius(res, inflation)
    crate = (np.array([0.1, -0.45, 0.2]), np.array([0.3, 0.2, 0.25]))

    def frame() -> tuple[PointCloud, np.ndarray, np.ndarray]:
        points = box_surface(2500, *crate, rng)
        return PointCloud(points, res, inflation), points, oracle_voxels(points, res)

    cloud, points, centers = frame()
    controller.set_obstacles([cloud])
    controller.set_target(REACH_TARGET)
    q, qd = REACH_START.copy(), np.zeros(robot.nq)
    closest = math.inf
    statuses: dict[str, int] = {}
    for k in range(1800):
        if k % 17 == 16:
            cloud, points, centers = frame()
            controller.set_obstacles([cloud])
        cmd = controller.step(RobotState(q, qd, k * 0.002))
        statuses[cmd.status] = statuses.get(cmd.status, 0) + 1
        q, qd = cmd.q, cmd.qd
        a, b = oracle.segments(q)
        d = float(Nearest(a, b, oracle.radius, centers, radius).distance.min())
        assert d >= clearance - 1e-9, f"cycle {k}: {d:.5f} m from the cloud's spheres"
        assert float(to_points(points, a, b, oracle.radius).min()) >= d - 1e-12
        closest = min(closest, d)
    assert closest < clearance + 0.01  # the filter held the arm near its clearance
    assert statuses.get("fault", 0) == 0 and statuses.get("stopped", 0) == 0


# -- telemetry and the live view --------------------------------------------------------------------------------------


def test_a_record_of_a_cloud_reads_back_as_its_voxel_spheres(tmp_path) -> None:
    pytest.importorskip("mcap")
    jsonschema = pytest.importorskip("jsonschema")
    from ippo_ctrl.control import JointCommand
    from ippo_ctrl.control.types import Diagnostics
    from ippo_ctrl.view.record import OBSTACLE_SCHEMA, Recorder
    from ippo_ctrl.view.replay import obstacles_from_dicts, read_record

    rng = np.random.default_rng(12)
    cloud = PointCloud(rng.normal([0.4, -0.3, 0.3], 0.05, (800, 3)), 0.025, 0.004, velocity=[0.0, 0.1, 0.0])
    turned = cloud.moved_to(cloud.center + 0.05, np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    scenes = [(cloud, Sphere([0.2, 0.4, 0.5], 0.03)), (turned, Sphere([0.2, 0.4, 0.5], 0.03))]
    state = RobotState(REACH_START, np.zeros(6), 0.0)
    hold = JointCommand(REACH_START, np.zeros(6), np.zeros(6), "ok", Diagnostics(np.inf, (), 0.0, "", False))
    path = tmp_path / "cloud.mcap"
    with Recorder(path, drop_when_full=False) as recorder:
        recorder.begin("loop", {"robot": "ur5e", "rate_hz": 500.0, "joint_names": []})
        for k, obstacles in enumerate(scenes):
            recorder.cycle(k, 0.002 * k, state, hold, (0.0, 0.0, 0.0, False), np.array([0.4, 0.0, 0.4]), obstacles)
        recorder.end({})
    (run,) = read_record(path)
    assert [s["cycle"] for s in run.scenes] == [0, 1]
    validator = jsonschema.Draft202012Validator(OBSTACLE_SCHEMA)
    for scene, want in zip(run.scenes, scenes, strict=True):
        assert all(validator.is_valid(data) for data in scene["obstacles"])
        back = obstacles_from_dicts(scene["obstacles"])
        assert isinstance(back[0], PointCloud) and isinstance(back[1], Sphere)
        np.testing.assert_allclose(back[0].sphere_centers, want[0].sphere_centers, atol=1e-12)
        assert back[0].sphere_radius == pytest.approx(want[0].sphere_radius, abs=1e-15)
        np.testing.assert_allclose(back[0].velocity, [0.0, 0.1, 0.0])
    assert not validator.is_valid({k: v for k, v in shape_to_dict(cloud).items() if k != "voxels"})


def test_the_live_scene_draws_a_cloud_as_its_voxel_centres_and_rebuilds_it_only_when_it_changes() -> None:
    pytest.importorskip("viser")
    import pickle

    from ippo_ctrl.robot.collision import TABLE_TOP
    from ippo_ctrl.view.live import ViewFrame
    from ippo_ctrl.view.live_scene import LiveScene

    def frame(obstacles: tuple) -> ViewFrame:  # through pickle, as the scene's process receives it
        made = ViewFrame(0.0, REACH_START, REACH_START, "ok", "", (), np.inf, np.array([0.4, 0.0, 0.4]), obstacles)
        return pickle.loads(pickle.dumps(made))

    rng = np.random.default_rng(13)
    scene = LiveScene("127.0.0.1", 18560)
    try:
        scene.bind(RobotModel.from_name("ur5e"), {"obstacle": 0.02}, TABLE_TOP)
        cloud = PointCloud(rng.normal([0.4, -0.3, 0.3], 0.05, (800, 3)), 0.02, 0.005)
        scene.draw(frame((cloud,)))
        assert scene.errors == 0
        (node,) = scene.obstacle_nodes
        assert type(node.shape).__name__ == "PointCloudHandle"
        np.testing.assert_allclose(node.shape.points, cloud.voxels, atol=1e-6)
        assert node.shape.point_size == pytest.approx(2 * cloud.sphere_radius)
        np.testing.assert_allclose(node.holder.position, cloud.center)
        assert isinstance(scene.collision.obstacles[0], PointCloud)
        scene.draw(frame((cloud.moved_to(cloud.center + 0.1),)))  # moved: the same node, placed anew
        assert scene.obstacle_nodes[0].shape is node.shape
        np.testing.assert_allclose(scene.obstacle_nodes[0].holder.position, cloud.center + 0.1)
        other = PointCloud(rng.normal([0.4, -0.3, 0.3], 0.05, (800, 3)), 0.02, 0.005)
        scene.draw(frame((other,)))  # another cloud: drawn anew
        assert scene.obstacle_nodes[0].shape is not node.shape and scene.errors == 0
    finally:
        scene.close()


# -- the simulators and the demo's figure -----------------------------------------------------------------------------


def test_pybullet_takes_a_cloud_as_its_voxel_cubes_between_the_points_and_the_spheres() -> None:
    """PyBullet's distance to a cloud's body (its voxel cubes) lies between the oracle's to the voxel spheres and to
    the points (give or take PyBullet's 1 mm margin); a moved cloud moves the body, a new one gets a new body; an
    overlap is a contact."""
    pytest.importorskip("pybullet")
    from ippo_ctrl.sim import PyBulletSim

    rng = np.random.default_rng(14)
    robot = RobotModel.from_name("ur5e")
    oracle = ClearanceOracle("ur5e")
    q = REACH_START
    a, b = oracle.segments(q)
    near = robot.tcp_position(q) + np.array([0.0, 0.0, -0.15])
    points = box_surface(3000, near, np.array([0.2, 0.2, 0.06]), rng)
    cloud = PointCloud(points, 0.02, 0.004)
    to_spheres = float(Nearest(a, b, oracle.radius, oracle_voxels(points, 0.02), cloud.sphere_radius).distance.min())
    to_points = float(to_points_min(points, a, b, oracle.radius))
    assert to_spheres > 0.01
    with PyBulletSim(robot) as sim:
        sim.reset_joints(q)
        sim.set_obstacles([cloud])
        (got,) = sim.clearances(max_distance_m=0.1).obstacles
        assert to_spheres - 1.5e-3 <= got <= to_points + 1e-3
        body = sim.obstacle_bodies[0]
        sim.set_obstacles([cloud.moved_to(cloud.center + np.array([0.0, 0.0, -0.05]))])
        assert sim.obstacle_bodies[0] == body
        (lower,) = sim.clearances(max_distance_m=0.2).obstacles
        assert lower == pytest.approx(got + 0.05, abs=0.02)  # the nearest capsule hangs above it
        other = PointCloud(points, 0.02, 0.004)
        sim.set_obstacles([other])
        assert sim._obstacle_bodies[0].key == other.geometry_key  # a body of its own (PyBullet reuses ids)
        sim.set_obstacles([PointCloud(np.concatenate([a, b]), 0.02)])  # on the arm's own segments
        sim.step(1)
        assert sim.detect_contacts().obstacles == (0,)


def to_points_min(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius: np.ndarray) -> float:
    """The capsules' smallest surface distance [m] to the raw points."""
    return float(to_points(points, a, b, radius).min())


def test_mujoco_refuses_a_cloud_clearly() -> None:
    pytest.importorskip("mujoco")
    from ippo_ctrl.sim.mujoco_sim import MuJoCoSim

    sim = MuJoCoSim(RobotModel.from_name("ur5e"))
    with pytest.raises(InvalidInputError, match="point clouds are not supported here yet"):
        sim.set_obstacles([PointCloud(np.zeros((3, 3)))])


def test_the_demo_outlines_a_cloud_around_its_spheres() -> None:
    from ippo_ctrl.demo import OUTLINE_POINTS, projected_outline

    rng = np.random.default_rng(15)
    cloud = PointCloud(rng.normal([0.3, 0.2, 0.4], 0.05, (400, 3)), 0.02, 0.01)
    outline = projected_outline(cloud, 0, 1)
    # Every voxel sphere's disc inside the hull (of OUTLINE_POINTS samples on each disc's rim): each centre at
    # least the disc's inner radius inside every edge.
    edges = np.roll(outline, -1, axis=0) - outline
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals *= np.sign(np.einsum("ij,ij->i", normals, outline - outline.mean(axis=0)))[:, None]  # outward
    beyond = np.einsum("ij,kj->ki", normals, cloud.sphere_centers[:, :2]) - np.einsum("ij,ij->i", normals, outline)
    assert np.all(beyond <= -cloud.sphere_radius * np.cos(np.pi / OUTLINE_POINTS) + 1e-9)


def test_warm_up_compiles_every_kernel_variant_the_queries_use() -> None:
    """After ``warm_up`` no query with a cloud (built from points, moved, turned or read back from voxels) compiles a
    kernel again: a real-time loop then never waits for numba."""
    from ippo_ctrl.robot import cloud as kernels

    kernels.warm_up()
    dispatchers = (kernels.cloud_distances, kernels.placed_segments, kernels.capsule_segments)
    before = [len(d.signatures) for d in dispatchers]
    rng = np.random.default_rng(16)
    robot = RobotModel.from_name("ur5e")
    cloud = PointCloud(rng.normal([0.4, 0.0, 0.4], 0.1, (500, 3)))
    turned = cloud.moved_to(cloud.center + 0.1, np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    model = CollisionModel(robot, [cloud, Sphere([0.0, 0.5, 0.5], 0.05)])
    for shape in (cloud, turned, shape_from_dict(shape_to_dict(turned))):
        model.set_obstacles([shape, Sphere([0.0, 0.5, 0.5], 0.05)])
        q = rng.uniform(-np.pi, np.pi, robot.nq)
        model.min_distance(q)
        model.near_set(q, 0.25, jacobians=True, pair_reach_m=np.full(len(model.pairs), 0.01))
        model.all_distances(q)
        model.obstacle_distances(q)
        model.surface_distances(np.array([0.4, 0.0, 0.4]))
        model._segments.compiled = False
        model.min_distance(tuple(q.tolist()))
        model._segments.compiled = True
    assert [len(d.signatures) for d in dispatchers] == before
