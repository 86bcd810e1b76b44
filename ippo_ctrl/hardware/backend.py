"""The one interface every robot backend implements, and its health report.

A :class:`Backend` is the only thing in ippo-ctrl that talks to a robot (or a stand-in for one). The
:class:`~ippo_ctrl.hardware.ControlLoop` drives it once per control cycle::

    state = backend.read_state()        # RobotState(q [rad], qd [rad/s], t [s]) with the robot's timestamp
    command = controller.step(state)
    backend.send(command)               # JointCommand(q, qd, qdd, ...): the set-point for the next cycle
    ...
    backend.stop()                      # on the way out, whatever happened

Contract:

* :meth:`~Backend.read_state` returns the newest state the robot sent. A state that is not new (a dropped or
  stalled packet) carries its old timestamp ``t``: the loop tells fresh from stale by ``t`` alone.
* :meth:`~Backend.stop` asks the robot to come to rest on its own, within its limits (UR ``stopJ`` /
  ``servoStop``, CiA 402 quick stop). It is idempotent and may be called in any state; it raises a
  :class:`~ippo_ctrl.hardware.BackendError` when the request cannot reach the robot (the robot's own watchdog
  must then stop it).
* Failures are typed: :class:`~ippo_ctrl.hardware.ConnectionLostError`,
  :class:`~ippo_ctrl.hardware.ProtectiveStopError`, or another :class:`~ippo_ctrl.hardware.BackendError`.
* ``with backend:`` connects on entry and closes on exit; :meth:`~Backend.close` stops the arm first when it
  was streaming, and is idempotent.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from ippo_ctrl.control import JointCommand, RobotState
from ippo_ctrl.hardware.errors import BackendError

#: Fault flags a backend may report in :attr:`BackendHealth.faults`.
FAULT_FLAGS = ("connection_lost", "protective_stop", "stalled", "error")


@dataclass(frozen=True)
class BackendHealth:
    """A snapshot of a backend's link and counters.

    Attributes:
        connected: Whether the link is up.
        faults: Active fault flags, a subset of :data:`FAULT_FLAGS` in that order.
        last_error: The last error the backend met ('' if none).
        reads: States read (calls to ``read_state`` that returned).
        stale_reads: Of those, states that repeated the previous timestamp (dropped or stalled packets).
        sends: Commands accepted by ``send``.
        stops: Calls to ``stop`` (including ones that could not reach the robot).
        errors: Errors raised by any method.
    """

    connected: bool
    faults: tuple[str, ...] = ()
    last_error: str = ""
    reads: int = 0
    stale_reads: int = 0
    sends: int = 0
    stops: int = 0
    errors: int = 0

    def to_dict(self) -> dict[str, object]:
        """The snapshot as JSON-ready values."""
        return {
            "connected": self.connected,
            "faults": list(self.faults),
            "last_error": self.last_error,
            "reads": self.reads,
            "stale_reads": self.stale_reads,
            "sends": self.sends,
            "stops": self.stops,
            "errors": self.errors,
        }


class Backend(abc.ABC):
    """A robot (real or simulated) behind one interface; see the module docs for the contract."""

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the link and make the robot ready to accept commands (idempotent)."""

    @abc.abstractmethod
    def read_state(self) -> RobotState:
        """The newest measured state: joint positions [rad], velocities [rad/s] and the robot's time [s]."""

    @abc.abstractmethod
    def send(self, command: JointCommand) -> None:
        """Send one cycle's set-point (``command.q`` [rad], ``command.qd`` [rad/s], ``command.qdd`` [rad/s^2])."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Ask the robot to come to rest on its own, within its limits (idempotent)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop the arm if it was streaming, then release the link (idempotent)."""

    @abc.abstractmethod
    def health(self) -> BackendHealth:
        """The link's state and counters now."""

    # -- the counters every backend keeps (read by health()) -----------------------------------------------------

    def _reset_counters(self) -> None:
        """Zero the read/send/stop/error counters and forget the last error."""
        self._reads = self._stale_reads = self._sends = self._stops = self._errors = 0
        self._last_error = ""

    def _fail(self, exc: Exception) -> Exception:
        """Count ``exc`` as an error and keep its text for :meth:`health`; returns it, to be raised."""
        self._errors += 1
        self._last_error = f"{type(exc).__name__}: {exc}"
        return exc

    def _check_reseed(self, q: np.ndarray, seed_q: np.ndarray | None, tolerance_rad: float, who: str) -> None:
        """The first command after a connect must start within ``tolerance_rad`` [rad] of the measured ``seed_q``
        on every joint (``None``: not the first command); a :class:`BackendError`, counted, otherwise."""
        if seed_q is None:
            return
        jump = float(np.max(np.abs(q - seed_q)))
        if jump > tolerance_rad:
            raise self._fail(
                BackendError(
                    f"{who}: the first command after connect is {jump:.4f} rad from the measured q "
                    f"(> {tolerance_rad}); re-seed the trajectory from read_state()"
                )
            )

    def _health(self, connected: bool, faults: tuple[str, ...] = ()) -> BackendHealth:
        """A :class:`BackendHealth` from the counters, with the backend's own ``connected`` and ``faults``."""
        return BackendHealth(
            connected=connected,
            faults=faults,
            last_error=self._last_error,
            reads=self._reads,
            stale_reads=self._stale_reads,
            sends=self._sends,
            stops=self._stops,
            errors=self._errors,
        )

    def __enter__(self) -> Backend:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def brake_step(q: np.ndarray, qd: np.ndarray, deceleration: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One step of a robot's own stop: each joint's speed falls by ``deceleration dt`` [rad/s^2 * s] toward 0
    (never past it) and the position integrates the mean velocity over the step (trapezoidal).

    Returns the new positions [rad] and velocities [rad/s].
    """
    speed = np.maximum(np.abs(qd) - deceleration * dt_s, 0.0)
    qd_new = np.sign(qd) * speed
    return q + 0.5 * (qd + qd_new) * dt_s, qd_new
