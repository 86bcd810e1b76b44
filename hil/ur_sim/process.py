"""A :class:`~hil.ur_sim.simulator.URSimulator` in a child process (:class:`URSimProcess`), and the command
line (``python -m hil.ur_sim``, :func:`main`).

In-process use with ``ur-rtde``: its constructors hold the GIL (they are pybind11 calls that do not release
it), so an :class:`URSimulator` in the same process never gets to answer and the client hangs. Run it in a
child process with :class:`URSimProcess` (same fault-injection methods, over a pipe), or as ``python -m
hil.ur_sim``. ``ur-rtde`` 1.6.5 dials fixed ports (RTDE 30004, dashboard 29999, script 30003); to run several
simulators side by side, give each its own loopback address (any of 127.0.0.0/8 on Linux).
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import threading
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection

from hil.ur_sim.simulator import URSimulator

#: The :class:`URSimulator` methods a :class:`URSimProcess` forwards.
REMOTE_METHODS = (
    "set_state",
    "state",
    "now",
    "set_safety_status_bits",
    "protective_stop",
    "emergency_stop",
    "clear_faults",
    "set_output_register",
    "stall",
    "drop_connections",
    "accept_connections",
    "safety_status_bits",
    "client_count",
    "packages_sent",
    "max_output_delay_s",
    "max_output_delay_at_s",
    "output_requests",
    "inputs",
    "last_script",
    "scripts_received",
    "program_running",
    "program_status",
    "stop_program",
    "run_program",
    "peak_joint_speed",
    "reset_peak_joint_speed",
)


def _child(conn: Connection, kwargs: dict[str, object]) -> None:
    try:
        sim = URSimulator(**kwargs).start()  # type: ignore[arg-type]
    except Exception as exc:  # reported to the parent, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ok", (sim.rtde_port, sim.dashboard_port, sim.script_port)))
    try:
        while True:
            try:
                name, args = conn.recv()
            except EOFError:
                break
            if name == "close":
                break
            try:
                attr = getattr(sim, name)
                result = attr(*args) if callable(attr) else attr
                conn.send(("ok", result))
            except Exception as exc:  # the parent re-raises it
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        sim.close()
        with contextlib.suppress(OSError):
            conn.send(("ok", None))


class URSimProcess:
    """A :class:`URSimulator` in a child process (``spawn``), driven over a pipe.

    Takes :class:`URSimulator`'s arguments (but not ``source`` or ``log``, which do not cross processes) and
    forwards :data:`REMOTE_METHODS`: e.g. ``sim.set_state(q)``, ``sim.protective_stop()``,
    ``sim.drop_connections(refuse=True)``; attributes and properties are methods here (``sim.client_count()``).

    Args:
        start_timeout_s: How long [s] :meth:`start` waits for the child to listen.
        **kwargs: Passed to :class:`URSimulator`.
    """

    def __init__(self, start_timeout_s: float = 20.0, **kwargs: object) -> None:
        if "source" in kwargs or "log" in kwargs:
            raise ValueError("URSimProcess cannot take source or log (they do not cross processes)")
        self._kwargs = kwargs
        self._timeout_s = start_timeout_s
        self._conn: Connection | None = None
        self._process: multiprocessing.process.BaseProcess | None = None
        self._lock = threading.Lock()
        self.rtde_port = 0
        self.dashboard_port: int | None = None
        self.script_port: int | None = None
        self.host = str(kwargs.get("host", "127.0.0.1"))

    def start(self) -> URSimProcess:
        """Start the child and wait until it listens; raises ``RuntimeError`` if it cannot."""
        if self._process is not None:
            return self
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        self._process = ctx.Process(target=_child, args=(child, self._kwargs), daemon=True, name="ur_sim")
        self._process.start()
        child.close()
        self._conn = parent
        if not parent.poll(self._timeout_s):
            self.close()
            raise RuntimeError(f"ur_sim child did not start within {self._timeout_s} s")
        status, value = parent.recv()
        if status != "ok":
            self.close()
            raise RuntimeError(f"ur_sim child failed to start: {value}")
        self.rtde_port, self.dashboard_port, self.script_port = value
        return self

    def call(self, name: str, *args: object) -> object:
        """Call (or read) ``name`` on the simulator in the child; its errors come back as ``RuntimeError``."""
        if name not in REMOTE_METHODS:
            raise ValueError(f"name must be one of {', '.join(REMOTE_METHODS)}. Got: {name!r}")
        with self._lock:
            if self._conn is None:
                raise RuntimeError("ur_sim child is not running (call start() first)")
            self._conn.send((name, args))
            if not self._conn.poll(10.0):
                raise RuntimeError(f"ur_sim child did not answer {name} within 10 s")
            status, value = self._conn.recv()
        if status != "ok":
            raise RuntimeError(f"ur_sim child: {name} failed: {value}")
        return value

    def __getattr__(self, name: str) -> Callable[..., object]:
        if name in REMOTE_METHODS:
            return lambda *args: self.call(name, *args)
        raise AttributeError(name)

    def close(self) -> None:
        """Stop the child (idempotent)."""
        conn, process = self._conn, self._process
        self._conn = self._process = None
        if conn is not None:
            with contextlib.suppress(OSError, EOFError, BrokenPipeError):
                conn.send(("close", ()))
                if conn.poll(5.0):
                    conn.recv()
            conn.close()
        if process is not None:
            process.join(timeout=5.0)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5.0)

    def __enter__(self) -> URSimProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.ur_sim``: serve a simulated UR controller until interrupted."""
    parser = argparse.ArgumentParser(
        prog="python -m hil.ur_sim",
        description=(
            "A simulated UR e-Series controller on loopback: RTDE, a minimal dashboard server, and the script port "
            "on which ur-rtde's control script is accepted and emulated."
        ),
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--rtde-port", type=int, default=30004, help="RTDE port (default 30004; 0: any free)")
    parser.add_argument("--dashboard-port", type=int, default=29999, help="dashboard port (default 29999; -1: off)")
    parser.add_argument(
        "--script-port", type=int, default=30003, help="script upload port (default 30003; 0: any free; -1: off)"
    )
    parser.add_argument("--q0", type=float, nargs=6, metavar="Q", help="start joint positions [rad]")
    parser.add_argument("--max-frequency", type=float, default=500.0, help="highest output rate [Hz] (500)")
    parser.add_argument("--version", default="5.11.0.0", help="controller version answered (default 5.11.0.0)")
    parser.add_argument("--verbose", action="store_true", help="log every request")
    args = parser.parse_args(argv)
    version = tuple(int(x) for x in args.version.split("."))
    if len(version) != 4:
        parser.error(f"--version must be major.minor.bugfix.build. Got: {args.version!r}")
    kwargs: dict[str, object] = {}
    if args.q0 is not None:
        kwargs["q0"] = tuple(args.q0)
    sim = URSimulator(
        host=args.host,
        rtde_port=args.rtde_port,
        dashboard_port=None if args.dashboard_port < 0 else args.dashboard_port,
        script_port=None if args.script_port < 0 else args.script_port,
        max_frequency_hz=args.max_frequency,
        controller_version=(version[0], version[1], version[2], version[3]),
        log=print if args.verbose else None,
        **kwargs,  # type: ignore[arg-type]
    )
    sim.start()
    print(
        f"ur_sim: RTDE on {sim.host}:{sim.rtde_port}, dashboard on {sim.dashboard_port}, "
        f"script port {sim.script_port} (Ctrl-C to stop)"
    )
    sim.serve_forever()
    return 0
