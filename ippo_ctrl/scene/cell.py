"""Static workcells: a cell's table and fixed obstacles (walls, shelves, fixtures, meshes of fixed parts), read
from a TOML file once and given to a :class:`~ippo_ctrl.control.Controller` (``docs/cells.md`` documents the
file format).

A :class:`Cell` holds the table (a :class:`~ippo_ctrl.scene.shapes.HalfSpace` whose top is the plane
``z = height``, or none), the obstacles (shapes of :mod:`ippo_ctrl.scene.shapes`, in the robot's base frame,
all at rest) and a name per obstacle. :meth:`Cell.load` reads a file and checks every entry, naming the file,
the entry and what was expected when one is wrong; :meth:`Cell.check` refuses geometry inside the robot's
base; :meth:`Cell.apply` sets a controller's table and obstacles; :meth:`Cell.save` writes a file that
:meth:`Cell.load` reads back to the same cell.

A ``shelf`` entry is a convenience that expands into boxes (its boards, two sides and a back panel), named
``<shelf>/board_1``, ``<shelf>/side_left`` and so on.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.scene.shapes import (
    _IDENTITY,
    Box,
    Capsule,
    ConvexMesh,
    Cylinder,
    HalfSpace,
    Obstacle,
    Sphere,
    _rotation,
    check_obstacles,
    shape_to_dict,
)

if TYPE_CHECKING:
    from ippo_ctrl.control.controller import Controller
    from ippo_ctrl.robot.model import RobotModel

LOG = logging.getLogger("ippo_ctrl.scene.cell")

#: How close [m] an obstacle may come to the robot's base capsules at the home pose (:meth:`Cell.check`).
BASE_MARGIN_M = 0.05
#: How far [m] the table's top may lie above the base frame's origin (where the base stands).
TABLE_TOLERANCE_M = 0.01
#: A shelf's board thickness [m] when its entry gives none.
BOARD_THICKNESS_M = 0.02

#: The keys that orient a shape; an entry gives at most one.
ORIENTATION_KEYS = ("rpy", "rotation", "quaternion")
#: Per entry type: (required keys, optional keys), besides ``name`` and ``type``.
ENTRY_KEYS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "sphere": (("center", "radius"), ()),
    "box": (("center", "size"), ORIENTATION_KEYS),
    "capsule": (("center", "radius", "length"), ORIENTATION_KEYS),
    "cylinder": (("center", "radius", "length"), ORIENTATION_KEYS),
    "mesh": ((), ("file", "scale", "vertices", "center", *ORIENTATION_KEYS)),
    "halfspace": (("normal",), ("offset",)),
    "shelf": (("center", "width", "depth", "height", "shelves"), ("board_thickness", "back", *ORIENTATION_KEYS)),
}
#: The keys of a cell file's top level and of its ``[table]`` section.
TOP_KEYS = ("table", "obstacles")
TABLE_KEYS = ("height",)


@dataclass(frozen=True, eq=False)
class Cell:
    """A static workcell: the table and the fixed obstacles around a robot, in its base frame.

    Attributes:
        table: The table, a half-space whose top is the plane ``z = height`` [m]
            (:meth:`HalfSpace.table_top <ippo_ctrl.scene.shapes.HalfSpace.table_top>`), or ``None`` for none.
        obstacles: The obstacles (any shape of :mod:`ippo_ctrl.scene.shapes`), each at rest.
        names: One distinct name per obstacle (a shelf's boxes: ``<shelf>/board_1``, ...).
        source: Where the cell came from (its file), for messages; ``""`` when unknown.
    """

    table: HalfSpace | None
    obstacles: tuple[Obstacle, ...]
    names: tuple[str, ...]
    source: str = ""

    def __post_init__(self) -> None:
        where = self.source or "cell"
        if self.table is not None:
            if not isinstance(self.table, HalfSpace):
                raise InvalidInputError(f"{where}: table must be a HalfSpace or None. Got: {type(self.table).__name__}")
            if not np.allclose(self.table.normal, (0.0, 0.0, 1.0)):
                raise InvalidInputError(
                    f"{where}: the table must be horizontal (normal +z, HalfSpace.table_top(height)); a tilted "
                    f"plane or a wall goes among the obstacles as a halfspace. Got normal: {self.table.normal.tolist()}"
                )
        obstacles = check_obstacles(self.obstacles, f"{where}: obstacles")
        names = tuple(self.names)
        if len(names) != len(obstacles):
            raise InvalidInputError(f"{where}: {len(obstacles)} obstacles need as many names. Got {len(names)}")
        seen: set[str] = set()
        for i, (name, obstacle) in enumerate(zip(names, obstacles, strict=True)):
            if not isinstance(name, str) or not name:
                raise InvalidInputError(f"{where}: obstacles[{i}] needs a non-empty name. Got: {name!r}")
            if name in seen:
                raise InvalidInputError(f"{where}: obstacles[{i}]: the name {name!r} is used twice")
            seen.add(name)
            if np.any(obstacle.velocity):
                raise InvalidInputError(
                    f"{where}: obstacles[{i}] ({name!r}): a cell is static, its obstacles do not move. "
                    f"Got velocity: {obstacle.velocity.tolist()}"
                )
        object.__setattr__(self, "obstacles", obstacles)
        object.__setattr__(self, "names", names)

    # -- reading --------------------------------------------------------------------------------------------------

    @classmethod
    def load(cls, path: str | Path, robot: RobotModel | None = None, margin_m: float = BASE_MARGIN_M) -> Cell:
        """Read a cell file (TOML, ``docs/cells.md``); a mesh entry's ``file`` is relative to the cell file.

        Args:
            path: The cell file.
            robot: When given, :meth:`check` the cell against this robot before returning it.
            margin_m: The clearance [m] :meth:`check` keeps around the robot's base.

        Raises:
            InvalidInputError: The file is missing or not TOML, or an entry is wrong (the message names the file,
                the entry by index and name, and what was expected); with ``robot``, geometry inside its base.
        """
        file = Path(path)
        if not file.is_file():
            raise InvalidInputError(f"cell file {str(file)!r} does not exist")
        tomllib = _toml_reader()
        try:
            data = tomllib.loads(file.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise InvalidInputError(f"{file}: not a readable TOML file: {exc}") from exc
        cell = cls.from_dict(data, file.parent, source=str(file))
        if robot is not None:
            cell.check(robot, margin_m)
        return cell

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], base_dir: str | Path = ".", source: str = "cell") -> Cell:
        """The cell a parsed cell file describes (:meth:`load` without the file; :meth:`to_dict` writes one).

        Args:
            data: The file's contents: ``table`` (a ``{"height": h}`` table, or ``False`` for none; default: a
                table at height 0) and ``obstacles`` (a list of entries, each with ``type`` and its keys).
            base_dir: The folder relative mesh files are found in.
            source: What to call the cell in messages (the file's path).

        Raises:
            InvalidInputError: An unknown or missing key, an unknown type, bad dimensions, two orientations, a
                missing mesh file or a name used twice.
        """
        if not isinstance(data, Mapping):
            raise InvalidInputError(f"{source}: a cell file holds a table and obstacles (docs/cells.md). Got: {data!r}")
        unknown = sorted(set(data) - set(TOP_KEYS))
        if unknown:
            raise InvalidInputError(f"{source}: unknown key {', '.join(unknown)} (known: {', '.join(TOP_KEYS)})")
        table = _table(data.get("table", {}), source)
        entries = data.get("obstacles", [])
        if not isinstance(entries, list) or not all(isinstance(e, Mapping) for e in entries):
            raise InvalidInputError(f"{source}: obstacles must be [[obstacles]] tables, each with a type")
        obstacles: list[Obstacle] = []
        names: list[str] = []
        owner: dict[str, int] = {}
        for index, entry in enumerate(entries):
            for name, shape in _entry(entry, index, Path(base_dir), source):
                if name in owner:
                    first = owner[name]
                    raise InvalidInputError(
                        f"{source}: obstacles[{index}]: the name {name!r} is already used by obstacles[{first}]; "
                        "every obstacle needs its own name"
                    )
                owner[name] = index
                obstacles.append(shape)
                names.append(name)
        return cls(table, tuple(obstacles), tuple(names), source)

    # -- checking and using ---------------------------------------------------------------------------------------

    def check(self, robot: RobotModel, margin_m: float = BASE_MARGIN_M) -> Cell:
        """Refuse geometry inside the robot's base: a table whose top lies above the base (more than
        :data:`TABLE_TOLERANCE_M`), or an obstacle within ``margin_m`` [m] of the capsules of the links that
        stand still (the first capsule's link and ``robot.collision_layout.table_exempt``, on a UR the base
        and shoulder) at the home pose. An obstacle that touches the rest of the arm at the home pose is only
        logged as a warning (the arm may start elsewhere).

        Returns:
            The cell itself.

        Raises:
            InvalidInputError: Naming each obstacle too close to the base, with its distance.
        """
        from ippo_ctrl.robot.collision import CollisionModel

        where = self.source or "cell"
        margin_m = float(_validate.vector([margin_m], 1, "margin_m")[0])
        if self.table is not None and self.table.offset > TABLE_TOLERANCE_M:
            raise InvalidInputError(
                f"{where}: the table's top (height {self.table.offset:.3f} m) is above the robot's base, which "
                f"stands at z = 0 (at most {TABLE_TOLERANCE_M} m above it is allowed): is the height in metres "
                "and in the robot's base frame?"
            )
        if not self.obstacles:
            return self
        fixed = {robot.capsules[0].link, *robot.collision_layout.table_exempt}
        rows = CollisionModel(robot, self.obstacles, table=None, self_collision=False).all_distances(robot.home)
        base: dict[int, tuple[float, str, str]] = {}  # per obstacle, its nearest base capsule inside the margin
        arm: dict[int, tuple[float, str, str]] = {}  # per obstacle, its nearest moving capsule that it touches
        for distance, info in zip(rows.distance.tolist(), rows.pairs, strict=True):
            if info.kind != "obstacle":
                continue
            near, limit = (base, margin_m) if info.link in fixed else (arm, 0.0)
            if distance <= limit and distance < near.get(info.obstacle, (math.inf,))[0]:
                near[info.obstacle] = (distance, info.capsule, info.link)
        for k, (distance, capsule, link) in sorted(arm.items()):
            LOG.warning(
                "%s: obstacle %r touches the arm's %s capsule (link %s) at the home pose (%.3f m)",
                where,
                self.names[k],
                capsule,
                link,
                distance,
            )
        if base:
            found = "; ".join(
                f"obstacle {self.names[k]!r} is {d:.3f} m from the {capsule} capsule (link {link})"
                for k, (d, capsule, link) in sorted(base.items())
            )
            raise InvalidInputError(
                f"{where}: geometry inside the robot's base at the home pose (each obstacle must keep {margin_m} m "
                f"from the links that stand still): {found}"
            )
        return self

    def apply(self, controller: Controller) -> None:
        """Give ``controller`` this cell: its collision model's table, then its obstacles."""
        controller.collision.set_table(self.table)
        controller.set_obstacles(self.obstacles)

    def obstacle(self, name: str) -> Obstacle:
        """The obstacle called ``name``."""
        _validate.known_name(name, self.names, f"obstacle of {self.source or 'the cell'}")
        return self.obstacles[self.names.index(name)]

    # -- writing --------------------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The cell as a cell file's data (:meth:`from_dict` reads it back): ``table`` (``{"height": h}`` or
        ``False``) and one entry per obstacle, a shelf as its boxes and a mesh as its hull's ``vertices``."""
        entries = []
        for name, obstacle in zip(self.names, self.obstacles, strict=True):
            shape = shape_to_dict(obstacle)
            del shape["velocity"]  # a cell's obstacles are at rest
            if "vertices" in shape:  # the hull's corners in a fixed order, so that a saved file reads back the same
                shape["vertices"] = sorted(shape["vertices"])
            entries.append({"name": name, **shape})
        table: dict[str, float] | bool = False if self.table is None else {"height": self.table.offset}
        return {"table": table, "obstacles": entries}

    def save(self, path: str | Path) -> None:
        """Write the cell as a TOML cell file (:meth:`to_dict`'s data), which :meth:`load` reads back."""
        Path(path).write_text(to_toml(self.to_dict()), encoding="utf-8")

    def __repr__(self) -> str:
        table = "none" if self.table is None else f"{self.table.offset:.3f} m"
        return f"Cell(table={table}, obstacles={len(self.obstacles)}, source={self.source!r})"


