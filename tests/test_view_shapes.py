"""Every obstacle shape in the view and the telemetry: a record of boxes, capsules, cylinders, convex meshes and
half-spaces reads back as the same shapes (type, dimensions, pose), on a ``/scene`` channel whose JSON schema
they satisfy, and a record of spheres alone still reads; a replay hands the shapes to the view; the live scene
draws each shape as its own kind of node and, when only the poses change, moves those nodes instead of
rebuilding them; a drag moves an obstacle and keeps its shape."""

from __future__ import annotations

import json
import pickle
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from ippo_ctrl.control import JointCommand, RobotState
from ippo_ctrl.control.types import Diagnostics
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import (
    Box,
    Capsule,
    ConvexMesh,
    Cylinder,
    HalfSpace,
    Obstacle,
    Sphere,
)

#: A state at the start pose and a command that holds it.
START_STATE = RobotState(np.asarray(START_Q, dtype=float), np.zeros(6), 0.0)
AT_REST = JointCommand(START_STATE.q, np.zeros(6), np.zeros(6), "ok", Diagnostics(np.inf, (), 0.0, "", False))
NO_TIMING = (0.0, 0.0, 0.0, False)


def mixed_shapes(seed: int = 7) -> tuple[Obstacle, ...]:
    """A box, a capsule, a cylinder, a convex mesh and a half-space (a wall), seeded poses, beside the arm."""
    rng = np.random.default_rng(seed)

    def turn() -> np.ndarray:
        return pin.exp3(rng.normal(size=3))

    return (
        Box([0.5, -0.4, 0.3], [0.08, 0.12, 0.05], turn(), velocity=[0.0, 0.01, 0.0]),
        Capsule([0.4, 0.4, 0.4], 0.03, 0.1, turn()),
        Cylinder([-0.4, 0.4, 0.3], 0.04, 0.15, turn()),
        ConvexMesh(rng.normal(size=(24, 3)) * 0.04, center=[-0.4, -0.4, 0.5], rotation=turn()),
        HalfSpace([1.0, 0.2, 0.0], -0.9),
    )


def moved(shapes: tuple[Obstacle, ...], step: np.ndarray) -> tuple[Obstacle, ...]:
    """``shapes`` moved by ``step`` [m] and turned about z (a half-space only moves)."""
    turn = pin.exp3(np.array([0.0, 0.0, 0.3]))
    return tuple(
        o.moved_to(o.center + step) if isinstance(o, HalfSpace) else o.moved_to(o.center + step, turn @ o.rotation)
        for o in shapes
    )


def dims(shape: Obstacle) -> dict[str, Any]:
    """Everything that makes a shape (its type, dimensions, pose and velocity) as plain values; a mesh's hull
    independent of the order of its corners (a hull rebuilt from its own corners may list them in another)."""
    out: dict[str, Any] = {"type": type(shape).__name__, "velocity": shape.velocity.tolist()}
    if isinstance(shape, HalfSpace):
        return {**out, "normal": shape.normal.tolist(), "offset": shape.offset}
    out.update(center=shape.center.tolist(), rotation=shape.rotation.tolist())
    if isinstance(shape, Sphere):
        out["radius"] = shape.radius
    elif isinstance(shape, Box):
        out["size"] = shape.size.tolist()
    elif isinstance(shape, Capsule | Cylinder):
        out.update(radius=shape.radius, length=shape.length)
    else:  # the hull: its corners and its outward triangles, each as its corners from the lowest, in any order
        order = np.lexsort(shape.vertices.T[::-1])
        rank = np.empty(len(order), dtype=int)
        rank[order] = np.arange(len(order))
        triangles = [np.roll(t, -int(np.argmin(t))).tolist() for t in rank[shape.faces]]
        out.update(vertices=shape.vertices[order].tolist(), faces=sorted(triangles))
    return out


def assert_same(got: tuple[Obstacle, ...], want: tuple[Obstacle, ...]) -> None:
    """The same shapes: types, keys and integers exact, numbers to the last bits (a half-space normalises its
    normal again when it is rebuilt, which may move its last bit)."""
    assert [dims(o)["type"] for o in got] == [dims(o)["type"] for o in want]
    for g, w in zip(got, want, strict=True):
        a, b = dims(g), dims(w)
        assert a.keys() == b.keys()
        for key in a.keys() - {"type", "faces"}:
            np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-15, err_msg=f"{a['type']}.{key}")
        assert a.get("faces") == b.get("faces")


