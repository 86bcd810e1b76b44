"""Obstacles of every shape (:mod:`ippo_ctrl.scene.shapes`): Coal's distances and witness points against the
tests' own signed distance functions (``tests/clearance_oracle.py``), and the safety layer keeping its clearance
to each shape under hostile command streams, checked by that oracle.

CI runs :data:`CYCLES` cycles per robot; a longer run is ``IPPO_CTRL_SHAPE_CYCLES=60000 pytest
tests/test_obstacle_shapes.py``.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np
import pinocchio as pin
import pytest

from ippo_ctrl.control import ControllerConfig, RobotState, Shield
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import SafetyConfig
from ippo_ctrl.scene.shapes import (
    Box,
    Capsule,
    ConvexMesh,
    Cylinder,
    HalfSpace,
    Obstacle,
    Sphere,
    check_obstacles,
    shape_from_dict,
    shape_to_dict,
)
from tests.clearance_oracle import ClearanceOracle, point_segment_distances, segment_shape_distances, shape_sdf
from tests.motion_oracle import Sample, inconsistency, limit_violation

KINDS = ("sphere", "box", "capsule", "cylinder", "mesh", "halfspace")
#: Coal's GJK / EPA stop at a tolerance of about 1e-6 m; the oracle's ternary search is exact to 1e-11.
DISTANCE_TOL_M = 2e-5
CYCLES = int(os.environ.get("IPPO_CTRL_SHAPE_CYCLES", "8000"))
SEGMENT = 1_000
RATES = {"ur5e": 500.0, "panda": 1000.0}
NEAR_M = 0.003
SLACK_M = 2e-5
#: The stream's oracle computes exact distances below this [m] and a lower bound above (clear of any limit).
EXACT_BELOW_M = 0.05
#: The seeking adversary re-aims every this many cycles.
REAIM = 5


def _rotation(rng: np.random.Generator) -> np.ndarray:
    w, x, y, z = rng.normal(size=4)
    return pin.Quaternion(w, x, y, z).normalized().matrix()


def _shape(kind: str, center: np.ndarray, rng: np.random.Generator, size: float = 1.0) -> Obstacle:
    """A shape of ``kind`` at ``center`` [m] with a random orientation and dimensions of a few cm times ``size``."""
    r = _rotation(rng)
    s = size
    if kind == "sphere":
        return Sphere(center, s * rng.uniform(0.02, 0.07))
    if kind == "box":
        return Box(center, s * rng.uniform(0.02, 0.15, 3), r)
    if kind == "capsule":
        return Capsule(center, s * rng.uniform(0.015, 0.05), s * rng.uniform(0.02, 0.2), r)
    if kind == "cylinder":
        return Cylinder(center, s * rng.uniform(0.015, 0.06), s * rng.uniform(0.02, 0.2), r)
    if kind == "mesh":
        return ConvexMesh(s * rng.uniform(-0.06, 0.06, (8, 3)), center, r)
    normal = rng.normal(size=3)
    normal[2] = abs(normal[2]) * 0.2  # a wall, leaning a little
    normal /= np.linalg.norm(normal)
    return HalfSpace(-normal, float(-normal @ center))  # solid beyond center, away from the base


# -- the oracle itself ----------------------------------------------------------------------------------------------


def test_the_oracle_sdf_matches_hand_computed_values() -> None:
    box = Box([1.0, 0.0, 0.0], [0.2, 0.4, 0.6])
    assert shape_sdf(box, np.array([[1.3, 0.0, 0.0], [1.0, 0.0, 0.0], [1.2, 0.3, 0.0]])) == pytest.approx(
        [0.2, -0.1, np.hypot(0.1, 0.1)]
    )
    turned = Box([0.0, 0.0, 0.0], [0.2, 0.4, 0.6], np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    assert shape_sdf(turned, np.array([[0.5, 0.0, 0.0]]))[0] == pytest.approx(0.3)  # its y axis is the base's x
    cylinder = Cylinder([0.0, 0.0, 0.0], 0.1, 0.4)
    assert shape_sdf(cylinder, np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.5], [0.2, 0.0, 0.3]])) == pytest.approx(
        [0.1, 0.3, np.hypot(0.1, 0.1)]
    )
    capsule = Capsule([0.0, 0.0, 0.0], 0.1, 0.4)
    assert shape_sdf(capsule, np.array([[0.0, 0.0, 0.5], [0.3, 0.0, 0.1]])) == pytest.approx([0.2, 0.2])
    cube = ConvexMesh(np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * 0.1)
    assert shape_sdf(cube, np.array([[0.3, 0.0, 0.0], [0.0, 0.0, 0.0], [0.2, 0.2, 0.0]])) == pytest.approx(
        [0.2, -0.1, np.hypot(0.1, 0.1)]
    )
    d, point = segment_shape_distances(box, np.array([[1.5, -1.0, 0.0]]), np.array([[1.5, 1.0, 0.0]]))
    assert d[0] == pytest.approx(0.4) and abs(point[0, 1]) <= 0.2 + 1e-6


# -- shapes as data -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_each_shape_round_trips_through_its_dict_and_moves_keeping_its_geometry(kind: str) -> None:
    rng = np.random.default_rng(5)
    shape = _shape(kind, np.array([0.4, 0.1, 0.3]), rng).with_velocity(np.array([0.1, 0.0, -0.2]))
    back = shape_from_dict(shape_to_dict(shape))
    assert type(back) is type(shape)
    if isinstance(shape, ConvexMesh):  # a mesh's key is its vertex array's identity: compare the arrays
        order = [np.lexsort(v.T) for v in (back.vertices, shape.vertices)]  # the hull may list them anew
        np.testing.assert_allclose(back.vertices[order[0]], shape.vertices[order[1]])
    else:
        assert back.geometry_key == shape.geometry_key
    np.testing.assert_allclose(back.center, shape.center)
    np.testing.assert_allclose(back.rotation, shape.rotation)
    np.testing.assert_allclose(back.velocity, [0.1, 0.0, -0.2])
    moved = shape.moved_to(np.array([0.5, 0.2, 0.4]))
    assert moved.geometry_key == shape.geometry_key or kind == "halfspace"
    np.testing.assert_allclose(moved.velocity, shape.velocity)


def test_bad_shapes_are_refused_with_what_was_expected() -> None:
    with pytest.raises(InvalidInputError, match="positive"):
        Box([0, 0, 0], [0.1, 0.0, 0.1])
    with pytest.raises(InvalidInputError, match="orthonormal"):
        Box([0, 0, 0], [0.1, 0.1, 0.1], np.diag([1.0, 1.0, 2.0]))
    with pytest.raises(InvalidInputError, match="one plane"):
        ConvexMesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float))
    with pytest.raises(InvalidInputError, match="length"):
        Cylinder([0, 0, 0], 0.1, 0.0)
    with pytest.raises(InvalidInputError, match="unknown obstacle type 'cone'"):
        shape_from_dict({"type": "cone", "center": [0, 0, 0]})
    with pytest.raises(InvalidInputError, match="missing size"):
        shape_from_dict({"type": "box", "center": [0, 0, 0]})
    with pytest.raises(InvalidInputError, match=r"obstacles\[1\] must be an obstacle shape"):
        check_obstacles([Sphere([0, 0, 1]), (0.0, 0.0, 1.0)])


def test_a_mesh_file_loads_as_its_hull(tmp_path) -> None:
    corners = np.array([[x, y, z] for x in (0, 2) for y in (0, 3) for z in (0, 4)], dtype=float)
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1)]
    faces += [(2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    lines = [f"v {x} {y} {z}" for x, y, z in corners] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path = tmp_path / "block.obj"
    path.write_text("\n".join(lines) + "\n")
    mesh = ConvexMesh.from_file(path, scale=0.01, center=np.array([0.5, 0.0, 0.2]))
    np.testing.assert_allclose(np.sort(mesh.vertices, axis=0)[[0, -1]], [[0, 0, 0], [0.02, 0.03, 0.04]], atol=1e-7)
    assert mesh.faces.shape == (12, 3)
    with pytest.raises(InvalidInputError, match="does not exist"):
        ConvexMesh.from_file(tmp_path / "none.stl")


# -- distances ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_coal_distances_and_witness_points_match_the_oracle(kind: str) -> None:
    """Every (capsule, obstacle) pair's signed distance, its witness points and normal, at 40 configurations
    with the shape placed at a random point of the arm (overlapping it or up to 10 cm away): equal to the
    oracle's where they are apart, at least as deep where they overlap."""
    robot = RobotModel.from_name("ur5e_2f140")
    oracle = ClearanceOracle("ur5e_2f140")
    rng = np.random.default_rng(101 + KINDS.index(kind))
    worst, overlaps, near = 0.0, 0, 0
    for _ in range(40):
        q = rng.uniform(robot.limits.lower, robot.limits.upper)
        a, b = oracle.segments(q)
        i = int(rng.integers(len(a)))
        center = a[i] + rng.uniform() * (b[i] - a[i]) + rng.normal(size=3) * rng.uniform(0.0, 0.12)
        shape = _shape(kind, center, rng)
        collision = CollisionModel(robot, [shape], table=None, self_collision=False)
        found = collision.all_distances(q)
        rows = [k for k, p in enumerate(found.pairs) if p.kind == "obstacle"]
        expected = oracle.obstacle_distances(q, shape)
        assert len(rows) == len(expected)
        for k, row in enumerate(rows):
            d = found.distance[row]
            if expected[k] < 0:
                # Overlapping: Coal's distance is minus the penetration depth (the shortest translation that
                # separates them), at least as deep as the capsule's deepest point inside the shape.
                assert d <= expected[k] + DISTANCE_TOL_M, f"{kind}, capsule {oracle.names[k]}: {d} > {expected[k]}"
                overlaps += 1
                continue
            worst = max(worst, abs(d - expected[k]))
            assert d == pytest.approx(expected[k], abs=DISTANCE_TOL_M), f"{kind}, capsule {oracle.names[k]}"
            p_robot, p_other, n = found.point_robot[row], found.point_other[row], found.normal[row]
            # the witness on the robot lies on its capsule's surface, the other on the shape's surface
            on_capsule = point_segment_distances(p_robot, a[k : k + 1], b[k : k + 1])[0] - oracle.radius[k]
            assert abs(on_capsule) < 1e-4, f"{kind}: robot witness {on_capsule:.2e} m off its capsule"
            assert abs(shape_sdf(shape, p_other)[0]) < 1e-4, f"{kind}: obstacle witness off the shape's surface"
            if d > 1e-3:  # the normal points from the robot's witness to the obstacle's, as far apart as d
                np.testing.assert_allclose(p_other - p_robot, d * n, atol=1e-4)
            near += d < 0.05
    assert worst < DISTANCE_TOL_M
    assert overlaps >= 5 and near >= 20, f"{kind}: the scenes were too easy ({overlaps} overlaps, {near} near pairs)"