def _toml_reader() -> Any:
    """The TOML parser: the standard library's ``tomllib`` (Python 3.11+), else ``tomli``."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        try:
            import tomli as tomllib
        except ModuleNotFoundError as exc:
            raise InvalidInputError("reading a cell file on Python 3.10 needs tomli: pip install tomli") from exc
    return tomllib


def _table(value: object, source: str) -> HalfSpace | None:
    if value is False:
        return None
    if not isinstance(value, Mapping):
        raise InvalidInputError(f"{source}: table must be a [table] section (height [m]) or false for none")
    unknown = sorted(set(value) - set(TABLE_KEYS))
    if unknown:
        raise InvalidInputError(f"{source}: [table]: unknown key {', '.join(unknown)} (known: height)")
    height = value.get("height", 0.0)
    if not _is_numbers(height):
        raise InvalidInputError(f"{source}: [table]: height must be a number [m]. Got: {height!r}")
    try:
        return HalfSpace.table_top(height)
    except InvalidInputError as exc:
        raise InvalidInputError(f"{source}: [table]: {exc}") from exc


def _is_numbers(value: object) -> bool:
    """Whether ``value`` is a number or (nested) lists of numbers; TOML's booleans are not numbers."""
    if isinstance(value, list):
        return all(_is_numbers(v) for v in value)
    return isinstance(value, int | float) and not isinstance(value, bool)