def record(path: Path, scenes: list[tuple[Obstacle, ...]]) -> None:
    """A loop run of one cycle per scene in ``scenes`` (a UR5e at rest), written by a Recorder to ``path``."""
    from ippo_ctrl.view.record import Recorder

    with Recorder(path, drop_when_full=False) as recorder:
        recorder.begin("loop", {"robot": "ur5e", "rate_hz": 500.0, "joint_names": []})
        for k, obstacles in enumerate(scenes):
            recorder.cycle(k, 0.002 * k, START_STATE, AT_REST, NO_TIMING, np.array([0.4, 0.0, 0.4]), obstacles)
        recorder.end({})


# -- telemetry ---------------------------------------------------------------------------------------------------


def test_a_record_of_every_shape_reads_back_as_the_same_shapes(tmp_path: Path) -> None:
    pytest.importorskip("mcap")
    from ippo_ctrl.view.replay import obstacles_from_dicts, read_record

    first = mixed_shapes()
    second = moved(first, np.array([0.0, 0.0, 0.05]))
    path = tmp_path / "shapes.mcap"
    record(path, [first, first, second])
    (run,) = read_record(path)
    assert run.cycles == 3 and [s["cycle"] for s in run.scenes] == [0, 2]  # written when they change
    back_first = obstacles_from_dicts(run.scenes[0]["obstacles"])
    back_second = obstacles_from_dicts(run.scenes[1]["obstacles"], back_first)
    assert_same(back_first, first)
    assert_same(back_second, second)
    # The moved mesh is the first one moved: the same hull, the same geometry_key (a collision model moves it).
    assert back_second[3].vertices is back_first[3].vertices
    assert back_second[3].geometry_key == back_first[3].geometry_key
    # Per cycle, the obstacles in force.
    _, per_cycle = run.scene_at()
    assert [[o["type"] for o in row] for row in per_cycle] == [["box", "capsule", "cylinder", "mesh", "halfspace"]] * 3


def test_the_scene_channel_declares_a_schema_every_shape_satisfies(tmp_path: Path) -> None:
    pytest.importorskip("mcap")
    jsonschema = pytest.importorskip("jsonschema")
    from mcap.reader import make_reader

    from ippo_ctrl.scene.shapes import shape_to_dict
    from ippo_ctrl.view.record import OBSTACLE_SCHEMA, SCHEMAS

    path = tmp_path / "shapes.mcap"
    shapes = (*mixed_shapes(), Sphere([0.3, 0.3, 0.3], 0.05))
    record(path, [shapes])
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        messages = list(reader.iter_messages(topics=["/scene"]))
    assert len(messages) == 1
    _, channel, message = messages[0]
    declared = json.loads(summary.schemas[channel.schema_id].data)
    assert declared == SCHEMAS["/scene"][1]
    jsonschema.Draft202012Validator.check_schema(declared)
    jsonschema.validate(json.loads(message.data), declared)
    # Old records (spheres without a type) satisfy it; a box without its size, or an unknown type, does not.
    obstacle = jsonschema.Draft202012Validator(OBSTACLE_SCHEMA)
    assert obstacle.is_valid({"center": [0.1, 0.2, 0.3], "radius": 0.025, "velocity": [0.0, 0.0, 0.0]})
    box = shape_to_dict(shapes[0])
    assert obstacle.is_valid(box)
    assert not obstacle.is_valid({k: v for k, v in box.items() if k != "size"})
    assert not obstacle.is_valid({**box, "type": "torus"})


def test_a_record_of_spheres_without_a_type_still_reads() -> None:
    from ippo_ctrl.view.replay import obstacles_from_dicts

    old = [
        {"center": [0.4, -0.2, 0.3], "radius": 0.025, "velocity": [0.0, 0.1, 0.0]},
        {"center": [0, 0, 1], "radius": 1},
    ]
    spheres = obstacles_from_dicts(old)
    assert all(isinstance(o, Sphere) for o in spheres)
    assert_same(spheres, (Sphere([0.4, -0.2, 0.3], 0.025, [0.0, 0.1, 0.0]), Sphere([0.0, 0.0, 1.0], 1.0)))


