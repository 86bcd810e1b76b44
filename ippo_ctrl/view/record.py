"""Per-cycle telemetry in an MCAP file, serialised and written by a thread of its own.

A :class:`Recorder` is a :class:`~ippo_ctrl.hardware.events.LoopObserver`: ``ControlLoop(..., record="run.mcap")``
makes one. The closed loop in simulation (:class:`~ippo_ctrl.sim.closed_loop.ClosedLoop`, ``ippo-ctrl demo
--record``) writes its episodes into one through :meth:`Recorder.begin`, :meth:`Recorder.cycle` and
:meth:`Recorder.end`. The channels and their schemas are in :data:`SCHEMAS` and ``docs/telemetry.md``:
``/joint_states`` and ``/joint_command`` as ROS 2 ``sensor_msgs/msg/JointState`` (CDR, so Foxglove and ROS 2
tools decode them), the rest as JSON with JSON schemas. Non-finite numbers are written as ``null`` (JSON has
no ``inf``): a clearance of ``null`` is "unknown or out of range", as ``inf`` is in the diagnostics.

**What the loop's thread pays**: copying the cycle's arrays and appending a tuple to a bounded queue (a few
microseconds). Serialising (CDR through ``rosbags``, JSON) and writing (``mcap``, zstd chunks of 64 KiB) run
on the recorder's thread (~0.1 ms of Python a cycle), which in a loop's run writes only in the first
:data:`WINDOW_FRACTION` of a period after each cycle hands over, while the loop sleeps, and hands the GIL back
after each record. A full queue (``queue_size`` cycles, 10 s at
500 Hz by default) drops the cycle and counts it (:attr:`Recorder.dropped`) with ``drop_when_full``, the
loop's setting; without it (a simulation, which has no deadlines) the producer waits for room.

**What survives**: :meth:`Recorder.close` (the end of a loop's run, however it ended, or the context manager)
drains the queue and finishes the file with its index; the chunks are flushed every ``flush_every_s`` on the
way, so a process killed outright loses the last second and the queue, and the file still reads
(``mcap``'s reader falls back to the data section without an index); an interpreter that exits without
``close`` closes it on the way out.
"""

from __future__ import annotations

import atexit
import collections
import json
import logging
import math
import os
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ippo_ctrl.control import Controller, JointCommand, RobotState
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.hardware.events import LoopCycle, RunResult
from ippo_ctrl.scene.shapes import Obstacle, shape_to_dict

LOG = logging.getLogger("ippo_ctrl.view.record")
#: The ROS 2 message of the measured state and of the command.
JOINT_STATE = "sensor_msgs/msg/JointState"
_NUMBER = {"type": ["number", "null"]}
_VECTOR = {"type": "array", "items": _NUMBER}
_POINT = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_POINTS = {"type": "array", "items": _POINT}
_LENGTH = {"type": "number", "minimum": 0}
_POSITIVE = {"type": "number", "exclusiveMinimum": 0}
_POSE = {
    "center": {**_POINT, "description": "the origin of the shape's frame in the base frame [m]"},
    "rotation": {
        "type": "array",
        "items": _POINT,
        "minItems": 3,
        "maxItems": 3,
        "description": "the shape's axes in the base frame (3x3, by rows); left out: the identity",
    },
    "velocity": {**_POINT, "description": "linear velocity [m/s]"},
}


def _shape_schema(
    kind: str, description: str, dims: Mapping[str, Any], required: Sequence[str], pose: Sequence[str]
) -> dict[str, Any]:
    """The JSON schema of one obstacle shape as :func:`~ippo_ctrl.scene.shapes.shape_to_dict` writes it:
    ``type`` (``kind``; optional for a sphere), the dimensions ``dims`` and the ``pose`` fields of
    :data:`_POSE`, of which ``required`` must be there."""
    return {
        "type": "object",
        "description": description,
        "properties": {"type": {"const": kind}, **dims, **{k: _POSE[k] for k in pose}},
        "required": [*([] if kind == "sphere" else ["type"]), *required],
        "additionalProperties": False,
    }