def _entry(entry: Mapping[str, Any], index: int, base_dir: Path, source: str) -> list[tuple[str, Obstacle]]:
    """The (name, shape) pairs of one ``[[obstacles]]`` entry (several for a shelf)."""
    kind = entry.get("type")
    raw_name = entry.get("name", f"{kind}_{index}" if isinstance(kind, str) else f"obstacle_{index}")
    where = f"{source}: obstacles[{index}] ({raw_name!r}{f', {kind}' if isinstance(kind, str) else ''})"
    if kind is None:
        raise InvalidInputError(f"{where}: missing key type (one of: {', '.join(ENTRY_KEYS)})")
    if not isinstance(kind, str) or kind not in ENTRY_KEYS:
        raise InvalidInputError(f"{where}: unknown type {kind!r} (known: {', '.join(ENTRY_KEYS)})")
    if not isinstance(raw_name, str) or not raw_name:
        raise InvalidInputError(f"{where}: name must be a non-empty string. Got: {raw_name!r}")
    name: str = raw_name
    required, optional = ENTRY_KEYS[kind]
    missing = [k for k in required if k not in entry]
    if missing:
        raise InvalidInputError(
            f"{where}: missing key {', '.join(missing)} (a {kind} needs {', '.join(required) or 'no key'}"
            f"{'; optional: ' + ', '.join(optional) if optional else ''})"
        )
    unknown = sorted(set(entry) - {"name", "type", *required, *optional})
    if unknown:
        raise InvalidInputError(
            f"{where}: unknown key {', '.join(unknown)} (a {kind} takes {', '.join(('name', 'type', *required))}"
            f"{', ' + ', '.join(optional) if optional else ''})"
        )
    for key, value in entry.items():
        if key not in ("name", "type", "file", "back") and not _is_numbers(value):
            raise InvalidInputError(f"{where}: {key} must be numbers [m, rad]. Got: {value!r}")
    try:
        rotation = _orientation(entry)
        if kind == "shelf":
            return _shelf(name, entry, rotation)
        return [(name, _shape(kind, entry, rotation, base_dir))]
    except InvalidInputError as exc:
        raise InvalidInputError(f"{where}: {exc}") from exc


