"""Coal distances against the paper's point-segment formula, and the witness points and normals."""

from __future__ import annotations

import numpy as np
import pytest

from ippo_ctrl import Sphere
from ippo_ctrl.robot import CollisionModel, RobotModel
from ippo_ctrl.robot.pairs import Distances
from ippo_ctrl.scene.sampling import START_Q


def point_segment_distance(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> float:
    """The paper's eq. (8)-(10): distance from point p0 to segment p1-p2."""
    v = p2 - p1
    t = -float((p1 - p0) @ v) / float(v @ v)
    t = min(1.0, max(0.0, t))
    return float(np.linalg.norm(p1 + t * v - p0))


def segment_segment_distance(a1: np.ndarray, b1: np.ndarray, a2: np.ndarray, b2: np.ndarray) -> float:
    """Distance between two segments by ternary search over the first (the inner distance is convex)."""
    lo, hi = 0.0, 1.0
    f = lambda s: point_segment_distance(a1 + s * (b1 - a1), a2, b2)  # noqa: E731
    for _ in range(200):
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        if f(m1) <= f(m2):
            hi = m2
        else:
            lo = m1
    return f((lo + hi) / 2)


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.from_name("ur5e")


def capsule_segments(robot: RobotModel, q: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """World endpoints and radius of every capsule, from the link poses."""
    out = {}
    for cap in robot.capsules:
        pose = robot.frame_pose(q, cap.link)
        a = pose[:3, :3] @ np.asarray(cap.a) + pose[:3, 3]
        b = pose[:3, :3] @ np.asarray(cap.b) + pose[:3, 3]
        out[cap.name] = (a, b, cap.radius)
    return out


def random_scene(robot: RobotModel, rng: np.random.Generator) -> tuple[np.ndarray, list[Sphere]]:
    q = np.asarray(START_Q) + rng.uniform(-1.0, 1.0, size=6)
    # Centres near the arm, so that some spheres overlap a capsule (negative distances) and some do not.
    tcp = robot.tcp_position(q)
    spheres = [
        Sphere(tcp * rng.uniform(0.2, 1.1) + rng.normal(scale=0.1, size=3), rng.uniform(0.01, 0.1)) for _ in range(3)
    ]
    return q, spheres


def test_sphere_capsule_distance_is_point_segment_minus_radii(robot: RobotModel) -> None:
    rng = np.random.default_rng(11)
    worst, negatives = 0.0, 0
    for _ in range(200):
        q, spheres = random_scene(robot, rng)
        model = CollisionModel(robot, spheres)
        result = model.all_distances(q)
        segments = capsule_segments(robot, q)
        for row, info in enumerate(result.pairs):
            if info.kind != "obstacle":
                continue
            a, b, r_cap = segments[info.capsule]
            sphere = spheres[info.obstacle]
            expected = point_segment_distance(sphere.center, a, b) - r_cap - sphere.radius
            worst = max(worst, abs(result.distance[row] - expected))
            negatives += expected < 0
    assert worst <= 1e-9
    assert negatives > 0  # overlapping pairs were exercised too


def test_table_distance_is_lowest_capsule_point(robot: RobotModel) -> None:
    """Each capsule meets the table through its two end spheres: each row is its end's height less the radius,
    and the smaller of the two is the capsule's distance (its lowest point)."""
    rng = np.random.default_rng(12)
    model = CollisionModel(robot)
    for _ in range(100):
        q = rng.uniform(robot.limits.lower, robot.limits.upper)
        result = model.all_distances(q)
        segments = capsule_segments(robot, q)
        rows = [i for i, p in enumerate(result.pairs) if p.kind == "table"]
        capsules = {result.pairs[row].capsule for row in rows}
        assert len(rows) == 2 * len(capsules) > 0
        for row in rows:
            a, b, r = segments[result.pairs[row].capsule]
            end = a if result.pairs[row].end == "a" else b
            assert abs(result.distance[row] - (end[2] - r)) <= 1e-9
        for name in capsules:
            a, b, r = segments[name]
            lowest = min(result.distance[row] for row in rows if result.pairs[row].capsule == name)
            assert abs(lowest - (min(a[2], b[2]) - r)) <= 1e-9


def test_self_collision_distance_matches_segment_oracle(robot: RobotModel) -> None:
    rng = np.random.default_rng(13)
    model = CollisionModel(robot)
    for _ in range(30):
        q = rng.uniform(robot.limits.lower, robot.limits.upper)
        result = model.all_distances(q)
        segments = capsule_segments(robot, q)
        for row, info in enumerate(result.pairs):
            if info.kind != "self":
                continue
            a1, b1, r1 = segments[info.capsule]
            a2, b2, r2 = segments[info.other]
            expected = segment_segment_distance(a1, b1, a2, b2) - r1 - r2
            assert abs(result.distance[row] - expected) <= 1e-7


def test_witness_points_and_normal_are_consistent(robot: RobotModel) -> None:
    rng = np.random.default_rng(14)
    delta = 1e-3
    checked = 0
    for _ in range(50):
        q, spheres = random_scene(robot, rng)
        model = CollisionModel(robot, spheres, table=None, self_collision=False)
        before = model.all_distances(q)
        for k, sphere in enumerate(spheres):
            rows = [i for i, p in enumerate(before.pairs) if p.obstacle == k]
            row = min(rows, key=lambda i: before.distance[i])
            d, p_robot, p_other, n = (
                before.distance[row],
                before.point_robot[row],
                before.point_other[row],
                before.normal[row],
            )
            assert abs(np.linalg.norm(n) - 1.0) <= 1e-9
            # the witness points are d apart along the normal (for overlaps too: d < 0 flips the gap)
            np.testing.assert_allclose(p_other - p_robot, d * n, atol=1e-9)
            # the sphere's witness point is its surface point facing the capsule
            np.testing.assert_allclose(p_other, sphere.center - sphere.radius * n, atol=1e-9)
            moved = list(spheres)
            moved[k] = sphere.moved_to(sphere.center + delta * n)
            model.set_obstacles(moved)
            after = model.all_distances(q)
            assert abs(after.distance[row] - (d + delta)) <= 1e-9
            model.set_obstacles(spheres)
            checked += 1
    assert checked == 150


def test_feature_is_the_minimum_over_the_five_moving_links(robot: RobotModel) -> None:
    rng = np.random.default_rng(15)
    groups = robot.collision_layout.feature_links
    feature_links = {link for group in groups.values() for link in group}
    for _ in range(100):
        q, spheres = random_scene(robot, rng)
        model = CollisionModel(robot, spheres)
        d_obs = model.obstacle_distances(q)
        rows = model.all_distances(q)
        for k in range(3):
            expected = min(
                rows.distance[i]
                for i, p in enumerate(rows.pairs)
                if p.kind == "obstacle" and p.obstacle == k and p.link in feature_links
            )
            assert d_obs[k] == pytest.approx(expected, abs=1e-12)
    assert set(groups) == {"upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link"}


def test_base_and_shoulder_do_not_count_in_the_feature(robot: RobotModel) -> None:
    q = np.asarray(START_Q)
    beside_base = Sphere([0.0, 0.0, 0.16], 0.2)  # swallows the base and the shoulder
    model = CollisionModel(robot, [beside_base])
    assert model.min_distance(q) < 0
    assert model.obstacle_distances(q)[0] > model.min_distance(q)


def test_set_obstacles_changes_count_and_radius(robot: RobotModel) -> None:
    q = np.asarray(START_Q)
    model = CollisionModel(robot, [Sphere([0.3, -0.3, 0.3])])
    assert model.obstacle_distances(q).shape == (1,)
    model.set_obstacles([Sphere([0.3, -0.3, 0.3], 0.05), Sphere([0.5, -0.5, 0.5])])
    d = model.obstacle_distances(q)
    assert d.shape == (2,)
    fresh = CollisionModel(robot, model.obstacles).obstacle_distances(q)
    np.testing.assert_allclose(d, fresh, atol=1e-12)
    model.set_obstacles([])
    assert model.obstacle_distances(q).shape == (0,)


def test_start_pose_is_collision_free_with_self_and_table(robot: RobotModel) -> None:
    model = CollisionModel(robot)
    assert model.min_distance(np.asarray(START_Q)) > 0.0


def test_gripper_counts_as_wrist_3(robot: RobotModel) -> None:
    tool_robot = RobotModel.from_name("ur5e_2f140")
    q = np.asarray(START_Q)
    tcp = tool_robot.tcp_position(q)
    at_fingers = Sphere(tcp, 0.02)
    assert CollisionModel(tool_robot, [at_fingers]).obstacle_distances(q)[0] < 0
    assert CollisionModel(robot, [at_fingers]).obstacle_distances(q)[0] > 0.05


def assert_names_the_nearest_pair(model: CollisionModel, every: Distances) -> None:
    """``min_distance``'s pair (:attr:`CollisionModel.nearest_pair`, named) is the nearest of ``every`` pair
    (up to GJK's tolerance: a pair within 2e-6 m of the smallest distance counts as nearest)."""
    pair = model.nearest_pair
    assert pair >= 0
    assert every.distance[pair] <= float(every.distance.min()) + 2e-6
    info = model.pairs[pair]
    assert model.nearest_pair_name() == f"{info.capsule}-{info.other}"


@pytest.mark.parametrize("count", [3, 20, 200])
def test_the_broadphase_keeps_every_near_pair_and_the_exact_minimum(robot: RobotModel, count: int) -> None:
    """Past ``BROADPHASE_FROM`` obstacles, ``near_set`` and ``min_distance`` cull by bounds: the pairs inside the
    influence distance (widened per pair and per obstacle) and the smallest distance must be those of every
    pair, as ``all_distances`` gives them (which visits every pair); and ``min_distance`` names its pair. Up
    to ``BROADPHASE_FROM`` obstacles (3 here) the same must hold without the cull."""
    from ippo_ctrl.scene.shapes import Box, Capsule

    rng = np.random.default_rng(31 + count)
    for _ in range(15):
        q = rng.uniform(-np.pi, np.pi, robot.nq)
        shapes = []
        for k in range(count):
            center = rng.uniform([-1.0, -1.0, 0.0], [1.0, 1.0, 1.2])
            if k % 3 == 0:
                shapes.append(Box(center, rng.uniform(0.02, 0.2, 3)))
            elif k % 3 == 1:
                shapes.append(Capsule(center, 0.03, rng.uniform(0.0, 0.3)))
            else:
                shapes.append(Sphere(center, rng.uniform(0.01, 0.06)))
        model = CollisionModel(robot, shapes)
        every = model.all_distances(q)
        assert model.min_distance(q) == pytest.approx(float(every.distance.min()), abs=2e-6)
        assert_names_the_nearest_pair(model, every)
        widen = rng.uniform(0.0, 0.1, count)
        per_pair = rng.uniform(0.0, 0.05, len(model.pairs))
        nearest, near = model.near_set(q, 0.1, obstacle_reach_m=widen, pair_reach_m=per_pair)
        reach = 0.1 + per_pair + np.where(model._pair_obstacle >= 0, widen[model._pair_obstacle], 0.0)
        expected = set(np.flatnonzero(every.distance < reach).tolist())
        assert set(near.index.tolist()) == expected
        # GJK stops within about 1e-6 m of a box's or capsule's distance, from whichever guess it starts
        np.testing.assert_allclose(near.distance, every.distance[near.index], atol=2e-6)
        if expected:
            assert nearest == pytest.approx(float(every.distance.min()), abs=2e-6)