_POSED = ("center", "rotation", "velocity")
#: One obstacle on ``/scene``: :func:`~ippo_ctrl.scene.shapes.shape_to_dict`'s data, one variant per ``type``.
OBSTACLE_SCHEMA: dict[str, Any] = {
    "description": "an obstacle shape in the base frame; without type, a sphere",
    "oneOf": [
        _shape_schema("sphere", "a sphere", {"radius": _POSITIVE}, ("center", "radius"), ("center", "velocity")),
        _shape_schema(
            "box",
            "a box of full extents size along its own axes",
            {"size": {**_POINT, "items": _POSITIVE}},
            ("center", "size"),
            _POSED,
        ),
        _shape_schema(
            "capsule",
            "the points within radius of a segment of length along its own z axis",
            {"radius": _POSITIVE, "length": _LENGTH},
            ("center", "radius", "length"),
            _POSED,
        ),
        _shape_schema(
            "cylinder",
            "a solid cylinder of radius and full length along its own z axis",
            {"radius": _POSITIVE, "length": _POSITIVE},
            ("center", "radius", "length"),
            _POSED,
        ),
        _shape_schema(
            "mesh",
            "the convex hull of vertices given in its own frame [m]",
            {"vertices": {"type": "array", "items": _POINT, "minItems": 4}},
            ("vertices",),
            _POSED,
        ),
        _shape_schema(
            "halfspace",
            "the solid normal . x <= offset [m] (a table, a wall)",
            {"normal": _POINT, "offset": {"type": "number"}},
            ("normal", "offset"),
            ("velocity",),
        ),
        _shape_schema(
            "cloud",
            "voxel spheres (centres in its own frame [m], radius = resolution_m * sqrt(3) / 2 + inflation_m)",
            {"voxels": _POINTS, "radius": _POSITIVE, "resolution_m": _POSITIVE, "inflation_m": _LENGTH},
            ("voxels", "resolution_m"),
            _POSED,
        ),
    ],
}
#: Topic -> (schema name, JSON schema) of the JSON channels.
SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/controller": (
        "ippo_ctrl.ControllerCycle",
        {
            "type": "object",
            "properties": {
                "run": {"type": "integer"},
                "cycle": {"type": "integer"},
                "t_s": {"type": "number", "description": "the cycle's deadline from the run's start [s]"},
                "state_t_s": {**_NUMBER, "description": "the measured state's own time stamp [s]"},
                "fresh": {"type": "boolean"},
                "status": {"type": "string", "enum": ["ok", "limited", "stopping", "stopped", "paused", "fault"]},
                "reason": {"type": "string"},
                "active": {"type": "array", "items": {"type": "string"}},
                "min_clearance_m": {**_NUMBER, "description": "smallest signed distance over all pairs [m]"},
                "clearance_pair": {"type": "string", "description": "its pair, '<capsule>-<other>' ('' unknown)"},
                "solve_time_s": _NUMBER,
                "policy_queried": {"type": "boolean"},
                "qdd": {**_VECTOR, "description": "commanded joint accelerations [rad/s^2]"},
            },
        },
    ),
    "/timing": (
        "ippo_ctrl.CycleTiming",
        {
            "type": "object",
            "properties": {
                "run": {"type": "integer"},
                "cycle": {"type": "integer"},
                "jitter_s": {**_NUMBER, "description": "start against the schedule [s] (null: no schedule)"},
                "cycle_time_s": {**_NUMBER, "description": "start until the command was sent [s]"},
                "step_s": {**_NUMBER, "description": "Controller.step [s]"},
                "missed": {"type": "boolean"},
            },
        },
    ),
    "/scene": (
        "ippo_ctrl.Scene",
        {
            "type": "object",
            "description": "the target and the obstacles, written when they change",
            "properties": {
                "run": {"type": "integer"},
                "cycle": {"type": "integer"},
                "target": {"type": ["array", "null"], "items": {"type": "number"}},
                "obstacles": {"type": "array", "items": OBSTACLE_SCHEMA},
            },
        },
    ),
    "/sim": (
        "ippo_ctrl.SimCycle",
        {
            "type": "object",
            "description": "a simulated closed loop's measurements after the cycle's physics step",
            "properties": {
                "run": {"type": "integer"},
                "cycle": {"type": "integer"},
                "q": _VECTOR,
                "qd": _VECTOR,
                "tcp_m": _VECTOR,
                "error_m": _NUMBER,
                "sim_obstacle_clearance_m": _NUMBER,
                "sim_table_clearance_m": _NUMBER,
                "contact": {"type": "boolean"},
                "tracking_gap_rad": _NUMBER,
            },
        },
    ),
    "/run": (
        "ippo_ctrl.RunEvent",
        {
            "type": "object",
            "description": "a run (a ControlLoop run or a closed-loop episode) starts or ends",
            "properties": {
                "event": {"type": "string", "enum": ["start", "end"]},
                "kind": {"type": "string", "enum": ["loop", "episode"]},
                "run": {"type": "integer"},
                "info": {"type": "object"},
            },
        },
    ),
}
#: The per-cycle channels, in the order a cycle writes them (``/scene`` only on a change, ``/sim`` if given).
CYCLE_TOPICS = ("/joint_states", "/joint_command", "/controller", "/timing", "/scene", "/sim")
#: In a loop's run the writer's thread writes only in this share of a period after each cycle hands over
#: (while the loop sleeps toward its next deadline), so that it holds no GIL when the loop wakes.
WINDOW_FRACTION = 0.4