def _orientation(entry: Mapping[str, Any]) -> np.ndarray:
    """The rotation matrix of an entry's ``rpy``, ``rotation`` or ``quaternion`` (the identity for none)."""
    given = [k for k in ORIENTATION_KEYS if k in entry]
    if len(given) > 1:
        raise InvalidInputError(f"give one orientation, not {' and '.join(given)} (one of: rpy, rotation, quaternion)")
    if not given:
        return _IDENTITY
    key = given[0]
    if key == "rpy":
        roll, pitch, yaw = _validate.vector(entry[key], 3, "rpy [roll, pitch, yaw] (rad)").tolist()
        return _rotation(pin.rpy.rpyToMatrix(roll, pitch, yaw), "rpy")
    if key == "quaternion":
        x, y, z, w = _validate.vector(entry[key], 4, "quaternion [x, y, z, w]").tolist()
        norm = math.sqrt(x * x + y * y + z * z + w * w)
        if abs(norm - 1.0) > 1e-3:
            raise InvalidInputError(f"quaternion [x, y, z, w] must have unit length (within 1e-3). Got norm {norm:.6f}")
        return _rotation(pin.Quaternion(w, x, y, z).normalized().matrix(), "quaternion")
    return _rotation(entry[key], "rotation (3x3, rows)")


