"""Shared by the tests that run the hil/ rigs."""

from __future__ import annotations

import random
import socket
import time
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import pytest

from ippo_ctrl.controller import JointCommand
from ippo_ctrl.hardware import Backend
from ippo_ctrl.robot.model import JointLimits

B = TypeVar("B", bound=Backend)

#: The ports ur-rtde 1.6.5 dials, fixed: RTDE, dashboard, script upload (the control interface needs all three).
UR_RTDE_PORTS = (30004, 29999, 30003)


def free_loopback_host(*ports: int) -> str:
    """A loopback address where every TCP port in ``ports`` (default: 30004) is free (ur-rtde's interfaces
    cannot change their ports, see :data:`UR_RTDE_PORTS`); skips the test when none is found."""
    wanted = ports or (30004,)
    rng = random.Random()
    for _ in range(50):
        host = f"127.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}.{rng.randrange(2, 255)}"
        if all(_port_free(host, port) for port in wanted):
            return host
    pytest.skip(f"no loopback address with ports {wanted} free")


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def assert_commands_within_limits(
    commands: Sequence[JointCommand], limits: JointLimits, dt_s: float, rtol: float = 1e-6, jerk: bool = True
) -> None:
    """Every command within the position range, the velocity and acceleration limits; consecutive ones no
    further apart than the velocity, acceleration and (with ``jerk``) jerk limits allow in one cycle ``dt_s``."""
    assert commands, "no command was sent"
    q = np.array([c.q for c in commands])
    qd = np.array([c.qd for c in commands])
    qdd = np.array([c.qdd for c in commands])
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))
    assert np.all(q >= limits.lower) and np.all(q <= limits.upper)
    assert np.all(np.abs(qd) <= limits.velocity * (1 + rtol))
    assert np.all(np.abs(qdd) <= limits.acceleration * (1 + rtol))
    assert np.all(np.abs(np.diff(q, axis=0)) <= limits.velocity * dt_s * (1 + rtol) + 1e-12)
    assert np.all(np.abs(np.diff(qd, axis=0)) <= limits.acceleration * dt_s * (1 + rtol) + 1e-12)
    if jerk:
        assert np.all(np.abs(np.diff(qdd, axis=0)) <= limits.jerk * dt_s * (1 + rtol) + 1e-12)


def recording(backend_class: type[B]) -> type[B]:
    """A subclass of ``backend_class`` that keeps every command it accepted in ``.sent``."""

    class Recording(backend_class):  # type: ignore[valid-type,misc]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.sent: list[JointCommand] = []

        def send(self, command: JointCommand) -> None:
            super().send(command)
            self.sent.append(command)

    Recording.__name__ = Recording.__qualname__ = f"Recording{backend_class.__name__}"
    return Recording


def wait_for(predicate: Callable[[], bool], timeout_s: float = 3.0, what: str = "condition") -> None:
    """Poll ``predicate`` every 0.5 ms until it holds; an AssertionError after ``timeout_s`` [s]."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.0005)
