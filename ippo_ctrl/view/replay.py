"""Reading a telemetry record (:mod:`ippo_ctrl.view.record`) back: its runs, their per-cycle columns, a summary,
and the demo's figure from it (``ippo-ctrl replay run.mcap [--plot]``).

:func:`read_record` reads every message in file order with ``mcap``'s streaming reader, so a file whose writer
was killed (no index, no summary) reads up to its last whole record (the JSON channels with :mod:`json`, the ROS 2
ones with ``rosbags``' CDR decoder) and groups them by run (a ``ControlLoop`` run or a closed-loop episode);
the messages of one cycle share their MCAP sequence number. A ``null`` clearance reads back as ``inf``. The
``/scene`` channel's obstacles stay JSON in :class:`RecordedRun`; :func:`obstacles_from_dicts` rebuilds the
shapes (:func:`~ippo_ctrl.scene.shapes.shape_from_dict`; an obstacle without ``type``, from a record of
spheres only, reads as a sphere).
:func:`episode_results` rebuilds each episode's :class:`~ippo_ctrl.sim.closed_loop.Trace` and
:class:`~ippo_ctrl.sim.closed_loop.EpisodeResult`; a ``ControlLoop`` run has no simulator, so its TCP comes
from the robot model at the measured joints and its PyBullet clearances stay ``inf`` (not measured).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ippo_ctrl.exceptions import ConfigurationError

if TYPE_CHECKING:
    from ippo_ctrl.scene.sampling import Scene
    from ippo_ctrl.scene.shapes import Obstacle
    from ippo_ctrl.sim.closed_loop import EpisodeResult
    from ippo_ctrl.view.live import LiveView

#: Fields whose ``null`` means "unknown or out of range" and reads back as ``inf``.
INF_WHEN_NULL = ("min_clearance_m", "sim_obstacle_clearance_m", "sim_table_clearance_m")


@dataclass(eq=False)
class RecordedRun:
    """One run of a record.

    Attributes:
        kind: ``"loop"`` (a ``ControlLoop`` run) or ``"episode"`` (a closed-loop episode).
        index: Its number in the record (1 first).
        info: What its start carries (rate, robot, joint names; an episode's scene and settings).
        end: What its end carries (``result``: the ``LoopResult`` or ``EpisodeResult`` as JSON; ``recorder``:
            cycles queued and dropped); ``None`` if the record stops before it (a crash).
        rows: Per topic, its per-cycle messages in cycle order (JSON as dicts; ``JointState`` as
            ``{"position", "velocity", "name"}``).
        scenes: The ``/scene`` messages (the target and obstacles from a cycle on).
    """

    kind: str
    index: int
    info: dict[str, Any]
    end: dict[str, Any] | None = None
    rows: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    scenes: list[dict[str, Any]] = field(default_factory=list)

    @property
    def cycles(self) -> int:
        """Cycles recorded (``/controller`` messages)."""
        return len(self.rows.get("/controller", ()))

    def column(self, topic: str, name: str) -> np.ndarray:
        """Field ``name`` of ``topic`` over the cycles (numbers as floats, ``null`` as ``nan`` or, for
        :data:`INF_WHEN_NULL`, ``inf``; strings and lists of strings as objects)."""
        blank = math.inf if name in INF_WHEN_NULL else math.nan
        values = [blank if row[name] is None else row[name] for row in self.rows.get(topic, ())]
        if values and isinstance(values[0], str):
            return np.array(values, dtype=object)
        try:
            return np.array(values, dtype=float)  # a null inside a list reads as nan
        except (TypeError, ValueError):  # lists of strings (the active constraints)
            column = np.empty(len(values), dtype=object)
            column[:] = values
            return column

    def scene_at(self) -> tuple[np.ndarray, list[list[dict[str, Any]]]]:
        """Per cycle, the target [m] (``nan`` where none) and the obstacles in force (forward-filled)."""
        n = self.cycles
        cycles = self.column("/controller", "cycle").astype(int) if n else np.zeros(0, dtype=int)
        targets, obstacles = np.full((n, 3), math.nan), [[] for _ in range(n)]
        changes = sorted(self.scenes, key=lambda s: s["cycle"])
        k = 0
        current: dict[str, Any] | None = None
        for row, cycle in enumerate(cycles):
            while k < len(changes) and changes[k]["cycle"] <= cycle:
                current, k = changes[k], k + 1
            if current is not None:
                if current["target"] is not None:
                    targets[row] = current["target"]
                obstacles[row] = current["obstacles"]
        return targets, obstacles


def read_record(path: str | os.PathLike[str]) -> list[RecordedRun]:
    """The runs of the MCAP record ``path`` in the order they were written (see the module docs)."""
    from mcap.exceptions import EndOfFile
    from mcap.reader import NonSeekingReader
    from rosbags.typesys import Stores, get_typestore

    from ippo_ctrl.view.record import JOINT_STATE

    types = get_typestore(Stores.ROS2_HUMBLE)
    runs: list[RecordedRun] = []
    pending: dict[int, dict[str, dict[str, Any]]] = {}  # sequence -> topic -> message, in the current run
    with open(path, "rb") as stream:
        messages = NonSeekingReader(stream).iter_messages(log_time_order=False)  # file order, index or not
        while True:
            try:
                _, channel, message = next(messages)
            except (StopIteration, EndOfFile):  # the end, or the end of a file that was never finished
                break
            topic = channel.topic
            if channel.message_encoding == "cdr":
                msg = types.deserialize_cdr(message.data, JOINT_STATE)
                body: dict[str, Any] = {
                    "position": np.asarray(msg.position, dtype=float),
                    "velocity": np.asarray(msg.velocity, dtype=float),
                    "name": list(msg.name),
                }
            else:
                body = json.loads(message.data)
            if topic == "/run":
                if body["event"] == "start":
                    _settle(runs, pending)
                    runs.append(RecordedRun(body["kind"], body["run"], body["info"]))
                elif runs:
                    runs[-1].end = body["info"]
                continue
            if not runs:
                raise ConfigurationError(f"{path}: a {topic} message comes before any run starts")
            if topic == "/scene":
                runs[-1].scenes.append(body)
            else:
                pending.setdefault(message.sequence, {})[topic] = body
    _settle(runs, pending)
    return runs


def _settle(runs: list[RecordedRun], pending: dict[int, dict[str, dict[str, Any]]]) -> None:
    """Move the cycles gathered for the last run into its rows, in sequence order."""
    if not runs:
        return
    rows = runs[-1].rows
    for sequence in sorted(pending):
        for topic, body in pending[sequence].items():
            rows.setdefault(topic, []).append(body)
    pending.clear()


def summary(runs: list[RecordedRun]) -> list[str]:
    """One line per run: kind, cycles, statuses, smallest clearance, step time p50/p99, outcome, drops."""
    lines = []
    for run in runs:
        statuses = Counter(run.column("/controller", "status").tolist())
        clearance = run.column("/controller", "min_clearance_m")
        step_us = 1e6 * run.column("/timing", "step_s")
        finite = clearance[np.isfinite(clearance)]
        clear = f"{1e3 * finite.min():.1f} mm" if finite.size else "unknown"
        steps = f"{np.nanmedian(step_us):.0f}/{np.nanpercentile(step_us, 99):.0f} us" if step_us.size else "-"
        end = run.end or {}
        outcome = end.get("result", {}).get("outcome", "episode end" if end else "no end (the record stops)")
        dropped = end.get("recorder", {}).get("dropped", 0)
        label = f"episode (seed {run.info.get('seed')})" if run.kind == "episode" else "loop run"
        lines.append(
            f"run {run.index}: {label}, {run.cycles} cycles, statuses {dict(statuses)}, min clearance {clear}, "
            f"Controller.step median/p99 {steps}, {outcome}, {dropped} cycles dropped"
        )
    return lines


def episode_results(runs: list[RecordedRun]) -> tuple[list[EpisodeResult], list[Scene], np.ndarray]:
    """Each run's :class:`~ippo_ctrl.sim.closed_loop.EpisodeResult` (with its trace), its scene, and the joint
    speed limits [rad/s]: what :func:`ippo_ctrl.demo.plot` draws."""
    from ippo_ctrl.robot.model import RobotModel
    from ippo_ctrl.scene.sampling import Scene
    from ippo_ctrl.sim.closed_loop import THRESHOLDS_MM, Trace, summarize

    if not runs:
        raise ConfigurationError("the record holds no runs")
    results, scenes, limit = [], [], np.zeros(0)
    robots: dict[str, RobotModel] = {}
    for run in runs:
        n, info = run.cycles, run.info
        if n == 0:
            continue
        name = str(info.get("robot", "ur5e"))
        robot = robots.get(name) or robots.setdefault(name, RobotModel.from_name(name))
        targets, obstacles = run.scene_at()
        q_cmd = np.array([m["position"] for m in run.rows["/joint_command"]])
        if "/sim" in run.rows:
            q, qd = run.column("/sim", "q"), run.column("/sim", "qd")
            tcp, error = run.column("/sim", "tcp_m"), run.column("/sim", "error_m")
            sim_obstacle = run.column("/sim", "sim_obstacle_clearance_m")
            sim_table = run.column("/sim", "sim_table_clearance_m")
            contact = run.column("/sim", "contact").astype(bool)
            gap = run.column("/sim", "tracking_gap_rad")
        else:  # a loop run: the measured state the controller read, the TCP from the model
            q = np.array([m["position"] for m in run.rows["/joint_states"]])
            qd = np.array([m["velocity"] for m in run.rows["/joint_states"]])
            tcp = np.array([robot.tcp_position(row) for row in q])
            error = np.linalg.norm(tcp - targets, axis=1)
            sim_obstacle = sim_table = np.full(n, math.inf)
            contact = np.zeros(n, dtype=bool)
            gap = np.abs(q - q_cmd).max(axis=1)
        if info.get("start_contact"):
            contact[0] = True
        n_obs = max((len(o) for o in obstacles), default=0)
        centers = np.full((n, n_obs, 3), math.nan)
        for k, shapes in enumerate(obstacles):
            for i, shape in enumerate(shapes):
                centers[k, i] = _center(shape)
        dt = float(info.get("dt_s") or 1.0 / float(info["rate_hz"]))
        trace = Trace(
            t_s=dt * np.arange(1, n + 1),
            q=q,
            qd=qd,
            q_cmd=q_cmd,
            tcp_m=tcp,
            error_m=error,
            clearance_m=run.column("/controller", "min_clearance_m"),
            sim_obstacle_clearance_m=sim_obstacle,
            sim_table_clearance_m=sim_table,
            contact=contact,
            tracking_gap_rad=gap,
            latency_s=run.column("/timing", "step_s"),
            status=np.array(run.column("/controller", "status").tolist()),
            obstacle_centers=centers,
        )
        reasons = [r for r in run.column("/controller", "reason").tolist() if r]
        tolerance = float(info.get("tracking_tolerance_rad", math.inf))
        wall_s = float((run.end or {}).get("result", {}).get("wall_s", math.nan) or math.nan)
        result = summarize(
            trace,
            info.get("thresholds_mm", THRESHOLDS_MM),
            tolerance,
            seed=info.get("seed"),
            mode=str(info.get("mode", "")),
            moving=bool(info.get("moving", False)),
            stop_reason=reasons[0] if reasons else "",
            wall_s=wall_s,
        )
        first = run.scenes[0] if run.scenes else {"target": None, "obstacles": []}
        target = info.get("target", first["target"])
        shapes = obstacles_from_dicts(info.get("obstacles", first["obstacles"]))
        scenes.append(Scene(np.asarray(target, dtype=float), shapes))  # type: ignore[arg-type]
        results.append(result)
        limit = np.asarray(info.get("speed_limit_rad_s", robot.limits.velocity), dtype=float)
    if not results:
        raise ConfigurationError("the record's runs hold no cycles")
    return results, scenes, limit


def plot_record(path: str | os.PathLike[str], out: str | os.PathLike[str]) -> Path:
    """The demo's figure (:func:`ippo_ctrl.demo.plot`) of the record ``path``, written to ``out``; returns it."""
    from ippo_ctrl.demo import plot

    results, scenes, limit = episode_results(read_record(path))
    figure = Path(out)
    plot(results, scenes, figure, limit)
    return figure


def obstacles_from_dicts(shapes: Sequence[dict[str, Any]], previous: Sequence[Obstacle] = ()) -> tuple[Obstacle, ...]:
    """The obstacles of a ``/scene`` message (its ``obstacles``, :func:`~ippo_ctrl.scene.shapes.shape_to_dict`'s
    data). A convex mesh whose vertices are the corners of the mesh at the same index of ``previous`` (in any
    order) is that mesh moved (no new hull, and the same ``geometry_key``: a collision model only moves it)."""
    from ippo_ctrl.scene.shapes import ConvexMesh, shape_from_dict

    out: list[Obstacle] = []
    for i, data in enumerate(shapes):
        last = previous[i] if i < len(previous) else None
        if (
            isinstance(last, ConvexMesh)
            and data.get("type") == "mesh"
            and _same_points(last.vertices, np.asarray(data.get("vertices"), dtype=float))
        ):
            rotation = data.get("rotation", np.eye(3))
            velocity = data.get("velocity", np.zeros(3))
            out.append(last.moved_to(data.get("center", np.zeros(3)), rotation).with_velocity(velocity))
        else:
            out.append(shape_from_dict(data))
    return tuple(out)


def _same_points(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether ``a`` and ``b`` hold the same points (rows), in any order."""
    if a.shape != b.shape:
        return False
    return bool(np.array_equal(a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])]))


def _center(shape: dict[str, Any]) -> np.ndarray:
    """An obstacle's ``center`` [m] from its ``/scene`` data (a half-space's: the plane's point nearest the
    origin)."""
    if "center" in shape:
        return np.asarray(shape["center"], dtype=float)
    if "normal" in shape:
        normal = np.asarray(shape["normal"], dtype=float)
        return normal / np.linalg.norm(normal) * float(shape["offset"])
    return np.zeros(3)


__all__ = [
    "INF_WHEN_NULL",
    "RecordedRun",
    "episode_results",
    "obstacles_from_dicts",
    "plot_record",
    "read_record",
    "summary",
]


def replay_into(view: LiveView, runs: Sequence[RecordedRun], speed: float = 1.0) -> int:
    """Play the recorded ``runs`` (:func:`read_record`) into ``view`` (a :class:`~ippo_ctrl.view.live.LiveView`) at
    their recorded rate times ``speed``: the robot (measured and commanded), the target, the obstacles, the
    status. Returns the frames published."""
    from ippo_ctrl.robot.model import RobotModel
    from ippo_ctrl.view import live

    if not speed > 0:
        raise ConfigurationError(f"replay speed must be > 0. Got: {speed!r}")
    published = 0
    robots: dict[str, RobotModel] = {}
    for run in runs:
        n = run.cycles
        if n == 0:
            continue
        name = str(run.info.get("robot", "ur5e"))
        robot = robots.get(name) or robots.setdefault(name, RobotModel.from_name(name))
        view.bind(robot)
        targets, obstacles = run.scene_at()
        controller = run.rows["/controller"]
        measured, commanded = run.rows["/joint_states"], run.rows["/joint_command"]
        rate = float(run.info.get("rate_hz") or 1.0 / float(run.info.get("dt_s") or 0.002))
        every = max(1, round(rate / view.rate_hz))
        started = time.perf_counter()
        shapes: tuple[Obstacle, ...] = ()
        last: Any = None
        for k in [*range(0, n - 1, every), n - 1]:  # the last cycle too: the view ends where the run ended
            row = controller[k]
            t_s = float(row["t_s"])
            wait = started + t_s / speed - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            if obstacles[k] is not last:
                last = obstacles[k]
                shapes = obstacles_from_dicts(last, shapes)
            target = targets[k].copy() if np.all(np.isfinite(targets[k])) else None
            clearance = row["min_clearance_m"]
            view.publish(
                live.ViewFrame(
                    t_s,
                    np.asarray(measured[k]["position"], dtype=float),
                    np.asarray(commanded[k]["position"], dtype=float),
                    str(row["status"]),
                    str(row["reason"]),
                    tuple(row["active"]),
                    math.inf if clearance is None else float(clearance),
                    target,
                    shapes,
                )
            )
            published += 1
        view.end(f"replayed run {run.index} ({run.kind})")
    return published
