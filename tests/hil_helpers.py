"""Shared by the tests that run the hil/ rigs."""

from __future__ import annotations

import random
import socket
import time
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import pytest

from ippo_ctrl.control.controller import Controller, ControllerConfig, JointCommand
from ippo_ctrl.hardware import Backend
from ippo_ctrl.robot.model import JointLimits
from ippo_ctrl.scene.sampling import Scene
from ippo_ctrl.sim.closed_loop import scene_for_seed

B = TypeVar("B", bound=Backend)

#: The pretrained policy behind the closed-loop hardware tests (hybrid mode).
LOOP_POLICY = "ur5e_reach_obstacles"
#: The closed-loop hardware tests' scene: the arm slides along an obstacle at the 20 mm clearance, the filter
#: active (as in test_closed_loop).
LOOP_SEED = 1008
#: The cycle at which the fault tests strike: 0.3 s into the reach, the arm moving at ~0.8 rad/s.
FAULT_CYCLE = 150

#: The ports ur-rtde 1.6.5 dials, fixed: RTDE, dashboard, script upload (the control interface needs all three).
UR_RTDE_PORTS = (30004, 29999, 30003)


def hybrid_controller() -> Controller:
    """The hybrid controller on :data:`LOOP_POLICY`, warmed up: its first warm-up (~0.3 s of compiling and
    loading kernels) would otherwise compete for the cores with a simulator that must keep 500 Hz."""
    controller = Controller.from_pretrained(LOOP_POLICY, config=ControllerConfig(mode="hybrid"))
    controller.warm_up()
    return controller


def scene_on(controller: Controller, seed: int = LOOP_SEED) -> Scene:
    """The seeded closed-loop scene ``seed``, its target and obstacles set on ``controller``."""
    scene = scene_for_seed(seed, controller.robot)
    controller.set_target(scene.target)
    controller.set_obstacles(scene.obstacles)
    return scene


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


def wait_for(
    predicate: Callable[[], bool],
    timeout_s: float = 3.0,
    what: str = "condition",
    details: Callable[[], object] | None = None,
) -> None:
    """Poll ``predicate`` every 0.5 ms until it holds; an AssertionError after ``timeout_s`` [s], with what
    ``details()`` returns at that moment when given."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            extra = "" if details is None else f" ({details()})"
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}{extra}")
        time.sleep(0.0005)