def test_a_replay_hands_the_recorded_shapes_to_the_view(tmp_path: Path) -> None:
    """replay_into publishes frames that carry the recorded shapes (a view stand-in that keeps what it is given)."""
    pytest.importorskip("mcap")
    from ippo_ctrl.view.replay import read_record, replay_into

    first = mixed_shapes(3)
    second = moved(first, np.array([0.02, 0.0, 0.0]))
    path = tmp_path / "shapes.mcap"
    record(path, [first, second, second])
    frames: list[Any] = []
    view = SimpleNamespace(rate_hz=500.0, bind=lambda robot: None, publish=frames.append, end=lambda text: None)
    assert replay_into(view, read_record(path), speed=1000.0) == 3  # type: ignore[arg-type]
    for published, want in zip(frames, (first, second, second), strict=True):
        assert_same(published.obstacles, want)
    assert frames[1].obstacles is frames[2].obstacles  # no scene change: the same shapes


# -- the live scene ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def live_scene() -> Any:
    pytest.importorskip("viser")
    from ippo_ctrl.robot.collision import TABLE_TOP
    from ippo_ctrl.robot.model import RobotModel
    from ippo_ctrl.view.live_scene import LiveScene

    scene = LiveScene("127.0.0.1", 18540)
    scene.bind(RobotModel.from_name("ur5e"), {"obstacle": 0.02}, TABLE_TOP)
    yield scene
    scene.close()


def frame(obstacles: tuple[Obstacle, ...], t_s: float = 0.0) -> Any:
    """A view frame at the start pose with ``obstacles``, through pickle as the scene process receives it."""
    from ippo_ctrl.view.live import ViewFrame

    q = np.asarray(START_Q, dtype=float)
    made = ViewFrame(t_s, q, q, "ok", "", (), np.inf, np.array([0.4, 0.0, 0.4]), obstacles)
    return pickle.loads(pickle.dumps(made))


def node_kinds(scene: Any) -> list[str]:
    return [type(node.shape).__name__ for node in scene.obstacle_nodes]


def assert_placed(scene: Any, obstacles: tuple[Obstacle, ...]) -> None:
    """Every obstacle's node at its pose: the holder at its position, the shape turned to its orientation."""
    from ippo_ctrl.view.live_scene import obstacle_pose

    assert len(scene.obstacle_nodes) == len(obstacles)
    for node, o in zip(scene.obstacle_nodes, obstacles, strict=True):
        position, wxyz = obstacle_pose(o)
        np.testing.assert_allclose(node.holder.position, position, atol=1e-12)
        np.testing.assert_allclose(node.shape.wxyz, wxyz, atol=1e-12)


def test_the_live_scene_draws_each_shape_as_its_kind_of_node(live_scene: Any) -> None:
    shapes = (Sphere([0.3, 0.3, 0.6], 0.05), *mixed_shapes())
    live_scene.draw(frame(shapes))
    assert live_scene.errors == 0
    assert node_kinds(live_scene) == ["IcosphereHandle", "BoxHandle", *["MeshHandle"] * 4]
    assert all(type(n.holder).__name__ == "TransformControlsHandle" for n in live_scene.obstacle_nodes)
    names = set(live_scene.state()["names"])
    assert {f"/obstacles/{i}/shape" for i in range(len(shapes))} <= names
    sphere, box, capsule, cylinder, mesh, wall = (n.shape for n in live_scene.obstacle_nodes)
    assert sphere.radius == pytest.approx(0.05)
    np.testing.assert_allclose(box.dimensions, [0.08, 0.12, 0.05])
    # The capsule's and the cylinder's triangles in their own frames: radius across, length (plus the caps) along z.
    for node, radius, half_z in ((capsule, 0.03, 0.05 + 0.03), (cylinder, 0.04, 0.075)):
        v = np.asarray(node.vertices, dtype=float)
        assert np.max(np.hypot(v[:, 0], v[:, 1])) == pytest.approx(radius, rel=1e-6)
        np.testing.assert_allclose([v[:, 2].min(), v[:, 2].max()], [-half_z, half_z], rtol=1e-6)
    np.testing.assert_allclose(mesh.vertices, shapes[4].vertices, rtol=1e-6)  # float32 on the wire
    np.testing.assert_array_equal(mesh.faces, shapes[4].faces)
    assert wall.opacity < 0.5 and wall.side == "double"
    assert_placed(live_scene, shapes)
    # The scene's collision model (the clearance segment) holds every shape.
    assert live_scene.collision.obstacles == live_scene.shown and len(live_scene.shown) == len(shapes)


