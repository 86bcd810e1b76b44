"""The live view's scene: a viser server and what it draws, in a process of its own (``python -m
ippo_ctrl.view.live_scene``, started by :class:`ippo_ctrl.view.live.LiveView`).

It connects back to the view over a :mod:`multiprocessing.connection` socket, lowers its own priority (``nice``
:data:`NICE` and Linux's idle scheduling class: the control loop's process comes first on a busy CPU), starts
viser, and then draws the latest
:class:`~ippo_ctrl.view.live.ViewFrame` it has received, about ``rate_hz`` times a second. What is dragged in the
browser goes back as ``("target", xyz)`` and ``("obstacle", index, xyz)``.

**The obstacles** are drawn by shape (:func:`add_obstacle_node`): a sphere as an icosphere, a box as a box,
capsules and cylinders as triangle meshes (``trimesh.creation``, which yourdfpy brings), a convex mesh as its
hull's triangles, a half-space as a translucent square of :data:`HALF_SPACE_SIDE_M` on its boundary plane,
centred on the plane's point nearest the base, a point cloud as its voxel centres (points a sphere wide). Each
is placed from its ``center`` and ``rotation``; a frame whose obstacles differ from the last only in their
poses moves the nodes, any other change rebuilds the nodes that changed (:func:`draw_key`).

**The robot** is the URDF's visual geometry, loaded by ``yourdfpy`` as :class:`viser.extras.ViserUrdf` loads it,
with each link placed directly from Pinocchio's forward kinematics of the controller's own model (one pose a
link instead of yourdfpy's scene-graph update). **The clearance segment** comes from the core's own distance
code: :meth:`~ippo_ctrl.robot.collision.CollisionModel.near_pairs` at the measured joints, on a collision model of
the scene's own with the frame's obstacles and the controller's table.

Messages from the view: ``("robot", RobotModel, clearances, table)``, ``("frame", ViewFrame)``,
``("end", text)``, ``("query", id)`` (answered with ``("state", id, {...})``), ``("close",)``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import io
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from multiprocessing.connection import Client, Connection
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin

from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.shapes import Box, Capsule, ConvexMesh, Cylinder, HalfSpace, Obstacle, PointCloud, Sphere

LOG = logging.getLogger("ippo_ctrl.view.live_scene")
#: The scene process's niceness (added to the parent's): the control loop's process comes first.
NICE = 10
#: The clearance segment is green at this margin over its pair's clearance [m] and beyond.
GREEN_MARGIN_M = 0.10
#: Pairs farther apart than this [m] get no clearance segment (the text says so).
WITNESS_RANGE_M = 0.5
#: Colours (RGB, 0-255) and the ghost's opacity.
ROBOT_COLOR = (95, 95, 100)
GHOST_COLOR = (60, 150, 255)
GHOST_OPACITY = 0.4
TARGET_COLOR = (220, 30, 30)
OBSTACLE_COLOR = (255, 140, 0)
OBSTACLE_OPACITY = 0.9
TRAIL_COLOR = (40, 90, 200)
#: Edge of the square that shows a half-space's boundary plane [m], and the square's opacity.
HALF_SPACE_SIDE_M = 2.0
HALF_SPACE_OPACITY = 0.3
#: Sections around the axis of a drawn capsule or cylinder, and rings in each of a capsule's caps.
ROUND_SECTIONS = 32
CAP_RINGS = 8
_Z = np.array([0.0, 0.0, 1.0])


def clearance_color(margin_m: float) -> tuple[int, int, int]:
    """RGB (0-255) of a clearance segment whose pair is ``margin_m`` [m] beyond its clearance: red at 0 or less,
    yellow halfway to :data:`GREEN_MARGIN_M`, green from there on."""
    if math.isnan(margin_m):
        return (230, 0, 0)
    x = min(max(margin_m / GREEN_MARGIN_M, 0.0), 1.0)
    return (round(230 * min(1.0, 2 * (1 - x))), round(200 * min(1.0, 2 * x)), 0)


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    q = pin.Quaternion(rotation)
    return np.array([q.w, q.x, q.y, q.z])


def obstacle_pose(obstacle: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    """Where an obstacle's node goes: its position [m] and its orientation as a quaternion (w, x, y, z); a
    half-space's square lies in its boundary plane, at the plane's point nearest the origin, its z axis along
    the normal."""
    if isinstance(obstacle, HalfSpace):
        q = pin.Quaternion.FromTwoVectors(_Z, obstacle.normal)
        return obstacle.center.copy(), np.array([q.w, q.x, q.y, q.z])
    return obstacle.center.copy(), _wxyz(obstacle.rotation)


def draw_key(obstacle: Obstacle) -> tuple:
    """What an obstacle's drawn node depends on besides its pose: its ``geometry_key``, except for a convex
    mesh or a point cloud (its hull, or its voxels: its ``geometry_key`` names an array, which each frame's
    copy from the view's process holds anew) and a half-space (always the same square, :func:`obstacle_pose`)."""
    if isinstance(obstacle, ConvexMesh):
        return ("mesh", obstacle.vertices.tobytes(), obstacle.faces.tobytes())
    if isinstance(obstacle, PointCloud):
        return ("cloud", obstacle.voxels.tobytes(), obstacle.sphere_radius)
    if isinstance(obstacle, HalfSpace):
        return ("halfspace",)
    return obstacle.geometry_key


def obstacle_mesh(obstacle: Capsule | Cylinder | ConvexMesh | HalfSpace) -> tuple[np.ndarray, np.ndarray]:
    """The triangles that draw a capsule, cylinder, convex mesh or half-space in its own frame: vertices [m]
    (n, 3) and faces (m, 3), outward by the right-hand rule."""
    import trimesh.creation

    if isinstance(obstacle, Capsule):
        mesh = trimesh.creation.capsule(
            height=obstacle.length, radius=obstacle.radius, count=[ROUND_SECTIONS, 2 * CAP_RINGS]
        )
        return np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if isinstance(obstacle, Cylinder):
        mesh = trimesh.creation.cylinder(radius=obstacle.radius, height=obstacle.length, sections=ROUND_SECTIONS)
        return np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if isinstance(obstacle, ConvexMesh):
        return np.asarray(obstacle.vertices), np.asarray(obstacle.faces)
    half = HALF_SPACE_SIDE_M / 2
    corners = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    return corners, np.array([[0, 1, 2], [0, 2, 3]])


def add_obstacle_node(scene: Any, name: str, obstacle: Obstacle, **pose: Any) -> Any:
    """Add the node that draws ``obstacle`` as ``name`` to viser's ``scene`` (see the module docs) and return
    its handle; ``pose`` (``position``, ``wxyz``) places it."""
    if isinstance(obstacle, Sphere):
        return scene.add_icosphere(name, radius=obstacle.radius, color=OBSTACLE_COLOR, opacity=OBSTACLE_OPACITY, **pose)
    if isinstance(obstacle, Box):
        return scene.add_box(
            name, color=OBSTACLE_COLOR, dimensions=tuple(obstacle.size.tolist()), opacity=OBSTACLE_OPACITY, **pose
        )
    if isinstance(obstacle, PointCloud):  # the voxel centres in the cloud's frame, each point a sphere wide
        size, points = 2 * obstacle.sphere_radius, obstacle.voxels.astype(np.float32)
        return scene.add_point_cloud(name, points, OBSTACLE_COLOR, point_size=size, precision="float32", **pose)
    vertices, faces = obstacle_mesh(obstacle)
    if isinstance(obstacle, HalfSpace):
        return scene.add_mesh_simple(
            name, vertices, faces, color=OBSTACLE_COLOR, opacity=HALF_SPACE_OPACITY, side="double", **pose
        )
    return scene.add_mesh_simple(
        name,
        vertices,
        faces,
        color=OBSTACLE_COLOR,
        opacity=OBSTACLE_OPACITY,
        flat_shading=isinstance(obstacle, ConvexMesh),
        **pose,
    )


def control_scale(obstacle: Obstacle) -> float:
    """The size of an obstacle's transform controls [m]: their arrows reach out of the shape (0.08 m at the
    least, 0.6 m at the most)."""
    return min(max(0.08, 1.5 * obstacle.bounding_radius), 0.6)


class ObstacleNode(NamedTuple):
    """The nodes of one drawn obstacle: ``holder`` (transform controls, or the shape's own node without
    controls) takes the position, ``shape`` the orientation; ``key`` is the obstacle's :func:`draw_key`."""

    holder: Any
    shape: Any
    key: tuple


def _quiet(quiet: bool) -> contextlib.AbstractContextManager[Any]:
    """Standard output discarded while ``quiet`` (viser prints its banner and its stop line unasked)."""
    return contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext()


class Body:
    """One robot drawn from its URDF's visual geometry: a frame a link (its world pose from Pinocchio) holding
    that link's meshes, under ``root``."""

    def __init__(self, server: Any, robot: RobotModel, root: str, color: tuple[int, int, int], opacity: float) -> None:
        import yourdfpy

        urdf = yourdfpy.URDF.load(str(robot.urdf_path), build_scene_graph=True, load_meshes=True)
        scene = urdf.scene
        self.model = robot.model
        self.data = robot.model.createData()
        by_link: dict[str, list[tuple[str, Any]]] = collections.defaultdict(list)
        for name, mesh in scene.geometry.items():
            link = scene.graph.transforms.parents[name]
            local = mesh.copy()
            local.apply_transform(urdf.get_transform(name, link))
            by_link[link].append((name, local))
        self.root = server.scene.add_frame(root, show_axes=False)
        self.links: list[tuple[int, Any]] = []
        for link, meshes in by_link.items():
            frame = server.scene.add_frame(f"{root}/{link}", show_axes=False)
            for name, mesh in meshes:
                server.scene.add_mesh_simple(
                    f"{root}/{link}/{name}",
                    mesh.vertices,
                    mesh.faces,
                    color=color,
                    opacity=None if opacity >= 1 else opacity,
                )
            self.links.append((robot.model.getFrameId(link), frame))

    def draw(self, q: np.ndarray) -> None:
        """Place every link at ``q`` [rad]."""
        pin.framesForwardKinematics(self.model, self.data, q)
        for frame_id, handle in self.links:
            placement = self.data.oMf[frame_id]
            handle.position = placement.translation.copy()
            handle.wxyz = _wxyz(placement.rotation)


class LiveScene:
    """The viser server and its scene (see the module docs); ``send`` carries drags back to the view."""

    def __init__(
        self,
        host: str,
        port: int,
        *,
        rate_hz: float = 30.0,
        trail_s: float = 5.0,
        controls: bool = True,
        verbose: bool = False,
        send: Any = None,
    ) -> None:
        import viser

        with _quiet(not verbose):
            self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.verbose = verbose
        self.server.scene.set_up_direction("+z")
        self.server.initial_camera.position = (1.1, -1.05, 0.8)
        self.server.initial_camera.look_at = (0.1, -0.15, 0.35)
        self.rate_hz = rate_hz
        self.controls = controls
        self.send = send if send is not None else (lambda *message: None)
        self.frames = self.errors = 0
        self.robot: RobotModel | None = None
        self.clearances: dict[str, float] = {"obstacle": 0.0, "table": 0.0, "self": 0.0}
        self.trail: collections.deque[np.ndarray] = collections.deque(maxlen=max(2, round(trail_s * rate_hz)))
        self.nodes: dict[str, Any] = {}
        self.obstacle_nodes: list[ObstacleNode] = []
        self.shown: tuple[Obstacle, ...] = ()
        self.dragging: set[str] = set()
        self.last_target: np.ndarray | None = None
        self.witness: tuple[float, str, str, str, float] | None = None
        self.ended = ""
        self.status_text = ""
        self.last_t_s = math.nan
        self.text = self.server.gui.add_markdown("**status** waiting for a run")
        self.server.gui.add_markdown(
            "robot: measured (dark grey), commanded (blue ghost); red: target; orange: obstacles; "
            "segment: smallest clearance (green far, red at the clearance); blue line: TCP trail. "
            "Drag the target or an obstacle by its arrows."
        )

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def close(self) -> None:
        with _quiet(not self.verbose):
            self.server.stop()

    # -- building --------------------------------------------------------------------------------------------

    def bind(self, robot: RobotModel, clearances: Mapping[str, float], table: HalfSpace | None) -> None:
        """Build the scene for ``robot``; ``clearances`` [m] per pair kind colour the clearance segment."""
        self.clearances = {**self.clearances, **{k: float(v) for k, v in clearances.items()}}
        if self.robot is not None and self.robot.urdf_path == robot.urdf_path:
            self.trail.clear()
            return
        for node in self.nodes.values():
            node.remove()
        self.obstacle_nodes = []
        self.shown = ()
        self.trail.clear()
        self.robot = robot
        self.collision = CollisionModel(robot, table=table)
        self.tcp_id = robot.model.getFrameId(robot.tcp_frame)
        self.tcp_data = robot.model.createData()
        scene = self.server.scene
        measured = Body(self.server, robot, "/robot", ROBOT_COLOR, 1.0)
        ghost = Body(self.server, robot, "/ghost", GHOST_COLOR, GHOST_OPACITY)
        self.bodies = (measured, ghost)
        nodes: dict[str, Any] = {"robot": measured.root, "ghost": ghost.root}
        if self.controls:
            control = scene.add_transform_controls("/target", scale=0.12, disable_rotations=True, visible=False)
            control.on_update(self._dragged("target"))
            nodes["target"] = control
            scene.add_icosphere("/target/sphere", radius=0.025, color=TARGET_COLOR)
        else:
            nodes["target"] = scene.add_icosphere("/target", radius=0.025, color=TARGET_COLOR, visible=False)
        nodes["target_axes"] = scene.add_frame(
            "/target/axes", axes_length=0.08, axes_radius=0.004, show_axes=True, visible=False
        )
        nodes["obstacles"] = scene.add_frame("/obstacles", show_axes=False)
        nodes["clearance"] = scene.add_line_segments(
            "/clearance", np.zeros((1, 2, 3)), (0, 200, 0), thickness=0.006, visible=False
        )
        nodes["trail"] = scene.add_line_segments(
            "/trail", np.zeros((1, 2, 3)), TRAIL_COLOR, thickness=0.004, visible=False
        )
        self.nodes = nodes
        self.last_target = None

    def _dragged(self, what: str, index: int = -1) -> Any:
        """A transform controls callback (viser's threads): send the new position back, note the drag's phase."""

        def dragged(event: Any) -> None:
            key = f"{what}{index}"
            phase = getattr(event, "phase", "update")
            if phase == "start":
                self.dragging.add(key)
            elif phase == "end":
                self.dragging.discard(key)
            position = [float(v) for v in event.target.position]
            if what == "target":
                self.send("target", position)
            else:
                self.send("obstacle", index, position)

        return dragged

    # -- drawing ---------------------------------------------------------------------------------------------

    def draw(self, frame: Any) -> None:
        """Draw a :class:`~ippo_ctrl.view.live.ViewFrame` (what changed since the last one)."""
        if self.robot is None:
            return
        try:
            with self.server.atomic():
                measured, ghost = self.bodies
                measured.draw(frame.q)
                ghost.draw(frame.q_command)
                self._draw_target(frame)
                obstacles = self._steady(frame.obstacles)
                self._draw_obstacles(obstacles)
                self._draw_clearance(frame.q, obstacles)
                self._draw_trail(frame.q)
                self._draw_text(frame)
            self.frames += 1
            self.last_t_s = frame.t_s
        except Exception:
            self.errors += 1
            if self.errors == 1:
                LOG.exception("the live view failed to draw a frame (later failures are counted)")

    def _draw_target(self, frame: Any) -> None:
        node, axes = self.nodes["target"], self.nodes["target_axes"]
        target = frame.target
        if target is None:
            node.visible = False
            return
        last = self.last_target
        if (last is None or not np.array_equal(last, target)) and "target-1" not in self.dragging:
            node.position = target
            self.last_target = target
        if not node.visible:
            node.visible = True
        if frame.orientation is not None:
            axes.wxyz = np.asarray(frame.orientation, dtype=float)
            axes.visible = True
        elif axes.visible:
            axes.visible = False

    def _steady(self, obstacles: Sequence[Obstacle]) -> tuple[Obstacle, ...]:
        """``obstacles``, each convex mesh with the same hull as the last frame's there replaced by that one
        moved to its pose: it then keeps its ``geometry_key``, and the scene's collision model only moves it."""
        shown = self.shown
        out = tuple(obstacles)
        if any(isinstance(o, ConvexMesh) for o in out):
            out = tuple(_same_hull(o, shown[i] if i < len(shown) else None) for i, o in enumerate(out))
        self.shown = out
        return out

    def _draw_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        nodes = self.obstacle_nodes
        while len(nodes) > len(obstacles):
            nodes.pop().holder.remove()
        for i, o in enumerate(obstacles):
            key = draw_key(o)
            if i == len(nodes):
                nodes.append(self._add_obstacle(i, o, key))
                continue
            node = nodes[i]
            if node.key != key:
                node.holder.remove()
                nodes[i] = self._add_obstacle(i, o, key)
                continue
            position, wxyz = obstacle_pose(o)
            if f"obstacle{i}" not in self.dragging and not np.array_equal(node.holder.position, position):
                node.holder.position = position
            if not np.array_equal(node.shape.wxyz, wxyz):
                node.shape.wxyz = wxyz

    def _add_obstacle(self, index: int, obstacle: Obstacle, key: tuple) -> ObstacleNode:
        """The nodes of obstacle ``index``: its shape, in transform controls with :attr:`controls`."""
        scene = self.server.scene
        name = f"/obstacles/{index}"
        position, wxyz = obstacle_pose(obstacle)
        if not self.controls:
            shape = add_obstacle_node(scene, name, obstacle, position=position, wxyz=wxyz)
            return ObstacleNode(shape, shape, key)
        holder = scene.add_transform_controls(
            name, scale=control_scale(obstacle), disable_rotations=True, position=position
        )
        holder.on_update(self._dragged("obstacle", index))
        shape = add_obstacle_node(scene, f"{name}/shape", obstacle, wxyz=wxyz)
        return ObstacleNode(holder, shape, key)

    def _draw_clearance(self, q: np.ndarray, obstacles: tuple[Obstacle, ...]) -> None:
        node = self.nodes["clearance"]
        collision = self.collision
        if collision.obstacles is not obstacles:
            collision.set_obstacles(obstacles)
        _, pairs = collision.near_pairs(q, WITNESS_RANGE_M)
        if not pairs:
            self.witness = None
            node.visible = False
            return
        pair = min(pairs, key=lambda p: p.distance)
        margin = pair.distance - self.clearances.get(pair.info.kind, 0.0)
        self.witness = (pair.distance, pair.info.kind, pair.info.link, pair.info.other, margin)
        node.points = np.array([[pair.point_robot, pair.point_other]])
        node.colors = np.array([[clearance_color(margin)] * 2], dtype=np.uint8)
        if not node.visible:
            node.visible = True

    def _draw_trail(self, q: np.ndarray) -> None:
        model = self.bodies[0].model
        pin.framesForwardKinematics(model, self.tcp_data, q)
        tcp = self.tcp_data.oMf[self.tcp_id].translation.copy()
        trail = self.trail
        if not trail or np.linalg.norm(trail[-1] - tcp) > 1e-4:
            trail.append(tcp)
        if len(trail) < 2:
            return
        points = np.array(trail)
        node = self.nodes["trail"]
        node.points = np.stack([points[:-1], points[1:]], axis=1)
        if not node.visible:
            node.visible = True

    def _draw_text(self, frame: Any) -> None:
        witness = self.witness
        if witness is None:
            nearest = f"nearest pair beyond {WITNESS_RANGE_M:g} m"
        else:
            distance, kind, link, other, margin = witness
            nearest = (
                f"nearest pair {link} - {other} ({kind}): {1e3 * distance:.1f} mm, "
                f"{1e3 * margin:+.1f} mm beyond its clearance"
            )
        clearance = frame.min_clearance_m
        lines = [
            f"**status** `{frame.status}`" + (f": {frame.reason}" if frame.reason else ""),
            f"**active constraints** {', '.join(frame.active) if frame.active else 'none'}",
            f"**min clearance** {f'{1e3 * clearance:.1f} mm' if math.isfinite(clearance) else 'unknown'}",
            nearest,
            f"**t** {frame.t_s:.2f} s",
        ]
        if self.ended:
            lines.append(f"**{self.ended}**")
        text = "\n\n".join(lines)
        if text != self.status_text:
            self.text.content = text
            self.status_text = text

    def end(self, text: str) -> None:
        """A run ended: the text says how."""
        self.ended = text
        if self.status_text:
            self.text.content = self.status_text = f"{self.status_text}\n\n**{text}**"

    def state(self) -> dict[str, Any]:
        """What the view's :meth:`~ippo_ctrl.view.live.LiveView.query` returns."""
        names = sorted(self.server.scene._handle_from_node_name)  # viser keeps no public list of its nodes
        return {
            "names": names,
            "status_text": self.status_text,
            "frames": self.frames,
            "errors": self.errors,
            "t_s": self.last_t_s,
            "clients": len(self.server.get_clients()),
            "trail_points": len(self.trail),
            "witness": self.witness,
        }


def _same_hull(obstacle: Obstacle, last: Obstacle | None) -> Obstacle:
    """``last`` moved to ``obstacle``'s pose and velocity when both are convex meshes with the same hull, else
    ``obstacle``."""
    if not (isinstance(obstacle, ConvexMesh) and isinstance(last, ConvexMesh)):
        return obstacle
    if last.vertices is obstacle.vertices:
        return obstacle
    if not (np.array_equal(last.vertices, obstacle.vertices) and np.array_equal(last.faces, obstacle.faces)):
        return obstacle
    return last.moved_to(obstacle.center, obstacle.rotation).with_velocity(obstacle.velocity)


def _idle_class() -> None:
    """Put every thread of this process into Linux's idle scheduling class (``SCHED_IDLE``: it runs only when
    nothing else wants the CPU); threads started later inherit it. Elsewhere: nothing."""
    if not hasattr(os, "sched_setscheduler"):
        return
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        threads = [0]
    for thread in threads:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(thread, os.SCHED_IDLE, os.sched_param(0))


def serve(conn: Connection, args: argparse.Namespace) -> None:
    """Run the scene for the view at the other end of ``conn`` until it says ``close`` or goes away."""
    lock = threading.Lock()

    def send(*message: Any) -> None:
        with lock, contextlib.suppress(OSError, EOFError):  # the view is gone: the loop below ends too
            conn.send(message)

    scene = LiveScene(
        args.host, args.port, rate_hz=args.rate, trail_s=args.trail, controls=not args.no_controls,
        verbose=args.verbose, send=send,
    )  # fmt: skip
    send("ready", scene.port)
    period = 1.0 / args.rate
    try:
        while True:
            started = time.perf_counter()
            frame = None
            if conn.poll(period):
                while conn.poll():
                    message = conn.recv()
                    kind = message[0]
                    if kind == "frame":
                        frame = message[1]
                    elif kind == "robot":
                        scene.bind(*message[1:])
                    elif kind == "end":
                        if frame is not None:
                            scene.draw(frame)
                            frame = None
                        scene.end(message[1])
                    elif kind == "query":
                        if frame is not None:
                            scene.draw(frame)
                            frame = None
                        send("state", message[1], scene.state())
                    elif kind == "close":
                        return
            if frame is not None:
                scene.draw(frame)
                time.sleep(max(0.0, period - (time.perf_counter() - started)))
    except (EOFError, OSError):  # the view's process is gone
        pass
    finally:
        scene.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m ippo_ctrl.view.live_scene --connect HOST:PORT --authkey HEX ...`` (started by LiveView)."""
    parser = argparse.ArgumentParser(description="the live view's scene process (started by LiveView)")
    parser.add_argument("--connect", required=True, help="the view's address, host:port")
    parser.add_argument("--authkey", required=True, help="the connection's key (hex)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--rate", type=float, default=30.0)
    parser.add_argument("--trail", type=float, default=5.0)
    parser.add_argument("--no-controls", action="store_true")
    parser.add_argument("--verbose", action="store_true")
    parser.add_argument("--nice", type=int, default=NICE)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    if args.nice:
        with contextlib.suppress(OSError):
            os.nice(args.nice)
        _idle_class()
    host, port = args.connect.rsplit(":", 1)
    conn = Client((host, int(port)), authkey=bytes.fromhex(args.authkey))
    try:
        serve(conn, args)
    finally:
        conn.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
