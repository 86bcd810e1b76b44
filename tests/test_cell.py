"""Workcell files (ippo_ctrl/scene/cell.py, docs/cells.md): the example cells load and leave the arm's home pose
clear, every shape type and orientation form reads to the pose it describes, a cell round-trips through
save and load, bad files fail naming the file, the entry and what was expected, geometry inside the robot's
base is refused, and ``apply`` gives a controller the cell's table and obstacles."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from ippo_ctrl.control import Controller, ControllerConfig
from ippo_ctrl.exceptions import InvalidInputError, UnknownNameError
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene import Box, Capsule, Cell, ConvexMesh, Cylinder, HalfSpace, Sphere

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

CELLS = Path(__file__).resolve().parent.parent / "cells"
EXAMPLES = ("shelf_cell.toml", "bin_picking.toml")


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.from_name("ur5e_2f140")


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _write(tmp_path: Path, text: str, name: str = "cell.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# -- the example cells ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_cells_load_pass_the_check_and_leave_home_clear(
    name: str, robot: RobotModel, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="ippo_ctrl.scene.cell"):
        cell = Cell.load(CELLS / name, robot=robot)
    assert not caplog.records  # nothing touches the arm at home
    assert cell.table is not None and cell.table.offset == 0.0
    assert len(cell.obstacles) == len(cell.names) == 8
    rows = CollisionModel(robot, cell.obstacles, table=None, self_collision=False).all_distances(robot.home)
    clearance = min(d for d, info in zip(rows.distance, rows.pairs, strict=True) if info.kind == "obstacle")
    assert clearance > 0.05


def test_the_shelf_cell_expands_its_shelf() -> None:
    cell = Cell.load(CELLS / "shelf_cell.toml")
    shelf = [n for n in cell.names if n.startswith("shelf/")]
    assert shelf == [
        "shelf/board_1",
        "shelf/board_2",
        "shelf/board_3",
        "shelf/side_left",
        "shelf/side_right",
        "shelf/back",
    ]
    boards = [cell.obstacle(f"shelf/board_{k}") for k in (1, 2, 3)]
    np.testing.assert_allclose([b.center[2] for b in boards], [0.01, 0.4, 0.79], atol=1e-12)
    np.testing.assert_allclose(boards[0].size, [0.76, 0.28, 0.02], atol=1e-12)
    fixture = cell.obstacle("fixture")
    assert isinstance(fixture, Box)
    np.testing.assert_allclose(fixture.rotation, _rz(0.3), atol=1e-12)


def _pose_ik(robot: RobotModel, target: np.ndarray, rotation: np.ndarray, q0: np.ndarray) -> tuple[np.ndarray, float]:
    """Damped least squares on the TCP pose (position and orientation), angles kept in [-pi, pi)."""
    q = q0.copy()
    error = math.inf
    for _ in range(400):
        pose = robot.tcp_pose(q)
        e = np.concatenate([target - pose[:3, 3], pose[:3, :3] @ pin.log3(pose[:3, :3].T @ rotation)])
        error = float(np.linalg.norm(e))
        if error < 1e-8:
            break
        jac = robot.frame_jacobian(q, robot.tcp_frame)
        step = jac.T @ np.linalg.solve(jac @ jac.T + 1e-3 * np.eye(6), e)
        q = (q + np.clip(step, -0.2, 0.2) + np.pi) % (2 * np.pi) - np.pi
    return q, error


def test_the_shelf_cells_lower_compartments_are_reachable_without_contact(robot: RobotModel) -> None:
    cell = Cell.load(CELLS / "shelf_cell.toml", robot=robot)
    world = CollisionModel(robot, cell.obstacles, table=cell.table)
    toward_shelf = np.column_stack([(1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)])  # tool z along -y
    for board in ("shelf/board_1", "shelf/board_2"):
        top = cell.obstacle(board)
        assert isinstance(top, Box)
        target = top.center + np.array([0.0, 0.05, 0.12])  # 12 cm above the board, 10 cm inside the shelf
        q, error = _pose_ik(robot, target, toward_shelf, np.array([1.57, -1.2, 1.6, -0.4, 1.57, 0.0]))
        assert error < 1e-6, (board, error)
        assert robot.within_limits(q)
        assert world.min_distance(q) > 0.0, (board, q)


def test_the_bin_cells_parts_are_the_obj_hull_in_metres() -> None:
    cell = Cell.load(CELLS / "bin_picking.toml")
    part, tipped = cell.obstacle("part"), cell.obstacle("part_tipped")
    assert isinstance(part, ConvexMesh) and isinstance(tipped, ConvexMesh)
    assert len(part.vertices) == 12
    np.testing.assert_allclose(part.vertices.min(axis=0), [-0.04, -0.04 * math.sqrt(3) / 2, 0.0], atol=1e-6)
    np.testing.assert_allclose(part.vertices.max(axis=0), [0.04, 0.04 * math.sqrt(3) / 2, 0.03], atol=1e-6)
    np.testing.assert_allclose(part.rotation, _rz(0.4), atol=1e-12)
    np.testing.assert_allclose(tipped.rotation, _rx(math.pi / 2), atol=1e-12)
    floor = cell.obstacle("bin/floor")
    assert isinstance(floor, Box)
    lowest = (tipped.center + tipped.vertices @ tipped.rotation.T)[:, 2].min()
    assert lowest >= floor.center[2] + floor.size[2] / 2 - 1e-9  # it lies on the floor, not through it


# -- every shape and orientation --------------------------------------------------------------------------------------

CUBE_OBJ = "\n".join(
    [f"v {x} {y} {z}" for x in (-50, 50) for y in (-50, 50) for z in (-50, 50)]
    + ["f 1 2 4", "f 1 4 3", "f 5 7 8", "f 5 8 6", "f 1 5 6", "f 1 6 2", "f 3 4 8", "f 3 8 7", "f 1 3 7", "f 1 7 5"]
    + ["f 2 6 8", "f 2 8 4"]
)

EVERY_SHAPE = """
table = false