def finite(value: float) -> float | None:
    """``value`` as a float, ``None`` when it is not finite (JSON has no ``inf`` or ``nan``)."""
    value = float(value)
    return value if math.isfinite(value) else None


def finite_list(values: Any) -> list[float | None]:
    """The elements of ``values`` through :func:`finite`."""
    return [v if math.isfinite(v) else None for v in np.asarray(values, dtype=float).ravel().tolist()]


def obstacle_dict(obstacle: Obstacle) -> dict[str, Any]:
    """An obstacle as the ``/scene`` channel writes it: :func:`~ippo_ctrl.scene.shapes.shape_to_dict`'s data
    (``type``, dimensions, pose, velocity; :data:`OBSTACLE_SCHEMA`)."""
    return shape_to_dict(obstacle)


def _floats(values: Any) -> np.ndarray:
    """A float copy of ``values``; empty if they are not numbers (a malformed state is recorded, not fatal)."""
    try:
        return np.array(values, dtype=float).ravel()
    except (TypeError, ValueError):
        return np.zeros(0)


def _time(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


class Recorder:
    """Records runs into the MCAP file ``path`` (see the module docs); a context manager.

    Args:
        path: The file; created (or emptied) now, with its folder, so a bad path fails here.
        queue_size: Cycles the queue holds [cycles].
        drop_when_full: Drop (and count) a cycle that finds the queue full instead of waiting for room.
        close_on_end: Close the file when a loop's run ends (:meth:`on_end`); the next run's :meth:`on_start`
            writes it anew. ``ControlLoop(..., record=path)`` sets it.
        flush_every_s: Finish the chunk in progress and flush the file this often [s].
        joint_names: The joints' names in ``JointState.name``; ``None`` takes the controller's robot's (a
            loop's run) or leaves them empty.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        queue_size: int = 5000,
        drop_when_full: bool = True,
        close_on_end: bool = False,
        flush_every_s: float = 1.0,
        joint_names: Sequence[str] | None = None,
    ) -> None:
        if not (isinstance(queue_size, int) and queue_size >= 1):
            raise ConfigurationError(f"Recorder queue_size must be an int >= 1. Got: {queue_size!r}")
        if not (isinstance(flush_every_s, int | float) and flush_every_s > 0):
            raise ConfigurationError(f"Recorder flush_every_s must be a number > 0 [s]. Got: {flush_every_s!r}")
        from rosbags.typesys import Stores, get_typestore  # the record extra

        self.path = Path(path)
        self.queue_size = queue_size
        self.drop_when_full = drop_when_full
        self.close_on_end = close_on_end
        self.flush_every_s = float(flush_every_s)
        self.joint_names = None if joint_names is None else tuple(joint_names)
        self._types = get_typestore(Stores.ROS2_HUMBLE)
        #: Cycles queued, dropped (the queue was full) and records that failed to serialise or write.
        self.queued = self.dropped = self.errors = 0
        self._queue: collections.deque[tuple[Any, ...]] = collections.deque()
        self._wake = threading.Event()
        #: How long after each hand-over the writer's thread may write [s] (a loop's run: a share of its period).
        self._window_s = math.inf
        self._put_at = 0.0
        self._thread: threading.Thread | None = None
        self._controller: Controller | None = None
        self._runs = 0
        self._open()

    # -- the file and the writer's thread ---------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """Whether the file is finished and closed."""
        return self._thread is None

    def _open(self) -> None:
        from mcap.well_known import MessageEncoding, SchemaEncoding
        from mcap.writer import CompressionType, Writer

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed by close())
        self._writer = writer = Writer(self._file, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="ippo-ctrl")
        self._channels: dict[str, int] = {}
        msgdef, _ = self._types.generate_msgdef(JOINT_STATE, ros_version=2)
        joint_state = writer.register_schema(JOINT_STATE, SchemaEncoding.ROS2, msgdef.encode())
        for topic in ("/joint_states", "/joint_command"):
            self._channels[topic] = writer.register_channel(topic, MessageEncoding.CDR, joint_state)
        for topic, (name, schema) in SCHEMAS.items():
            schema_id = writer.register_schema(name, SchemaEncoding.JSONSchema, json.dumps(schema).encode())
            self._channels[topic] = writer.register_channel(topic, MessageEncoding.JSON, schema_id)
        self._last_ns = self._base_ns = self._sequence = self._run = 0
        self._run_kind = "loop"
        self._names: tuple[str, ...] = self.joint_names or ()
        self._scene: tuple[Any, Any] | None = None
        self._stopping = False
        self._thread = threading.Thread(target=self._drain, name=f"ippo_ctrl recorder {self.path.name}", daemon=True)
        self._thread.start()
        atexit.register(self.close)

    def close(self) -> None:
        """Write what is queued, finish the file (its index and summary) and close it; idempotent."""
        thread = self._thread
        if thread is None:
            return
        self._stopping = True
        self._wake.set()
        thread.join()
        self._thread = None
        atexit.unregister(self.close)
        try:
            self._writer.finish()
        finally:
            self._file.close()
        if self.dropped:
            LOG.warning("%s: %d cycles dropped (the recorder's queue was full)", self.path, self.dropped)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _drain(self) -> None:
        """The writer's thread: after each hand-over, write for at most the window (all of it when closing)."""
        queue, flushed = self._queue, time.monotonic()
        while True:
            self._wake.wait(self.flush_every_s)
            self._wake.clear()
            until = self._put_at + self._window_s
            while queue and (self._stopping or time.perf_counter() < until):
                try:
                    self._write(*queue.popleft())
                except Exception:
                    self.errors += 1
                    if self.errors == 1:
                        LOG.exception(
                            "%s: a record failed to serialise or write (later failures are counted)", self.path
                        )
                time.sleep(0)  # hand the GIL to the loop's thread between records
            if time.monotonic() - flushed >= self.flush_every_s:
                self._writer.flush()
                flushed = time.monotonic()
            if self._stopping and not queue:
                break

    # -- what producers call (the loop's thread) --------------------------------------------------------------

    def _put(self, item: tuple[Any, ...], always: bool = False) -> bool:
        """Queue ``item``; a cycle finds room or is dropped (or waits); a run's start or end (``always``) is
        queued even on a full queue."""
        if self._thread is None:
            raise ConfigurationError(f"the recorder of {self.path} is closed")
        while not always and len(self._queue) >= self.queue_size:
            if self.drop_when_full:
                return False
            time.sleep(0.001)
        self._queue.append(item)
        self._put_at = time.perf_counter()
        self._wake.set()
        return True

    def begin(self, kind: str, info: Mapping[str, Any]) -> None:
        """A run starts (``kind``: ``"loop"`` or ``"episode"``); ``info`` (JSON-ready) is written with it. An
        episode (a simulation: no deadlines) lifts the writing window a loop's run set."""
        self._runs += 1
        if kind != "loop":
            self._window_s = math.inf
        self._put(("begin", kind, self._runs, dict(info), time.time_ns()), always=True)

    def cycle(
        self,
        index: int,
        t_s: float,
        state: RobotState,
        command: JointCommand,
        timing: tuple[float, float, float, bool],
        target: np.ndarray | None,
        obstacles: Sequence[Obstacle],
        fresh: bool = True,
        sim: Mapping[str, Any] | None = None,
    ) -> None:
        """Queue cycle ``index`` at ``t_s`` [s] from its run's start: the measured ``state``, the ``command``,
        ``timing`` = (jitter, cycle time, step time [s], missed), the ``target`` [m] and ``obstacles`` in force,
        and a simulation's measurements ``sim`` (the ``/sim`` fields). Returns at once (see the module docs)."""
        c = command
        item = (
            "cycle",
            index,
            float(t_s),
            _floats(state.q),
            _floats(state.qd),
            _time(state.t),
            (_floats(c.q), _floats(c.qd), _floats(c.qdd), c.status, c.diagnostics),
            fresh,
            timing,
            target,
            obstacles,
            sim,
        )
        if self._put(item):
            self.queued += 1
        else:
            self.dropped += 1

    def end(self, info: Mapping[str, Any]) -> None:
        """The run ends; ``info`` (JSON-ready) is written with it, with the recorder's counts."""
        counts = {"queued": self.queued, "dropped": self.dropped}
        self._put(("end", {**dict(info), "recorder": counts}), always=True)

    # -- as a loop observer -----------------------------------------------------------------------------------

    def on_start(self, controller: Controller, rate_hz: float, connected: bool) -> None:
        """A loop's run starts: opens the file again if a run's end closed it (``close_on_end``)."""
        if self.closed:
            self._open()
        self._window_s = WINDOW_FRACTION / rate_hz
        self._controller = controller
        robot = controller.robot
        info = {
            "rate_hz": rate_hz,
            "mode": controller.config.mode,
            "robot": robot.urdf_path.stem,
            "tcp_frame": robot.tcp_frame,
            "joint_names": list(self.joint_names or robot.joint_names),
        }
        self.begin("loop", info)

    def on_cycle(self, cycle: LoopCycle) -> None:
        """Queues the cycle with the controller's target and obstacles."""
        controller = self._controller
        if controller is None:
            return
        timing = (cycle.jitter_s, cycle.cycle_time_s, cycle.step_s, cycle.missed)
        obstacles = controller.collision.obstacles
        self.cycle(
            cycle.index, cycle.t_s, cycle.state, cycle.command, timing, controller.target, obstacles, cycle.fresh
        )

    def on_end(self, result: RunResult) -> None:
        """Writes the run's result; closes the file with ``close_on_end``, else flushes it."""
        if self.closed:
            return
        self.end({"result": result.to_dict()})
        self._controller = None
        if self.close_on_end:
            self.close()

    # -- the writer's thread ----------------------------------------------------------------------------------

    def _log_ns(self, t_s: float) -> int:
        ns = max(self._base_ns + round(1e9 * t_s), self._last_ns)
        self._last_ns = ns
        return ns

    def _json(self, topic: str, message: Mapping[str, Any], log_ns: int) -> None:
        data = json.dumps(message, separators=(",", ":"), allow_nan=False).encode()
        self._writer.add_message(self._channels[topic], log_ns, data, log_ns, self._sequence)

    def _joint_state(self, topic: str, position: np.ndarray, velocity: np.ndarray, log_ns: int) -> None:
        types = self._types.types
        stamp = types["builtin_interfaces/msg/Time"](sec=log_ns // 1_000_000_000, nanosec=log_ns % 1_000_000_000)
        message = types[JOINT_STATE](
            header=types["std_msgs/msg/Header"](stamp=stamp, frame_id=""),
            name=list(self._names if len(self._names) == position.size else ()),
            position=position,
            velocity=velocity,
            effort=np.zeros(0),
        )
        data = bytes(self._types.serialize_cdr(message, JOINT_STATE))
        self._writer.add_message(self._channels[topic], log_ns, data, log_ns, self._sequence)

    def _write(self, kind: str, *args: Any) -> None:
        if kind == "cycle":
            self._write_cycle(*args)
            return
        if kind == "begin":
            run_kind, run, info, wall_ns = args
            self._run, self._run_kind = run, run_kind
            self._base_ns = max(wall_ns, self._last_ns + 1_000_000)
            self._scene = None
            self._names = tuple(info.get("joint_names", self.joint_names or ()))
            message = {"event": "start", "kind": run_kind, "run": run, "info": info}
            log_ns = self._log_ns(0.0)
        else:
            (info,) = args
            message = {"event": "end", "kind": self._run_kind, "run": self._run, "info": info}
            log_ns = self._last_ns
        self._json("/run", message, log_ns)

    def _write_cycle(
        self,
        index: int,
        t_s: float,
        q: np.ndarray,
        qd: np.ndarray,
        state_t: float,
        command: tuple[np.ndarray, np.ndarray, np.ndarray, str, Any],
        fresh: bool,
        timing: tuple[float, float, float, bool],
        target: np.ndarray | None,
        obstacles: Sequence[Obstacle],
        sim: Mapping[str, Any] | None,
    ) -> None:
        self._sequence += 1
        log_ns = self._log_ns(t_s)
        q_cmd, qd_cmd, qdd, status, diag = command
        run = self._run
        self._joint_state("/joint_states", q, qd, log_ns)
        self._joint_state("/joint_command", q_cmd, qd_cmd, log_ns)
        controller = {
            "run": run,
            "cycle": index,
            "t_s": t_s,
            "state_t_s": finite(state_t),
            "fresh": bool(fresh),
            "status": status,
            "reason": diag.reason,
            "active": list(diag.active),
            "min_clearance_m": finite(diag.min_clearance_m),
            "clearance_pair": diag.clearance_pair,
            "solve_time_s": finite(diag.solve_time_s),
            "policy_queried": bool(diag.policy_queried),
            "qdd": finite_list(qdd),
        }
        self._json("/controller", controller, log_ns)
        jitter, cycle_time, step, missed = timing
        times = {"jitter_s": finite(jitter), "cycle_time_s": finite(cycle_time), "step_s": finite(step)}
        self._json("/timing", {"run": run, "cycle": index, **times, "missed": bool(missed)}, log_ns)
        scene = self._scene
        if scene is None or scene[1] is not obstacles or not _same(scene[0], target):
            self._scene = (target, obstacles)
            where = None if target is None else finite_list(target)
            shapes = [obstacle_dict(o) for o in obstacles]
            self._json("/scene", {"run": run, "cycle": index, "target": where, "obstacles": shapes}, log_ns)
        if sim is not None:
            fields = {k: (finite_list(v) if np.ndim(v) else _scalar(v)) for k, v in sim.items()}
            self._json("/sim", {"run": run, "cycle": index, **fields}, log_ns)


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is b
    return bool(np.array_equal(a, b))


def _scalar(value: Any) -> Any:
    if isinstance(value, bool | np.bool_):
        return bool(value)
    return finite(value)


__all__ = [
    "CYCLE_TOPICS",
    "JOINT_STATE",
    "OBSTACLE_SCHEMA",
    "SCHEMAS",
    "Recorder",
    "finite",
    "finite_list",
    "obstacle_dict",
]