def _shape(kind: str, entry: Mapping[str, Any], rotation: np.ndarray, base_dir: Path) -> Obstacle:
    """The shape of a (non-shelf) entry whose keys are known to be right; the shape checks its dimensions."""
    if kind == "sphere":
        return Sphere(entry["center"], entry["radius"])
    if kind == "box":
        return Box(entry["center"], entry["size"], rotation)
    if kind == "capsule":
        return Capsule(entry["center"], entry["radius"], entry["length"], rotation)
    if kind == "cylinder":
        return Cylinder(entry["center"], entry["radius"], entry["length"], rotation)
    if kind == "halfspace":
        return HalfSpace(entry["normal"], entry.get("offset", 0.0))
    center = entry.get("center", [0.0, 0.0, 0.0])
    if ("file" in entry) == ("vertices" in entry):
        raise InvalidInputError("a mesh needs one of file (a mesh file) or vertices (its points [m]), not both")
    if "vertices" in entry:
        if "scale" in entry:
            raise InvalidInputError("scale applies to a mesh file; give vertices in metres")
        return ConvexMesh(entry["vertices"], center, rotation)
    given = entry["file"]
    if not isinstance(given, str) or not given:
        raise InvalidInputError(f"file must be a path (relative to the cell file). Got: {given!r}")
    file = base_dir / given
    if not file.is_file():
        raise InvalidInputError(f"mesh file {given!r} does not exist (looked for {str(file)!r})")
    return ConvexMesh.from_file(file, entry.get("scale", 1.0), center, rotation)