[[obstacles]]
name = "ball"
type = "sphere"
center = [0.5, 0.5, 0.5]
radius = 0.1

[[obstacles]]
name = "crate"
type = "box"
center = [0.6, 0.0, 0.2]
size = [0.2, 0.1, 0.3]
rpy = [0.1, 0.2, 0.3]

[[obstacles]]
name = "pipe"
type = "capsule"
center = [0.0, 0.6, 0.4]
radius = 0.05
length = 0.4
quaternion = [0.7071067811865476, 0.0, 0.0, 0.7071067811865476]

[[obstacles]]
name = "post"
type = "cylinder"
center = [-0.6, 0.0, 0.5]
radius = 0.04
length = 1.0
rotation = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]

[[obstacles]]
name = "cube"
type = "mesh"
file = "parts/cube.obj"
scale = 0.001
center = [0.0, -0.7, 0.3]
rpy = [0.0, 0.0, 1.5707963267948966]

[[obstacles]]
name = "wedge"
type = "mesh"
vertices = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]]
center = [0.7, 0.7, 0.0]

[[obstacles]]
name = "side_wall"
type = "halfspace"
normal = [-1.0, 0.0, 0.0]
offset = -1.2

[[obstacles]]
name = "rack"
type = "shelf"
center = [-0.8, 0.0, 0.5]
width = 0.6
depth = 0.4
height = 1.0
shelves = 3
board_thickness = 0.04
rpy = [0.0, 0.0, 1.5707963267948966]