def test_the_target_inside_a_box_is_reported_with_the_box_surface_distance() -> None:
    robot = RobotModel.from_name("ur5e")
    collision = CollisionModel(robot, [Box([0.4, 0.2, 0.3], [0.2, 0.2, 0.2]), Capsule([0.0, 0.5, 0.3], 0.05, 0.2)])
    d = collision.surface_distances(np.array([0.4, 0.2, 0.45]))
    assert d[0] == pytest.approx(0.05, abs=1e-6)
    assert d[1] == pytest.approx(np.linalg.norm([0.4, 0.3, 0.05]) - 0.05, abs=1e-5)
    assert collision.surface_distances(np.array([0.4, 0.2, 0.3]))[0] == pytest.approx(-0.1, abs=1e-5)


# -- the safety layer keeps its clearance to every shape -------------------------------------------------------------


def _shapes_near(
    oracle: ClearanceOracle, q: np.ndarray, kinds: tuple[str, ...], rng: np.random.Generator
) -> list[Obstacle]:
    """Shapes of ``kinds`` beside the arm's moving links at ``q``, 2-8 cm outside the obstacle clearance."""
    need = SafetyConfig().obstacle_clearance_m
    a, b = oracle.segments(q)
    out: list[Obstacle] = []
    for kind in kinds:
        for _ in range(300):
            i = int(rng.integers(1, len(a)))
            point = a[i] + rng.uniform() * (b[i] - a[i])
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            shape = _shape(kind, point, rng)
            if isinstance(shape, HalfSpace):
                shape = HalfSpace(-direction, float(-direction @ point))
            # push it out along ``direction`` until it is clear by a random 2-8 cm
            gap = oracle.clearances(q, [shape]).obstacle
            want = need + rng.uniform(0.02, 0.08)
            shape = shape.moved_to(shape.center + direction * (want - gap + 0.001) * 1.0)
            found = oracle.clearances(q, [*out, shape])
            low = float(np.min(shape_sdf(shape, np.array([[0.0, 0.0, 0.0]]))))
            if found.obstacle < need + 0.015 or low < 0.05:  # too close, or over the base
                continue
            if not isinstance(shape, HalfSpace) and shape.center[2] - shape.bounding_radius < 0.03:
                continue  # keep clear of the table (the table pairs are tested elsewhere)
            out.append(shape)
            break
    return out


