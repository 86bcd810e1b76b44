"""The live 3D view of a control loop in the browser, on viser (the ``view`` extra).

A :class:`LiveView` is a :class:`~ippo_ctrl.hardware.events.LoopObserver`: ``ControlLoop(..., view=True)`` (or a
``LiveView(port=...)``) shows each run at :attr:`LiveView.url`, on every backend; the closed loop in simulation
(:class:`~ippo_ctrl.sim.closed_loop.ClosedLoop`, ``ippo-ctrl demo --view``) feeds it through :meth:`LiveView.begin`,
:meth:`LiveView.cycle` and :meth:`LiveView.end`, and ``ippo-ctrl replay run.mcap --view`` through
:func:`ippo_ctrl.view.replay.replay_into`.

**What it shows** (scene tree names in brackets; ``docs/view.md`` has a screenshot): the robot at its measured
joint positions (``/robot``, grey) and at the command (``/ghost``, translucent blue), from the robot's URDF
(:mod:`ippo_ctrl.view.live_scene` says how); the target (``/target``, a red sphere in transform controls, with
axes when the controller has an orientation for it); every obstacle (``/obstacles/<i>``, orange, each in
transform controls: spheres, boxes, capsules, cylinders and convex meshes drawn as themselves, a half-space as a
translucent square on its boundary plane), moving ones moving; the smallest clearance as the segment between the
witness points of the nearest pair at the measured joints (``/clearance``, computed with the core's own distance
code), green at :data:`~ippo_ctrl.view.live_scene.GREEN_MARGIN_M` or more beyond that pair's clearance, through
yellow, red at the clearance or inside it; the TCP's trail (``/trail``); and a text panel with the controller's
status, its reason, the active constraints, the smallest clearance and the time.

**Threading.** The loop's thread pays one thing per cycle (:meth:`LiveView.on_cycle`): it applies an edit from
the browser if one is waiting (``Controller.set_target`` / ``set_obstacles``, the public API, on the loop's own
thread between two ``step`` calls), then puts the cycle into a latest-value slot (a tuple assignment, a few
microseconds). It never waits for anything. A forwarding thread of the view's own takes the latest cycle about
``rate_hz`` (30) times a second and sends it (pickled, ~50 us) to the scene process, which runs viser and
draws; in a loop's run it sends only in the first :data:`WINDOW_FRACTION` of a period after a cycle hands over
(while the loop sleeps toward its next deadline), so that it holds no GIL when the loop wakes. The scene process
(:mod:`ippo_ctrl.view.live_scene`) has its own interpreter (no GIL shared with the loop), runs at a lower
priority (``nice`` 10), and draws only the latest frame it has: a slow or closed browser backs up viser's queue
there, and at worst the socket to it, which only the forwarding thread writes to. Drags come back over the same
socket into a slot the loop's next cycle takes.

Importing this module imports neither viser nor yourdfpy; :class:`LiveView` checks they are there and names the
``view`` extra if not.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib.util
import itertools
import logging
import math
import secrets
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from multiprocessing.connection import Connection, Listener
from typing import Any, NamedTuple

import numpy as np

from ippo_ctrl.control import Controller, JointCommand, RobotState
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.hardware.events import LoopCycle, RunResult
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.shapes import Obstacle

LOG = logging.getLogger("ippo_ctrl.view.live")
#: In a loop's run the forwarding thread sends only in this share of a period after each cycle hands over.
WINDOW_FRACTION = 0.4
#: How long the scene process may take to start and report its port [s].
START_TIMEOUT_S = 60.0


class ViewFrame(NamedTuple):
    """One cycle as the view draws it.

    Attributes:
        t_s: The cycle's time from its run's start [s].
        q: Measured joint positions [rad], shape (nq,).
        q_command: Commanded joint positions [rad], shape (nq,).
        status: The command's status (``"ok"``, ``"limited"``, ``"paused"``, ...).
        reason: ``diagnostics.reason``.
        active: ``diagnostics.active``, the binding constraints.
        min_clearance_m: ``diagnostics.min_clearance_m`` [m] (``inf``: unknown).
        target: The target [m], shape (3,), or ``None``.
        obstacles: The obstacles in force (any shape of :mod:`ippo_ctrl.scene.shapes`).
        orientation: The target's orientation as a quaternion (w, x, y, z), or ``None`` (a position target).
    """

    t_s: float
    q: np.ndarray
    q_command: np.ndarray
    status: str
    reason: str
    active: tuple[str, ...]
    min_clearance_m: float
    target: np.ndarray | None
    obstacles: tuple[Obstacle, ...]
    orientation: np.ndarray | None = None


class _Edits(NamedTuple):
    """What the browser (or :meth:`LiveView.set_target`) asks the controller for; ``seq`` counts the asks."""

    seq: int
    target: np.ndarray | None
    obstacles: Mapping[int, np.ndarray]


def _check_installed() -> None:
    missing = [name for name in ("viser", "yourdfpy") if importlib.util.find_spec(name) is None]
    if missing:
        raise ConfigurationError(f"the live view needs {' and '.join(missing)}: pip install 'ippo-ctrl[view]'")


def _point(values: Iterable[float], what: str) -> np.ndarray:
    point = np.array(list(values), dtype=float)
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        raise ConfigurationError(f"{what} needs 3 finite numbers [m]. Got: {point.tolist()}")
    return point


class LiveView:
    """The live view (see the module docs); a context manager. Starts the scene process and its server now.

    Args:
        host: Where the server listens (``"0.0.0.0"``: every interface).
        port: Its port; viser takes the next free one if it is taken (:attr:`url` says which).
        rate_hz: Frames a second [Hz].
        trail_s: Length of the TCP trail [s].
        controls: Transform controls on the target and the obstacles (dragging them moves them for the
            controller).
        verbose: Let viser print its banner and log.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        rate_hz: float = 30.0,
        trail_s: float = 5.0,
        controls: bool = True,
        verbose: bool = False,
    ) -> None:
        if not (isinstance(rate_hz, int | float) and 0 < rate_hz <= 120):
            raise ConfigurationError(f"LiveView rate_hz must be a number in (0, 120] [Hz]. Got: {rate_hz!r}")
        if not (isinstance(trail_s, int | float) and trail_s >= 0):
            raise ConfigurationError(f"LiveView trail_s must be a number >= 0 [s]. Got: {trail_s!r}")
        if not (isinstance(port, int) and 0 < port < 65536):
            raise ConfigurationError(f"LiveView port must be an int in 1..65535. Got: {port!r}")
        _check_installed()
        self.host = host
        self.rate_hz = float(rate_hz)
        #: Frames sent to the scene process, and cycles published (most are skipped: only the latest is sent).
        self.sent = self.published = 0
        self._slot: ViewFrame | None = None
        self._edits = _Edits(0, None, {})
        self._applied = 0
        self._edit_lock = threading.Lock()
        self._controller: Controller | None = None
        self._robot: RobotModel | None = None
        self._window_s = math.inf
        self._put_at = 0.0
        self._want = False
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._outbox: list[tuple[Any, ...]] = []  # messages other than frames, in order (the forwarder sends)
        self._replies: dict[int, dict[str, Any]] = {}
        self._replied = threading.Condition()
        self._queries = itertools.count(1)
        key = secrets.token_bytes(16)
        with Listener(("127.0.0.1", 0), authkey=key) as listener:
            address = "{}:{}".format(*listener.address)
            command = [
                sys.executable, "-m", "ippo_ctrl.view.live_scene", "--connect", address, "--authkey", key.hex(),
                "--host", host, "--port", str(port), "--rate", str(self.rate_hz), "--trail", str(float(trail_s)),
                *(() if controls else ("--no-controls",)), *(("--verbose",) if verbose else ()),
            ]  # fmt: skip
            self._process = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=None if verbose else subprocess.DEVNULL
            )
            self._conn = self._accept(listener)
        message = self._conn.recv() if self._conn.poll(START_TIMEOUT_S) else None
        if not (isinstance(message, tuple) and message[:1] == ("ready",)):
            self._process.kill()
            raise ConfigurationError(f"the live view's scene process did not start (it said {message!r})")
        self.port = int(message[1])
        self._thread = threading.Thread(target=self._forward, name="ippo_ctrl live view", daemon=True)
        self._thread.start()
        atexit.register(self.close)

    def _accept(self, listener: Listener) -> Connection:
        """The scene process's connection, or an error if it exits or takes longer than START_TIMEOUT_S."""
        result: list[Connection] = []
        waiter = threading.Thread(target=lambda: result.append(listener.accept()), daemon=True)
        waiter.start()
        end = time.monotonic() + START_TIMEOUT_S
        while waiter.is_alive() and time.monotonic() < end and self._process.poll() is None:
            waiter.join(0.05)
        if not result:
            self._process.kill()
            raise ConfigurationError(
                f"the live view's scene process did not connect (exit status {self._process.poll()})"
            )
        return result[0]

    # -- the server ------------------------------------------------------------------------------------------

    @property
    def url(self) -> str:
        """The page's address."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._stopping.is_set()

    def close(self) -> None:
        """Stop the forwarding thread and the scene process (its server); idempotent."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        self._wake.set()
        self._thread.join(timeout=5.0)
        with contextlib.suppress(OSError):  # the scene process is gone already
            self._conn.send(("close",))
        try:
            self._process.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._conn.close()
        atexit.unregister(self.close)

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- edits: the browser's drags and the Python API -------------------------------------------------------

    def _ask(self, target: np.ndarray | None = None, obstacle: tuple[int, np.ndarray] | None = None) -> None:
        with self._edit_lock:
            edits = self._edits
            moved = dict(edits.obstacles)
            if obstacle is not None:
                moved[obstacle[0]] = obstacle[1]
            self._edits = _Edits(edits.seq + 1, edits.target if target is None else target, moved)

    def set_target(self, xyz: Iterable[float]) -> None:
        """Move the target to ``xyz`` [m] as a drag would: the loop's next cycle gives it to the controller
        (``Controller.set_target``), and the view's controls follow."""
        self._ask(target=_point(xyz, "LiveView.set_target"))

    def move_obstacle(self, index: int, center: Iterable[float]) -> None:
        """Move obstacle ``index``'s ``center`` to ``center`` [m] as a drag would: it keeps its shape, size and
        orientation (a half-space's boundary plane passes through ``center``), and its velocity becomes zero."""
        self._ask(obstacle=(int(index), _point(center, "LiveView.move_obstacle")))

    def apply_edits(self, controller: Controller) -> bool:
        """The loop's thread: give ``controller`` what was asked for since the last call. Returns whether the
        obstacles changed (a simulation moves its own copy of them then)."""
        edits = self._edits  # one read: the askers swap the tuple whole
        if edits.seq == self._applied:
            return False
        self._applied = edits.seq
        with self._edit_lock:  # taken: a later ask starts afresh (whoever else sets them may have since)
            if self._edits.seq == edits.seq:
                self._edits = _Edits(edits.seq, None, {})
        if edits.target is not None:
            controller.set_target(edits.target)
        if not edits.obstacles:
            return False
        current = controller.collision.obstacles
        still = np.zeros(3)
        moved = tuple(
            o.moved_to(edits.obstacles[i]).with_velocity(still) if i in edits.obstacles else o
            for i, o in enumerate(current)
        )
        controller.set_obstacles(moved)
        return True

    # -- what producers call ---------------------------------------------------------------------------------

    def bind(self, robot: RobotModel, clearances: Mapping[str, float] | None = None, table: Any = None) -> None:
        """Draw ``robot`` from now on; ``clearances`` [m] per pair kind (``"obstacle"``, ``"table"``, ``"self"``)
        colour the clearance segment, ``table`` (a :class:`~ippo_ctrl.scene.shapes.HalfSpace`) is the one the
        distances include."""
        from ippo_ctrl.robot.collision import TABLE_TOP

        self._robot = robot
        self._send(("robot", robot, dict(clearances or {}), TABLE_TOP if table is None else table))

    def _send(self, message: tuple[Any, ...]) -> None:
        """Queue a message for the forwarding thread (in order, before the next frame)."""
        self._outbox.append(message)
        self._wake.set()

    def publish(self, frame: ViewFrame) -> None:
        """Put ``frame`` into the latest-value slot; returns at once."""
        self._slot = frame
        self.published += 1
        self._put_at = time.perf_counter()
        if self._want:
            self._want = False
            self._wake.set()

    def begin(self, controller: Controller, rate_hz: float | None = None) -> None:
        """A run of ``controller`` starts; ``rate_hz`` [Hz] is its loop's, whose periods the forwarding thread
        keeps out of (``None``: a simulation or a replay, no deadlines)."""
        safety = controller.config.safety
        clearances = {
            "obstacle": safety.obstacle_clearance_m,
            "table": safety.table_clearance_m,
            "self": safety.self_clearance_m,
        }
        self.bind(controller.robot, clearances, controller.collision.table)
        self._controller = controller
        self._window_s = math.inf if rate_hz is None else WINDOW_FRACTION / rate_hz

    def cycle(self, t_s: float, state: RobotState, command: JointCommand) -> bool:
        """A cycle of the controller of :meth:`begin`: apply the edits, then publish it. Returns whether the
        obstacles were edited (see :meth:`apply_edits`)."""
        controller = self._controller
        if controller is None:
            return False
        edited = self.apply_edits(controller)
        diag = command.diagnostics
        self.publish(
            ViewFrame(
                float(t_s),
                np.array(state.q, dtype=float),
                np.array(command.q, dtype=float),
                command.status,
                diag.reason,
                tuple(diag.active),
                float(diag.min_clearance_m),
                controller.target,
                controller.collision.obstacles,
                getattr(controller, "target_orientation", None),
            )
        )
        return edited

    def end(self, text: str = "run ended") -> None:
        """The run ended (``text`` says how): the forwarding thread sends without a window again."""
        self._controller = None
        self._window_s = math.inf
        self._send(("end", text))

    # -- as a loop observer ----------------------------------------------------------------------------------

    def on_start(self, controller: Controller, rate_hz: float, connected: bool) -> None:
        """A loop's run starts: draw its controller's robot."""
        self.begin(controller, rate_hz)

    def on_cycle(self, cycle: LoopCycle) -> None:
        """Apply the browser's edits, hand the cycle over (see the module docs)."""
        self.cycle(cycle.t_s, cycle.state, cycle.command)

    def on_end(self, result: RunResult) -> None:
        """The run ended; the text says how."""
        self.end(f"run ended: {result.outcome} ({result.reason})")

    # -- the forwarding thread -------------------------------------------------------------------------------

    def _forward(self) -> None:
        period = 1.0 / self.rate_hz
        due = time.perf_counter()
        sent: ViewFrame | None = None
        conn = self._conn
        try:
            while not self._stopping.is_set():
                self._wake.wait(max(0.0, due - time.perf_counter()))
                self._wake.clear()
                while conn.poll():
                    self._receive(conn.recv())
                while self._outbox:
                    conn.send(self._outbox.pop(0))
                now = time.perf_counter()
                if now < due:
                    continue
                due = max(due + period, now)
                if self._slot is None or self._slot is sent:
                    continue
                self._wait_for_window()
                frame = self._slot
                if self._stopping.is_set() or frame is None:
                    break
                conn.send(("frame", frame))
                sent = frame
                self.sent += 1
        except (OSError, EOFError):
            if not self._stopping.is_set():
                LOG.warning("the live view's scene process went away; the view shows nothing more")

    def _wait_for_window(self) -> None:
        """Return while the last hand-over's window is open, else once the next cycle hands over."""
        while self._window_s != math.inf and time.perf_counter() - self._put_at > self._window_s:
            self._wake.clear()
            self._want = True
            if not self._wake.wait(0.1) and self._controller is None:
                return
            if self._stopping.is_set():
                return

    def _receive(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "target":
            self._ask(target=np.array(message[1], dtype=float))
        elif kind == "obstacle":
            self._ask(obstacle=(int(message[1]), np.array(message[2], dtype=float)))
        elif kind == "state":
            with self._replied:
                self._replies[message[1]] = message[2]
                self._replied.notify_all()

    # -- for tests and tools ---------------------------------------------------------------------------------

    def query(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """The scene's state once it has drawn the latest frame sent: ``names`` (its nodes: ``/robot``,
        ``/ghost``, ``/target``, ``/obstacles/0``, ...), ``status_text`` (the text panel), ``frames`` drawn,
        ``errors``, ``t_s`` of the last frame drawn, ``clients`` connected, ``trail_points``, ``witness``."""
        number = next(self._queries)
        self._send(("query", number))
        end = time.monotonic() + timeout_s
        with self._replied:
            while number not in self._replies:
                left = end - time.monotonic()
                if left <= 0 or self._stopping.is_set():
                    raise ConfigurationError(f"the live view's scene did not answer within {timeout_s} s")
                self._replied.wait(min(left, 0.1))
                self._wake.set()
            return self._replies.pop(number)

    def flush(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """Send the latest frame now (outside any window) and return :meth:`query` after it is drawn."""
        frame = self._slot
        if frame is not None:
            self._send(("frame", frame))
        return self.query(timeout_s)


__all__ = ["START_TIMEOUT_S", "WINDOW_FRACTION", "LiveView", "ViewFrame"]