def test_the_live_scene_only_moves_nodes_when_only_poses_change(live_scene: Any) -> None:
    shapes = mixed_shapes(11)
    live_scene.draw(frame(shapes))
    handles = [(n.holder, n.shape) for n in live_scene.obstacle_nodes]
    mesh_key = live_scene.collision.obstacles[3].geometry_key
    for k in range(1, 4):  # each frame a fresh unpickled copy, the poses moved
        now = moved(shapes, np.array([0.01 * k, -0.02 * k, 0.0]))
        live_scene.draw(frame(now, 0.1 * k))
        assert [(n.holder, n.shape) for n in live_scene.obstacle_nodes] == handles
        assert_placed(live_scene, now)
        assert live_scene.collision.obstacles[3].geometry_key == mesh_key  # the scene's collision model moved it
    # A box of another size: its node alone is rebuilt; one obstacle fewer: the last node goes.
    resized = (Box(now[0].center, [0.2, 0.1, 0.1], now[0].rotation), *now[1:])
    live_scene.draw(frame(resized, 1.0))
    after = [(n.holder, n.shape) for n in live_scene.obstacle_nodes]
    assert after[0] != handles[0] and after[1:] == handles[1:]
    np.testing.assert_allclose(after[0][1].dimensions, [0.2, 0.1, 0.1])
    live_scene.draw(frame(resized[:-1], 1.1))
    assert [(n.holder, n.shape) for n in live_scene.obstacle_nodes] == after[:-1]
    assert "/obstacles/4" not in set(live_scene.state()["names"])
    assert live_scene.errors == 0


def test_without_controls_each_shape_is_its_own_node() -> None:
    pytest.importorskip("viser")
    from ippo_ctrl.robot.model import RobotModel
    from ippo_ctrl.view.live_scene import LiveScene

    scene = LiveScene("127.0.0.1", 18550, controls=False)
    try:
        scene.bind(RobotModel.from_name("ur5e"), {}, None)
        shapes = mixed_shapes(5)
        scene.draw(frame(shapes))
        assert node_kinds(scene) == ["BoxHandle", *["MeshHandle"] * 4]
        assert all(n.holder is n.shape for n in scene.obstacle_nodes)
        assert_placed(scene, shapes)
        now = moved(shapes, np.array([0.0, 0.03, 0.0]))
        handles = [n.shape for n in scene.obstacle_nodes]
        scene.draw(frame(now, 0.1))
        assert [n.shape for n in scene.obstacle_nodes] == handles
        assert_placed(scene, now)
        assert scene.errors == 0
    finally:
        scene.close()


# -- drags -------------------------------------------------------------------------------------------------------


def test_a_drag_moves_an_obstacle_and_keeps_its_shape() -> None:
    """LiveView.apply_edits (the loop's thread) moves each dragged obstacle's centre: the same kind, size and
    orientation, standing still; a half-space's plane passes through the new point."""
    from ippo_ctrl.view.live import LiveView, _Edits

    shapes = mixed_shapes(2)
    given: list[tuple[Obstacle, ...]] = []
    collision = SimpleNamespace(obstacles=shapes)
    controller = SimpleNamespace(collision=collision, set_obstacles=given.append, set_target=lambda xyz: None)
    view = LiveView.__new__(LiveView)  # the edits alone: no scene process
    view._edits, view._applied, view._edit_lock = _Edits(0, None, {}), 0, threading.Lock()
    points = {0: np.array([0.45, -0.35, 0.25]), 3: np.array([-0.3, -0.3, 0.4]), 4: np.array([-0.5, 0.0, 0.0])}
    for index, point in points.items():
        view.move_obstacle(index, point)
    assert view.apply_edits(controller)  # type: ignore[arg-type]
    (now,) = given
    assert [type(o) for o in now] == [type(o) for o in shapes]
    for i, (before, after) in enumerate(zip(shapes, now, strict=True)):
        if i not in points:
            assert after is before
            continue
        np.testing.assert_array_equal(after.velocity, np.zeros(3))
        if isinstance(after, HalfSpace):
            np.testing.assert_allclose(after.normal, before.normal, rtol=0, atol=1e-15)
            assert after.signed_distance(points[i]) == pytest.approx(0.0, abs=1e-12)
            continue
        np.testing.assert_array_equal(after.center, points[i])
        np.testing.assert_array_equal(after.rotation, before.rotation)
        assert after.geometry_key == before.geometry_key