[[obstacles]]
type = "box"
center = [0.0, 0.8, 0.05]
size = [0.1, 0.1, 0.1]
"""


@pytest.fixture
def every_shape(tmp_path: Path) -> Path:
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "cube.obj").write_text(CUBE_OBJ + "\n")
    return _write(tmp_path, EVERY_SHAPE)


def test_every_shape_type_and_orientation_form_reads_to_its_pose(every_shape: Path) -> None:
    cell = Cell.load(every_shape)
    assert cell.table is None
    assert cell.source == str(every_shape)
    rack = ["rack/board_1", "rack/board_2", "rack/board_3", "rack/side_left", "rack/side_right", "rack/back"]
    assert cell.names == ("ball", "crate", "pipe", "post", "cube", "wedge", "side_wall", *rack, "box_8")

    ball = cell.obstacle("ball")
    assert isinstance(ball, Sphere) and ball.radius == 0.1
    np.testing.assert_array_equal(ball.center, [0.5, 0.5, 0.5])

    crate = cell.obstacle("crate")  # roll about x, then pitch about y, then yaw about z (fixed axes)
    assert isinstance(crate, Box)
    np.testing.assert_allclose(crate.rotation, _rz(0.3) @ _ry(0.2) @ _rx(0.1), atol=1e-12)
    np.testing.assert_array_equal(crate.size, [0.2, 0.1, 0.3])

    pipe = cell.obstacle("pipe")  # a quarter turn about x: its segment lies along -y
    assert isinstance(pipe, Capsule) and (pipe.radius, pipe.length) == (0.05, 0.4)
    np.testing.assert_allclose(pipe.rotation, _rx(math.pi / 2), atol=1e-12)
    np.testing.assert_allclose(pipe.rotation[:, 2], [0.0, -1.0, 0.0], atol=1e-12)

    post = cell.obstacle("post")
    assert isinstance(post, Cylinder) and (post.radius, post.length) == (0.04, 1.0)
    np.testing.assert_array_equal(post.rotation, _rz(math.pi / 2).round())

    cube = cell.obstacle("cube")  # millimetres scaled to metres, turned a quarter about z
    assert isinstance(cube, ConvexMesh) and len(cube.vertices) == 8
    np.testing.assert_allclose(np.abs(cube.vertices), 0.05, atol=1e-12)
    np.testing.assert_allclose(cube.rotation, _rz(math.pi / 2), atol=1e-12)
    np.testing.assert_array_equal(cube.center, [0.0, -0.7, 0.3])

    wedge = cell.obstacle("wedge")
    assert isinstance(wedge, ConvexMesh) and len(wedge.vertices) == 4
    np.testing.assert_array_equal(wedge.rotation, np.eye(3))

    wall = cell.obstacle("side_wall")
    assert isinstance(wall, HalfSpace)
    np.testing.assert_array_equal(wall.normal, [-1.0, 0.0, 0.0])
    assert wall.offset == -1.2

    # The shelf: its own x (width) turned onto the base's y, its back panel (own -y) onto the base's +x.
    boards = [cell.obstacle(f"rack/board_{k}") for k in (1, 2, 3)]
    for board, z in zip(boards, (0.02, 0.5, 0.98), strict=True):
        assert isinstance(board, Box)
        np.testing.assert_allclose(board.center, [-0.8 - 0.02, 0.0, z], atol=1e-12)
        np.testing.assert_allclose(board.size, [0.52, 0.36, 0.04], atol=1e-12)
        np.testing.assert_allclose(board.rotation, _rz(math.pi / 2), atol=1e-12)
    left, right, back = (cell.obstacle(f"rack/{part}") for part in ("side_left", "side_right", "back"))
    assert isinstance(left, Box) and isinstance(right, Box) and isinstance(back, Box)
    np.testing.assert_allclose(left.center, [-0.8, -0.28, 0.5], atol=1e-12)
    np.testing.assert_allclose(right.center, [-0.8, 0.28, 0.5], atol=1e-12)
    np.testing.assert_allclose(left.size, [0.04, 0.4, 1.0], atol=1e-12)
    np.testing.assert_allclose(back.center, [-0.8 + 0.18, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(back.size, [0.52, 0.04, 1.0], atol=1e-12)

    unnamed = cell.obstacle("box_8")  # an entry without a name is called <type>_<index>
    assert isinstance(unnamed, Box)


def test_a_shelf_without_back_has_full_depth_boards(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        'table = false\n[[obstacles]]\nname = "open"\ntype = "shelf"\ncenter = [0.0, 1.0, 0.3]\n'
        "width = 0.5\ndepth = 0.3\nheight = 0.6\nshelves = 2\nback = false\n",
    )
    cell = Cell.load(path)
    assert cell.names == ("open/board_1", "open/board_2", "open/side_left", "open/side_right")
    board = cell.obstacle("open/board_1")
    assert isinstance(board, Box)
    np.testing.assert_allclose(board.size, [0.46, 0.3, 0.02], atol=1e-12)  # the default thickness, 2 cm
    np.testing.assert_allclose(board.center, [0.0, 1.0, 0.01], atol=1e-12)


@pytest.mark.parametrize(
    ("text", "height"),
    [("", 0.0), ("[table]\n", 0.0), ("[table]\nheight = -0.25\n", -0.25), ("table = false\n", None)],
)
def test_the_table_forms(tmp_path: Path, text: str, height: float | None) -> None:
    cell = Cell.load(_write(tmp_path, text))
    if height is None:
        assert cell.table is None
    else:
        assert isinstance(cell.table, HalfSpace) and cell.table.offset == height
        np.testing.assert_array_equal(cell.table.normal, [0.0, 0.0, 1.0])
    assert cell.obstacles == ()


# -- round trip ----------------------------------------------------------------------------------------------------


def _assert_same(a: Cell, b: Cell) -> None:
    assert a.names == b.names
    assert (a.table is None) == (b.table is None)
    if a.table is not None and b.table is not None:
        assert a.table.offset == b.table.offset
    for x, y in zip(a.obstacles, b.obstacles, strict=True):
        assert type(x) is type(y)
        np.testing.assert_array_equal(x.center, y.center)
        np.testing.assert_array_equal(x.rotation, y.rotation)
        assert x.geometry_key[1:] == y.geometry_key[1:] or isinstance(x, ConvexMesh)
        if isinstance(x, ConvexMesh) and isinstance(y, ConvexMesh):
            assert sorted(map(tuple, x.vertices.tolist())) == sorted(map(tuple, y.vertices.tolist()))


def test_a_cell_round_trips_through_save_and_load(every_shape: Path, tmp_path: Path) -> None:
    cell = Cell.load(every_shape)
    out = tmp_path / "saved" / "again.toml"
    out.parent.mkdir()
    cell.save(out)
    again = Cell.load(out)
    _assert_same(cell, again)
    assert again.to_dict() == cell.to_dict()
    assert tomllib.loads(out.read_text()) == cell.to_dict()  # plain TOML, read by the standard library


@pytest.mark.parametrize("name", EXAMPLES)
def test_the_example_cells_round_trip(name: str, tmp_path: Path) -> None:
    cell = Cell.load(CELLS / name)
    cell.save(tmp_path / name)
    again = Cell.load(tmp_path / name)
    _assert_same(cell, again)
    assert again.to_dict() == cell.to_dict()


def test_names_with_quotes_and_backslashes_round_trip(tmp_path: Path) -> None:
    name = 'odd "name" \\ with\ttab and é'
    cell = Cell(HalfSpace.table_top(-0.1), (Sphere([1.0, 0.0, 0.0], 0.1),), (name,))
    cell.save(tmp_path / "odd.toml")
    assert Cell.load(tmp_path / "odd.toml").names == (name,)


# -- bad files -----------------------------------------------------------------------------------------------------

BOX = 'name = "crate"\ntype = "box"\ncenter = [0.6, 0.0, 0.2]\n'
GOOD = '[[obstacles]]\nname = "ok"\ntype = "sphere"\ncenter = [0.8, 0.0, 0.5]\nradius = 0.05\n'


@pytest.mark.parametrize(
    ("entry", "expected"),
    [
        ('name = "crate"\ntype = "cone"\ncenter = [0.6, 0.0, 0.2]\n', "unknown type 'cone' (known: sphere, box"),
        (BOX + "size = [-0.1, 0.1, 0.1]\n", "Box.size must be positive"),
        (BOX, "missing key size (a box needs center, size"),
        (BOX + 'size = [0.1, 0.1, 0.1]\ncolour = "red"\n', "unknown key colour"),
        (
            BOX + "size = [0.1, 0.1, 0.1]\nrpy = [0.0, 0.0, 0.1]\nquaternion = [0.0, 0.0, 0.0, 1.0]\n",
            "not rpy and quaternion",
        ),
        (BOX + "size = [0.1, 0.1]\n", "Box.size must have shape (3,)"),
        (BOX + "size = [0.1, true, 0.1]\n", "size must be numbers"),
        (BOX + "size = [0.1, 0.1, 0.1]\nquaternion = [0.0, 0.0, 0.5, 0.5]\n", "quaternion [x, y, z, w] must have unit"),
        (
            BOX + "size = [0.1, 0.1, 0.1]\nrotation = [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]]\n",
            "orthonormal",
        ),
        (BOX + "size = [0.1, 0.1, 0.1]\nrpy = [0.0, 0.1]\n", "rpy [roll, pitch, yaw] (rad) must have shape (3,)"),
        (
            'name = "crate"\ntype = "sphere"\ncenter = [0.6, 0.0, 0.2]\nradius = 0.1\nrpy = [0.0, 0.0, 0.1]\n',
            "unknown key rpy",
        ),
        (
            'name = "crate"\ntype = "mesh"\nfile = "meshes/missing.stl"\n',
            "mesh file 'meshes/missing.stl' does not exist",
        ),
        ('name = "crate"\ntype = "mesh"\n', "a mesh needs one of file (a mesh file) or vertices"),
        (
            'name = "crate"\ntype = "mesh"\n'
            "vertices = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]]\n",
            "lie in one plane",
        ),
        (
            'name = "crate"\ntype = "capsule"\ncenter = [0.6, 0.0, 0.2]\nradius = 0.1\nlength = -0.2\n',
            "Capsule.length must be >= 0",
        ),
        (
            'name = "crate"\ntype = "shelf"\ncenter = [0.6, 0.0, 0.2]\nwidth = 0.5\ndepth = 0.3\n'
            "height = 0.1\nshelves = 6\n",
            "a shelf of 6 boards",
        ),
        (
            'name = "crate"\ntype = "shelf"\ncenter = [0.6, 0.0, 0.2]\nwidth = 0.5\ndepth = 0.3\n'
            "height = 1.0\nshelves = 1\n",
            "must be >= 2",
        ),
        ('name = "crate"\ncenter = [0.6, 0.0, 0.2]\n', "missing key type"),
        ('name = "crate"\ntype = 3\ncenter = [0.6, 0.0, 0.2]\n', "unknown type 3"),
        ('name = ""\ntype = "sphere"\ncenter = [0.6, 0.0, 0.2]\nradius = 0.1\n', "name must be a non-empty string"),
    ],
)
def test_a_bad_entry_fails_naming_the_file_the_entry_and_what_was_expected(
    tmp_path: Path, entry: str, expected: str
) -> None:
    path = _write(tmp_path, GOOD + "\n[[obstacles]]\n" + entry)
    with pytest.raises(InvalidInputError) as info:
        Cell.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: obstacles[1] ("), message
    assert expected in message, message


def test_a_name_used_twice_fails(tmp_path: Path) -> None:
    path = _write(tmp_path, GOOD + "\n" + GOOD)
    with pytest.raises(InvalidInputError, match=r"obstacles\[1\]: the name 'ok' is already used by obstacles\[0\]"):
        Cell.load(path)
    shelf = '[[obstacles]]\nname = "s"\ntype = "shelf"\ncenter = [0.0, 1.0, 0.5]\nwidth = 0.5\ndepth = 0.3\n'
    shelf += "height = 1.0\nshelves = 2\n"
    clash = '[[obstacles]]\nname = "s/back"\ntype = "sphere"\ncenter = [0.0, 2.0, 0.5]\nradius = 0.1\n'
    with pytest.raises(InvalidInputError, match=r"obstacles\[1\]: the name 's/back' is already used by obstacles\[0\]"):
        Cell.load(_write(tmp_path, shelf + clash, "shelf.toml"))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("[table]\nheight = 0.0\ncolour = 1\n", "[table]: unknown key colour"),
        ('[table]\nheight = "low"\n', "height must be a number"),
        ("table = true\n", "table must be a [table] section"),
        ('robot = "ur5e"\n', "unknown key robot (known: table, obstacles)"),
        ("obstacles = 3\n", "obstacles must be [[obstacles]] tables"),
        ("[table\nheight = 0.0\n", "not a readable TOML file"),
    ],
)
def test_a_bad_file_fails_naming_it(tmp_path: Path, text: str, expected: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(InvalidInputError) as info:
        Cell.load(path)
    assert str(info.value).startswith(f"{path}: ") and expected in str(info.value), str(info.value)


def test_a_missing_cell_file_fails(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="does not exist"):
        Cell.load(tmp_path / "nowhere.toml")


# -- the robot's base ----------------------------------------------------------------------------------------------


def test_a_box_through_the_robots_base_is_refused(tmp_path: Path, robot: RobotModel) -> None:
    path = _write(
        tmp_path,
        GOOD + '[[obstacles]]\nname = "beam"\ntype = "box"\ncenter = [0.0, 0.0, 0.05]\nsize = [1.0, 0.05, 0.05]\n',
    )
    cell = Cell.load(path)  # without a robot, nothing to check against
    with pytest.raises(InvalidInputError) as info:
        Cell.load(path, robot=robot)
    message = str(info.value)
    assert message.startswith(f"{path}: geometry inside the robot's base"), message
    assert "obstacle 'beam' is -" in message and "(link base_link)" in message and "'ok'" not in message
    with pytest.raises(InvalidInputError, match="'beam'"):
        cell.check(robot)


def test_the_base_margin(tmp_path: Path, robot: RobotModel) -> None:
    # A post 8 cm from the base capsule's surface: inside a 10 cm margin, outside the default 5 cm.
    post = '[[obstacles]]\nname = "post"\ntype = "cylinder"\ncenter = [-0.196, 0.0, 0.3]\nradius = 0.04\nlength = 0.6\n'
    cell = Cell.load(_write(tmp_path, post))
    cell.check(robot)
    with pytest.raises(InvalidInputError, match=r"keep 0\.1 m .*'post' is 0\.0[5-9]\d m from the \w+ capsule"):
        cell.check(robot, margin_m=0.1)


def test_a_table_above_the_base_is_refused(tmp_path: Path, robot: RobotModel) -> None:
    path = _write(tmp_path, "[table]\nheight = 0.2\n")
    with pytest.raises(InvalidInputError, match=r"cell\.toml: the table's top \(height 0\.200 m\) is above"):
        Cell.load(path, robot=robot)
    Cell.load(_write(tmp_path, "[table]\nheight = 0.005\n", "low.toml"), robot=robot)  # within the tolerance
    Cell.load(_write(tmp_path, "[table]\nheight = -0.4\n", "pedestal.toml"), robot=robot)  # a base on a pedestal


def test_an_obstacle_touching_the_arm_at_home_is_a_warning(
    tmp_path: Path, robot: RobotModel, caplog: pytest.LogCaptureFixture
) -> None:
    tcp = robot.tcp_position(robot.home)
    text = f'[[obstacles]]\nname = "bump"\ntype = "sphere"\ncenter = {tcp.tolist()}\nradius = 0.02\n'
    with caplog.at_level(logging.WARNING, logger="ippo_ctrl.scene.cell"):
        cell = Cell.load(_write(tmp_path, text), robot=robot)
    assert cell.names == ("bump",)
    warned = [r.getMessage() for r in caplog.records if "'bump'" in r.getMessage()]
    assert len(warned) == 1 and "'bump' touches the arm's gripper capsule" in warned[0], caplog.text


# -- the Cell itself and apply -----------------------------------------------------------------------------------------


def test_cell_checks_what_it_is_given() -> None:
    ball = Sphere([1.0, 0.0, 0.0], 0.1)
    with pytest.raises(InvalidInputError, match="1 obstacles need as many names"):
        Cell(None, (ball,), ())
    with pytest.raises(InvalidInputError, match="is used twice"):
        Cell(None, (ball, ball), ("a", "a"))
    with pytest.raises(InvalidInputError, match="a cell is static"):
        Cell(None, (ball.with_velocity(np.array([0.1, 0.0, 0.0])),), ("a",))
    with pytest.raises(InvalidInputError, match="the table must be horizontal"):
        Cell(HalfSpace(np.array([1.0, 0.0, 0.0]), 0.0), (), ())
    with pytest.raises(InvalidInputError, match="must be an obstacle shape"):
        Cell(None, ("ball",), ("a",))  # type: ignore[arg-type]
    with pytest.raises(UnknownNameError, match="unknown obstacle of the cell 'b'"):
        Cell(None, (ball,), ("a",)).obstacle("b")


def test_apply_sets_a_controllers_table_and_obstacles(every_shape: Path) -> None:
    controller = Controller(None, RobotModel.from_name("ur5e"), ControllerConfig(mode="model"))
    shelf = Cell.load(CELLS / "shelf_cell.toml", robot=controller.robot)
    shelf.apply(controller)
    assert controller.collision.table is shelf.table
    assert controller.collision.obstacles == shelf.obstacles
    assert controller.collision.min_distance(controller.robot.home) > 0.05
    loose = Cell.load(every_shape)
    loose.apply(controller)
    assert controller.collision.table is None
    assert controller.collision.obstacles == loose.obstacles
    assert not any(info.kind == "table" for info in controller.collision.pairs)
