"""Shared by the tests that run the hil/ rigs."""

from __future__ import annotations

import random
import socket
import time
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import pytest

from ippo_ctrl.control import Controller, ControllerConfig, JointCommand
from ippo_ctrl.hardware import Backend
from ippo_ctrl.robot.model import JointLimits, RobotModel
from ippo_ctrl.safety import SafetyConfig
from ippo_ctrl.scene.sampling import Scene
from ippo_ctrl.sim.closed_loop import scene_for_seed
from ippo_ctrl.training.rl.evaluate import VALIDATION_SEED_BASE
from tests.clearance_oracle import ClearanceOracle

B = TypeVar("B", bound=Backend)

#: The pretrained policy behind the closed-loop hardware tests (hybrid mode).
LOOP_POLICY = "ur5e_reach_obstacles"
#: The scenes every backend's closed loop reaches (validation seeds, never the evaluation protocol's), and
#: whether the safety filter is at work on the way (more than 100 limited cycles): 151 and 121 slide along an
#: obstacle about 1 mm outside the 20 mm clearance, 9 passes one 1.5 mm outside it, 2 slides along the table 1 mm
#: outside its 10 mm clearance, 0 has a free path.
LOOP_SEEDS = {
    VALIDATION_SEED_BASE + 151: True,
    VALIDATION_SEED_BASE + 121: True,
    VALIDATION_SEED_BASE + 9: False,
    VALIDATION_SEED_BASE + 2: True,
    VALIDATION_SEED_BASE + 0: False,
}
#: The fault tests' scene: the arm slides along an obstacle at the 20 mm clearance, moving at ~0.8 rad/s at
#: :data:`FAULT_CYCLE` (a training-range seed).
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
    cannot change their ports, see :data:`UR_RTDE_PORTS`); fails the test when none is found (a machine that
    cannot give a test a loopback port is broken, not a reason to skip it)."""
    wanted = ports or (30004,)
    rng = random.Random()
    for _ in range(50):
        host = f"127.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}.{rng.randrange(2, 255)}"
        if all(_port_free(host, port) for port in wanted):
            return host
    pytest.fail(f"no loopback address with ports {wanted} free")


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


def clearance_margins(
    robot: RobotModel, qs: Sequence[np.ndarray], obstacles: Sequence[object], safety: SafetyConfig
) -> dict[str, float]:
    """Per kind (obstacle, table, self), the smallest clearance over the arm positions ``qs`` less the kind's own
    configured clearance [m]: the tests' clearance oracle on the capsules, not the controller's own report."""
    oracle = ClearanceOracle(robot.urdf_path.stem)
    worst = np.min([oracle.clearances(q, obstacles) for q in qs], axis=0)  # type: ignore[arg-type]
    need = np.array([safety.obstacle_clearance_m, safety.table_clearance_m, safety.self_clearance_m])
    return dict(zip(("obstacle", "table", "self"), (worst - need).tolist(), strict=True))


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