def _shelf(name: str, entry: Mapping[str, Any], rotation: np.ndarray) -> list[tuple[str, Obstacle]]:
    """A shelf's boxes: ``shelves`` boards evenly spaced from the bottom to the top, a side at each end of its
    width and (unless ``back = false``) a back panel on its -y side, all within the
    ``width x depth x height`` box centred on ``center``; its open front faces the shelf's +y axis."""
    center = _validate.vector(entry["center"], 3, "center")
    width = _validate.positive(entry["width"], "width")
    depth = _validate.positive(entry["depth"], "depth")
    height = _validate.positive(entry["height"], "height")
    t = _validate.positive(entry.get("board_thickness", BOARD_THICKNESS_M), "board_thickness")
    count = entry["shelves"]
    if not isinstance(count, int) or count < 2:
        raise InvalidInputError(f"shelves (the number of boards, bottom and top included) must be >= 2. Got: {count}")
    back = entry.get("back", True)
    if not isinstance(back, bool):
        raise InvalidInputError(f"back must be true or false. Got: {back!r}")
    if width <= 2 * t or height <= count * t or (back and depth <= t):
        raise InvalidInputError(
            f"a shelf of {count} boards {t} m thick needs width > {2 * t:.3f}, height > {count * t:.3f}"
            f"{f' and depth > {t}' if back else ''} m. Got width {width}, depth {depth}, height {height}"
        )
    board_depth = depth - t if back else depth
    board_y = t / 2 if back else 0.0
    spacing = (height - t) / (count - 1)
    parts: list[tuple[str, np.ndarray, tuple[float, float, float]]] = [
        (f"board_{k + 1}", np.array([0.0, board_y, -height / 2 + t / 2 + k * spacing]), (width - 2 * t, board_depth, t))
        for k in range(count)
    ]
    parts.append(("side_left", np.array([-(width - t) / 2, 0.0, 0.0]), (t, depth, height)))
    parts.append(("side_right", np.array([(width - t) / 2, 0.0, 0.0]), (t, depth, height)))
    if back:
        parts.append(("back", np.array([0.0, -(depth - t) / 2, 0.0]), (width - 2 * t, t, height)))
    return [(f"{name}/{part}", Box(center + rotation @ offset, size, rotation)) for part, offset, size in parts]


def to_toml(data: Mapping[str, Any]) -> str:
    """A cell file's data (:meth:`Cell.to_dict`) as TOML text: ``table``, then one ``[[obstacles]]`` table per
    entry; floats are written so that they read back exactly."""
    lines = ["# A workcell for ippo-ctrl (docs/cells.md): lengths in metres, in the robot's base frame."]
    table = data.get("table", False)
    if table is False:
        lines.append("table = false")
    else:
        lines += ["", "[table]", *(f"{key} = {_toml_value(value)}" for key, value in table.items())]
    for entry in data.get("obstacles", []):
        lines += ["", "[[obstacles]]", *(f"{key} = {_toml_value(value)}" for key, value in entry.items())]
    return "\n".join(lines) + "\n"


def _toml_value(value: object) -> str:
    """One TOML value: a boolean, number, string, or (nested) list; long lists of lists one row a line."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # the shortest text that reads back exactly; also TOML's inf and nan
    if isinstance(value, str):
        return '"' + "".join(_toml_char(c) for c in value) + '"'
    if isinstance(value, Sequence | np.ndarray):
        items = [_toml_value(v.item() if isinstance(v, np.generic) else v) for v in value]
        if len(items) > 3 and all(isinstance(v, Sequence | np.ndarray) for v in value):
            return "[\n" + "".join(f"  {item},\n" for item in items) + "]"
        return "[" + ", ".join(items) + "]"
    raise InvalidInputError(f"cannot write {value!r} as a cell file value")


def _toml_char(char: str) -> str:
    """One character of a TOML basic string: quotes, backslashes and control characters escaped."""
    if char in '"\\':
        return "\\" + char
    if ord(char) < 0x20 or ord(char) == 0x7F:
        return f"\\u{ord(char):04X}"
    return char