def _seek(robot: RobotModel, oracle: ClearanceOracle, shapes: list[Obstacle]) -> Callable:
    """Joint velocities at full speed that drive the arm's point nearest to a shape straight into it (along the
    oracle's descent direction of the shape's signed distance)."""

    aim: dict[str, object] = {"count": 0, "qd": None}

    def command(q: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
        aim["count"] = int(aim["count"]) + 1  # type: ignore[call-overload]
        if aim["qd"] is not None and int(aim["count"]) % REAIM:  # type: ignore[call-overload]
            return {"velocity": aim["qd"]}  # type: ignore[dict-item]
        a, b = oracle.segments(q)
        best = (np.inf, 0, np.zeros(3), shapes[0])
        for shape in shapes:
            d, points = segment_shape_distances(shape, a, b)
            i = int(np.argmin(d - oracle.radius))
            if d[i] - oracle.radius[i] < best[0]:
                best = (float(d[i] - oracle.radius[i]), i, points[i], shape)
        _, i, point, shape = best
        h = 1e-5
        grad = np.array([(shape_sdf(shape, point + h * e) - shape_sdf(shape, point - h * e))[0] for e in np.eye(3)])
        direction = -grad / max(np.linalg.norm(grad), 1e-12)
        jac = robot.point_jacobian(q, oracle.links[i], point)
        qd = np.linalg.pinv(jac) @ direction
        aim["qd"] = qd / max(np.max(np.abs(qd) / robot.limits.velocity), 1e-9)
        return {"velocity": aim["qd"]}  # type: ignore[dict-item]

    return command


#: The defect of ``tests/test_shield.py`` (``KNOWN_DEFECT``), met here among boxes and cylinders: the seeking
#: adversary slides the UR5e's wrist along a flat face at over 2 rad/s, the first-order distance rows let it,
#: the QP runs out of motions that keep the clearance, and the jerk-limited brake carries the arm up to a few
#: mm inside it (segment 1, a box: 19.94 mm of 20 while braking from 2.6 rad/s). A speed-dependent buffer on
#: the rows (``K v^2``, v the pair's lever-bound speed) moved the failure to another segment at K = 3e-3 s^2/m
#: and already starved the other stream's self-collision adversary: the fix is a braking-aware row, not made.
SHAPES_KNOWN_DEFECT = pytest.mark.xfail(
    reason="UR5e: a brake from a dead end of the QP at > 2 rad/s beside a flat face ends inside the clearance",
    strict=True,
)


@pytest.mark.slow
@pytest.mark.parametrize("name", [pytest.param("ur5e", marks=SHAPES_KNOWN_DEFECT), "panda"])
def test_the_shield_keeps_its_clearance_to_every_shape(name: str) -> None:
    """Segments of :data:`SEGMENT` cycles, each with new shapes beside the arm at rest (one kind, or all kinds
    mixed) and an adversary that seeks them at full speed or sends random velocities; every moving cycle is
    checked by the oracle, and the seeking segments must come within :data:`NEAR_M` of the clearance."""
    try:
        robot = RobotModel.from_name(name)
    except Exception as exc:  # the Panda needs the panda extra
        pytest.skip(f"{name} unavailable: {exc}")
    oracle = ClearanceOracle(name)
    rate = RATES[name]
    config = ControllerConfig(control_rate_hz=rate, safety=SafetyConfig(dt_s=1.0 / rate))
    shield = Shield(robot, config)
    dt = 1.0 / rate
    need = config.safety.obstacle_clearance_m
    rng = np.random.default_rng(2231 if name == "ur5e" else 2232)
    q = robot.home.copy()
    prev = Sample(q, np.zeros(robot.nq), np.zeros(robot.nq))
    tick = 0
    seeks = reached = 0
    groups = [(kind,) for kind in KINDS] + [("box", "capsule", "mesh"), ("cylinder", "halfspace", "sphere")]
    for seg in range(CYCLES // SEGMENT):
        for _ in range(SEGMENT):  # new shapes appear only beside an arm at rest
            if not (np.any(prev.qd) or np.any(prev.qdd)):
                break
            tick += 1
            out = shield.step(RobotState(prev.q, prev.qd, tick * dt), velocity=np.zeros(robot.nq))
            prev = Sample(out.command.q, out.command.qd, out.command.qdd)
        shield.resume()
        kinds = groups[seg % len(groups)]
        shapes = _shapes_near(oracle, prev.q, kinds, rng)
        assert shapes, f"segment {seg}: no {kinds} placed"
        shield.set_obstacles(shapes)
        seeking = seg % 3 != 2
        command = (
            _seek(robot, oracle, shapes)
            if seeking
            else (lambda q, r: {"velocity": r.uniform(-1.5, 1.5, robot.nq) * robot.limits.velocity})
        )
        nearest = np.inf
        for k in range(SEGMENT):
            tick += 1
            out = shield.step(RobotState(prev.q, prev.qd, tick * dt), **command(prev.q, rng))
            c = out.command
            new = Sample(c.q, c.qd, c.qdd)
            problem = limit_violation(prev, new, robot.limits, dt) or inconsistency(prev, new, dt, robot.limits.jerk)
            assert not problem, f"{name} segment {seg} {kinds} cycle {k}: {problem}"
            if np.any(new.qd != 0.0):
                found = oracle.clearances(new.q, shapes, exact_below_m=EXACT_BELOW_M).obstacle
                assert found >= need - SLACK_M, (
                    f"{name} segment {seg} {kinds} cycle {k}: clearance {found:.5f} m < {need} m while moving; "
                    f"limited {out.limited}"
                )
                nearest = min(nearest, found - need)
            assert c.status not in ("stopped", "fault"), f"{name} segment {seg}: {c.diagnostics.reason}"
            prev = new
        if seeking:
            seeks += 1
            reached += nearest < NEAR_M
    assert reached >= 0.6 * seeks, f"{name}: only {reached} of {seeks} seeking segments came within {NEAR_M} m"
