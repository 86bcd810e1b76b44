"""Property tests: whatever the policy outputs and wherever the obstacles are (or move), what leaves
``Controller.step`` never breaks a joint limit (position, velocity, acceleration, jerk) nor a clearance.

The clearance oracle is independent of the filter: obstacle and table distances from the point-segment
formula on the capsules placed by forward kinematics, self-collision from a fresh ``CollisionModel``.

Each example runs 500 control cycles. CI runs 20 examples (1e4 cycles); the acceptance run of 1e5 cycles is

    IPPO_CTRL_PROPERTY_EXAMPLES=200 pytest tests/test_controller_properties.py
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from ippo_ctrl.control.controller import Controller, ControllerConfig, RobotState
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Sphere
from tests.policy_helpers import ScriptedPolicy

DT = 0.002
ROBOT = RobotModel.from_name("ur5e")
LIM = ROBOT.limits
Q0 = np.array(START_Q)
RTOL = 1e-9
#: Linearisation slack of the clearance check [m] (the rows are first order in dt).
CLEARANCE_TOL = 1e-5


def point_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def capsule_segments(q: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    out = []
    for cap in ROBOT.capsules:
        pose = ROBOT.frame_pose(q, cap.link)
        a = pose[:3, :3] @ np.array(cap.a) + pose[:3, 3]
        b = pose[:3, :3] @ np.array(cap.b) + pose[:3, 3]
        out.append((cap.link, a, b, cap.radius))
    return out


class Oracle:
    """Clearances computed without the filter's machinery."""

    def __init__(self) -> None:
        self.self_model = CollisionModel(RobotModel.from_name("ur5e"), [], table=None, self_collision=True)

    def clearances(self, q: np.ndarray, obstacles: list[Sphere]) -> tuple[float, float, float]:
        segs = capsule_segments(q)
        obstacle = min(
            (point_segment(o.center, a, b) - r - o.radius for o in obstacles for _, a, b, r in segs), default=np.inf
        )
        table = min(min(a[2], b[2]) - r for link, a, b, r in segs if link not in ("base_link", "shoulder_link"))
        return obstacle, table, self.self_model.min_distance(q)


ORACLE = Oracle()


def check_command(cmd, prev_qdd: np.ndarray, obstacles: list[Sphere], controller: Controller) -> None:
    q, qd, qdd = cmd.q, cmd.qd, cmd.qdd
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))
    assert np.all(q >= LIM.lower) and np.all(q <= LIM.upper)
    assert np.all(np.abs(qd) <= LIM.velocity * (1 + RTOL)), qd
    assert np.all(np.abs(qdd) <= LIM.acceleration * (1 + RTOL)), qdd
    assert np.all(np.abs(qdd - prev_qdd) <= LIM.jerk * DT * (1 + RTOL) + 1e-12), (qdd - prev_qdd) / DT
    s = controller.config.safety
    d_obs, d_table, d_self = ORACLE.clearances(q, obstacles)
    assert d_obs >= s.obstacle_clearance_m - CLEARANCE_TOL, (d_obs, cmd.status, cmd.diagnostics)
    assert d_table >= s.table_clearance_m - CLEARANCE_TOL, (d_table, cmd.status, cmd.diagnostics)
    assert d_self >= s.self_clearance_m - CLEARANCE_TOL, (d_self, cmd.status, cmd.diagnostics)


def scene(rng: np.random.Generator, moving: bool) -> tuple[np.ndarray, list[Sphere]]:
    """A target and three obstacles: one on the straight path from the TCP to the target."""
    tcp = ROBOT.tcp_position(Q0)
    target = tcp + rng.uniform([-0.3, -0.2, -0.25], [0.3, 0.2, 0.2])
    target[2] = max(target[2], 0.1)
    on_path = tcp + rng.uniform(0.35, 0.65) * (target - tcp)
    centres = [on_path, *(tcp + rng.uniform(-0.35, 0.35, 3) for _ in range(2))]
    obstacles = []
    for c in centres:
        c[2] = max(c[2], 0.06)
        velocity = np.zeros(3)
        if moving:  # toward the arm's TCP at up to 0.5 m/s
            toward = tcp - c
            velocity = rng.uniform(0.1, 0.5) * toward / max(np.linalg.norm(toward), 1e-9)
        obstacles.append(Sphere(c, float(rng.uniform(0.02, 0.05)), velocity))
    d_obs, _, _ = ORACLE.clearances(Q0, obstacles)
    if d_obs < 0.08 or any(np.linalg.norm(target - o.center) - o.radius < 0.05 for o in obstacles):
        obstacles = [o for o in obstacles if ORACLE.clearances(Q0, [o])[0] >= 0.08]
    return target, obstacles


def action(rng: np.random.Generator, kind: str) -> np.ndarray:
    if kind == "random":
        return rng.uniform(-1, 1, 6)
    if kind == "extreme":
        return rng.choice([-1e6, -1.0, 1.0, 1e6], size=6)
    if kind == "nan" and rng.random() < 0.1:
        return np.where(rng.random(6) < 0.5, np.nan, 1.0)
    return rng.uniform(-1, 1, 6)


class SeekingPolicy(ScriptedPolicy):
    """Adversarial: with a ``goal`` set, drives the TCP straight into it at full speed (saturated deltas)."""

    goal: np.ndarray | None = None

    def act(self, obs: object) -> np.ndarray:
        if self.goal is None:
            return super().act(obs)
        q = np.asarray(obs, dtype=float)[:6]
        J = ROBOT.frame_jacobian(q, ROBOT.tcp_frame)[:3]
        err = self.goal - ROBOT.tcp_position(q)
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), err)
        return np.clip(dq / max(np.max(np.abs(dq)), 1e-9), -1.0, 1.0)


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> SeekingPolicy:
    return SeekingPolicy.make(Path(tmp_path_factory.mktemp("policy")), observation_size=19)


EXAMPLES = int(os.environ.get("IPPO_CTRL_PROPERTY_EXAMPLES", "20"))


@settings(
    max_examples=EXAMPLES, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["random", "extreme", "nan", "seek", "seek"]),
    moving=st.booleans(),
    mode=st.sampled_from(["policy", "hybrid"]),
)
# Found by the 1e5-cycle run: the arm accelerating into a static obstacle made the lead row ask for a faster
# drop in acceleration than the jerk limit allows; the filter used to drop the lead rows and later stop short.
@example(seed=136, kind="seek", moving=True, mode="policy")
def test_commands_never_break_a_limit_or_a_clearance(
    policy: SeekingPolicy, seed: int, kind: str, moving: bool, mode: str
) -> None:

    rng = np.random.default_rng(seed)
    target, obstacles = scene(rng, moving)
    c = Controller(policy, config=ControllerConfig(mode=mode))
    c.set_target(target)
    c.set_obstacles(obstacles)
    # "seek": straight into the obstacle on the path (or, without one, into the table below the TCP).
    policy.goal = None
    if kind == "seek":
        policy.goal = obstacles[0].center.copy() if obstacles else ROBOT.tcp_position(Q0) - np.array([0, 0, 1.0])
    q, qd, prev_qdd = Q0.copy(), np.zeros(6), np.zeros(6)
    tcp0 = ROBOT.tcp_position(Q0)
    for k in range(500):
        if k % c.policy_period == 0:
            policy.next_action = action(rng, kind)
        if moving:  # the obstacles move until they are 0.25 m from where the TCP started, then stay
            obstacles = [
                Sphere(o.center + o.velocity * DT, o.radius, o.velocity)
                if np.linalg.norm(o.center - tcp0) > 0.25
                else Sphere(o.center, o.radius)
                for o in obstacles
            ]
            c.set_obstacles(obstacles)
        cmd = c.step(RobotState(q, qd, k * DT))
        check_command(cmd, prev_qdd, obstacles, c)
        q, qd, prev_qdd = cmd.q, cmd.qd, cmd.qdd
