"""Controller: configuration errors raise, runtime problems stop with a reason, and the happy paths."""

from __future__ import annotations

import weakref
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import ippo_ctrl
from ippo_ctrl.control import Controller, ControllerConfig, JointCommand, RobotState
from ippo_ctrl.control.smoothing import Smoother
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError, UnknownNameError
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import MotionState, SafetyConfig
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.scene.shapes import Sphere
from ippo_ctrl.sim.closed_loop import scene_for_seed
from ippo_ctrl.training.rl.evaluate import VALIDATION_SEED_BASE
from tests.hil_helpers import clearance_margins, scene_on
from tests.motion_oracle import Sample, assert_one_motion
from tests.policy_helpers import ScriptedPolicy, random_policy

Q0 = np.array(START_Q)
ROBOT = RobotModel.from_name("ur5e")
TCP0 = ROBOT.tcp_position(Q0)


class ReachingPolicy(ScriptedPolicy):
    """A stand-in for a trained policy: a damped least-squares step toward the target, as a delta action."""

    #: Where the policy aims, relative to the target [m] (zero: at the target itself).
    aim_offset = np.zeros(3)

    def act(self, obs: object) -> np.ndarray:
        o = np.asarray(obs, dtype=float)
        q, err = o[:6], o[13:16] + self.aim_offset
        J = ROBOT.frame_jacobian(q, ROBOT.tcp_frame)[:3]
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), 0.5 * err)
        return np.clip(dq / 0.1, -1.0, 1.0)


class ShortReachingPolicy(ReachingPolicy):
    """A policy that stops short: it reaches for a point 30 mm above the target (inside the hybrid radius)."""

    aim_offset = np.array([0.0, 0.0, 0.03])


#: Each controller's clock [s]: its states' timestamps go on from one ``run`` to the next.
_CLOCK: weakref.WeakKeyDictionary[Controller, float] = weakref.WeakKeyDictionary()


def run(controller: Controller, steps: int, q: np.ndarray = Q0) -> list[JointCommand]:
    qd = np.zeros(6)
    out = []
    t = _CLOCK.get(controller, 0.0)
    for _ in range(steps):
        cmd = controller.step(RobotState(q, qd, t))
        out.append(cmd)
        q, qd = cmd.q, cmd.qd
        t += 0.002
    _CLOCK[controller] = t
    return out


@pytest.fixture
def scripted(tmp_path: Path) -> ScriptedPolicy:
    return ScriptedPolicy.make(tmp_path / "p", observation_size=19)


def test_public_names_are_exported() -> None:
    assert ippo_ctrl.Controller is Controller
    assert ippo_ctrl.RobotState is RobotState and ippo_ctrl.JointCommand is JointCommand


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"mode": "ik"}, "ControllerConfig.mode must be one of policy, hybrid, model, shield. Got: 'ik'"),
        ({"control_rate_hz": -1.0}, "ControllerConfig.control_rate_hz must be a finite number in (0.0, inf]"),
        ({"velocity_scale": 1.5}, "ControllerConfig.velocity_scale must be a finite number in (0.0, 1.0]"),
        ({"control_rate_hz": 1000.0}, "ControllerConfig.safety.dt_s must be 1 / control_rate_hz = 0.001 s"),
        ({"safety": "strict"}, "ControllerConfig.safety must be a SafetyConfig"),
        ({"tracking_tolerance_rad": float("nan")}, "ControllerConfig.tracking_tolerance_rad must be a finite"),
    ],
)
def test_config_validation(changes: dict, message: str) -> None:
    with pytest.raises(ConfigurationError) as err:
        ControllerConfig(**changes)
    assert message in str(err.value)


def test_config_errors_at_construction(tmp_path: Path) -> None:
    policy = random_policy(tmp_path / "p", env_kwargs={"dt_s": 0.007})
    with pytest.raises(ConfigurationError, match="must be a whole number"):
        Controller(policy)
    ok = Controller(random_policy(tmp_path / "q"), config=ControllerConfig(safety=SafetyConfig(solver="osqp")))
    assert ok.policy_period == 25  # 500 Hz / 20 Hz
    with pytest.raises(UnknownNameError, match="unknown policy 'nope'"):
        Controller.from_pretrained("nope")


def test_first_step_needs_a_valid_state(scripted: ScriptedPolicy) -> None:
    c = Controller(scripted)
    c.set_target(TCP0)
    with pytest.raises(InvalidInputError, match="the first state must be valid"):
        c.step(RobotState(np.full(6, np.nan), np.zeros(6)))
    with pytest.raises(InvalidInputError, match=r"target must have shape \(3,\)"):
        c.set_target([1.0, 2.0])


def _moving(c: Controller, steps: int = 60) -> list[JointCommand]:
    c.set_target(TCP0 + np.array([0.1, 0.0, 0.0]))
    return run(c, steps)


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (lambda q: RobotState(np.full(6, np.nan), np.zeros(6)), "bad state: state.q must be finite"),
        (lambda q: RobotState(q[:5], np.zeros(6)), "bad state: state.q must have shape (6,)"),
        (lambda q: RobotState(q + 0.2, np.zeros(6)), "state is 0.2 rad from the last command"),
    ],
)
def test_bad_state_stops_with_a_reason(scripted: ScriptedPolicy, bad, reason: str) -> None:
    scripted.next_action = np.full(6, 0.5)
    c = Controller(scripted)
    last = _moving(c)[-1]
    assert last.status == "ok" and np.any(np.abs(last.qd) > 0.05)
    cmd = c.step(bad(last.q))
    assert cmd.status == "stopping" and reason in cmd.diagnostics.reason
    # The stop continues, jerk-limited, to rest, and stays there.
    cmds = [cmd]
    for _ in range(400):
        cmds.append(c.step(RobotState(cmds[-1].q, cmds[-1].qd)))
    assert cmds[-1].status == "stopped" and np.all(cmds[-1].qd == 0)
    qdd = np.array([last.qdd] + [m.qdd for m in cmds])
    assert np.all(np.abs(np.diff(qdd, axis=0)) <= ROBOT.limits.jerk * 0.002 * (1 + 1e-9))
    c.resume()
    assert c.stop_reason == ""


def test_a_servo_may_trail_the_command_by_its_lag_times_the_speed(scripted: ScriptedPolicy) -> None:
    """The measured state may trail a moving command by ``tracking_tolerance_rad + tracking_lag_s |qd|`` per
    joint (a servo's lag), no more; at rest the bare tolerance applies."""
    scripted.next_action = np.full(6, 0.5)
    config = ControllerConfig(tracking_tolerance_rad=0.05, tracking_lag_s=0.1)
    c = Controller(scripted, config=config)
    last = _moving(c)[-1]
    allowed = 0.05 + 0.1 * np.abs(last.qd)
    assert last.status == "ok" and np.max(allowed) > 0.05 + 0.01
    trailing = last.q - 0.95 * allowed * np.sign(last.qd)  # behind the command on every joint, within reach
    cmd = c.step(RobotState(trailing, last.qd, 60 * 0.002))
    assert cmd.status in ("ok", "limited"), cmd.diagnostics.reason
    j = int(np.argmax(np.abs(cmd.qd)))
    beyond = cmd.q.copy()
    beyond[j] -= (0.05 + 0.1 * abs(cmd.qd[j]) + 0.005) * np.sign(cmd.qd[j])
    out = c.step(RobotState(beyond, cmd.qd, 61 * 0.002))
    assert out.status == "stopping" and f"from the last command on joint {j}" in out.diagnostics.reason
    rest = Controller(scripted, config=config)
    rest.set_target(TCP0)
    first = rest.step(RobotState(Q0, np.zeros(6), 0.0))
    assert np.max(np.abs(first.qd)) < 1e-3  # (nearly) at rest: the bare tolerance
    assert rest.step(RobotState(first.q + 0.06, np.zeros(6), 0.002)).status == "stopping"


def test_policy_nan_output_stops(scripted: ScriptedPolicy) -> None:
    c = Controller(scripted)
    scripted.next_action = np.full(6, 0.3)
    _moving(c, 30)
    scripted.next_action = np.array([np.nan, 0, 0, 0, 0, 0])
    cmds = run(c, 30, q=c._cmd.q)
    assert any(cmd.status == "stopping" and "policy output is not finite" in cmd.diagnostics.reason for cmd in cmds)


def test_no_target_stops(scripted: ScriptedPolicy) -> None:
    """A controller stepped before any set_target is the caller's mistake: a latched stop with the remedy."""
    c = Controller(scripted)
    cmd = c.step(RobotState(Q0, np.zeros(6)))
    assert cmd.status == "stopped" and "no target: call set_target" in cmd.diagnostics.reason
    c.set_target(TCP0 + np.array([0.1, 0.0, 0.0]))
    assert c.step(RobotState(Q0, np.zeros(6))).status == "stopped"  # latched
    c.resume()
    assert c.step(RobotState(Q0, np.zeros(6))).status == "ok"


def test_target_inside_an_obstacle_pauses(scripted: ScriptedPolicy) -> None:
    c = Controller(scripted)
    target = TCP0 + np.array([0.2, 0.0, 0.0])
    c.set_target(target)
    c.set_obstacles([Sphere(target + np.array([0.0, 0.0, 0.01]), 0.025)])
    cmd = c.step(RobotState(Q0, np.zeros(6)))
    assert cmd.status == "paused" and "target is" in cmd.diagnostics.reason and "obstacle 0" in cmd.diagnostics.reason


def test_obstacle_inside_the_margin_pauses(scripted: ScriptedPolicy) -> None:
    c = Controller(scripted)
    c.set_target(TCP0 + np.array([0.2, 0.0, 0.0]))
    pose = ROBOT.tcp_pose(Q0)
    c.set_obstacles([Sphere(pose[:3, 3] + 0.03 * pose[:3, 2], 0.025)])
    cmd = c.step(RobotState(Q0, np.zeros(6)))
    assert cmd.status == "paused" and "inside the clearance" in cmd.diagnostics.reason


def test_minimally_invasive_without_active_constraints(tmp_path: Path) -> None:
    """With nothing active the command is exactly the Ruckig step toward the policy's joint target: its delta
    action from the joint positions it observed (the env's mapping)."""
    policy = RecordingPolicy.make(tmp_path / "r")
    rng = np.random.default_rng(3)
    policy.next_actions = iter(rng.uniform(-0.3, 0.3, (20, 6)))
    c = Controller(policy)
    c.set_target(TCP0 + np.array([0.1, 0.0, 0.0]))
    smoother = Smoother(c.limits, 0.002)
    state = MotionState(Q0.copy(), np.zeros(6), np.zeros(6))
    target = None
    for _ in range(200):
        cmd = c.step(RobotState(state.q, state.qd))
        if cmd.diagnostics.policy_queried:
            target = policy.seen[-1][:6] + 0.1 * policy.answers[-1]
        expected = smoother.step(state, target)
        assert cmd.status == "ok", cmd.diagnostics
        np.testing.assert_allclose(cmd.q, expected.q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cmd.qd, expected.qd, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cmd.qdd, expected.qdd, rtol=0, atol=1e-9)
        state = expected
    # 8 queries took effect (cycles 0, 25, ..., 175), the 9th, under way, takes effect in cycle 200.
    assert len(policy.answers) == 9 and not np.array_equal(policy.seen[1][:6], policy.seen[2][:6])


def test_absolute_actions_approach_at_the_speed_limit(tmp_path: Path) -> None:
    policy = ScriptedPolicy.make(tmp_path / "abs", observation_size=16, env_kwargs={"action_mode": "absolute"})
    c = Controller(policy)
    c.set_target(TCP0)
    policy.next_action = Q0 + 3.0
    target = c._joint_target(Q0, policy.next_action)
    np.testing.assert_allclose(target, Q0 + ROBOT.limits.velocity * 0.05)


def test_obstacle_on_the_path_is_respected(tmp_path: Path) -> None:
    """A sphere on the straight way to the target: the reaching policy runs into it, the filter holds the arm at
    the obstacle clearance (20 mm), which the oracle measures at every command, each kind of clearance against
    its own; the arm is held (not stopped), and every cycle is one motion with the last."""
    policy = ReachingPolicy.make(tmp_path / "r", observation_size=19)
    c = Controller(policy)
    target = TCP0 + np.array([0.3, 0.0, 0.0])
    c.set_target(target)
    obstacle = Sphere(TCP0 + np.array([0.15, 0.0, 0.0]), 0.03)
    c.set_obstacles([obstacle])
    assert c.collision.min_distance(Q0) > 0.05
    cmds = run(c, 800)
    margins = clearance_margins(ROBOT, [cmd.q for cmd in cmds], [obstacle], c.config.safety)
    assert min(margins.values()) >= -1e-9, margins
    assert margins["obstacle"] < 2e-3, margins  # held at the obstacle clearance: the row bound
    assert {cmd.status for cmd in cmds} == {"ok", "limited"}
    assert_one_motion(
        [Sample(Q0, np.zeros(6), np.zeros(6)), *(Sample(m.q, m.qd, m.qdd) for m in cmds)], c.limits, 0.002
    )


@pytest.mark.parametrize("offset", [(0.12, -0.08, -0.1), (-0.15, 0.05, 0.1)])
def test_hybrid_mode_reaches_the_target_to_sub_millimetre(tmp_path: Path, offset: tuple[float, ...]) -> None:
    """Closed loop on a kinematic integration (q += qd dt), free scene, with a policy that stops 30 mm short:
    in policy mode the arm ends there; in hybrid mode the task term finishes the reach."""
    target = TCP0 + np.array(offset)
    errors = {}
    for mode in ("policy", "hybrid"):
        policy = ShortReachingPolicy.make(tmp_path / mode, observation_size=16)
        c = Controller(policy, config=ControllerConfig(mode=mode))
        c.set_target(target)
        q, qd = Q0.copy(), np.zeros(6)
        for k in range(3000):
            cmd = c.step(RobotState(q, qd, k * 0.002))
            assert cmd.status in ("ok", "limited"), cmd.diagnostics
            q, qd = q + cmd.qd * 0.002, cmd.qd
        errors[mode] = float(np.linalg.norm(ROBOT.tcp_position(q) - target))
    assert errors["policy"] > 0.02 and errors["hybrid"] < 1e-3, errors


def test_a_stalled_policy_hands_the_reach_to_the_task_term(tmp_path: Path) -> None:
    """Hybrid mode: a policy that never moves the arm, 0.2 m from the target. With the stall detector off the
    arm stays put; with it the task term leads after ``stall_s`` and finishes the reach."""
    offset = np.array([0.12, 0.12, -0.1])
    target, distance = TCP0 + offset, float(np.linalg.norm(offset))
    errors = {}
    for stall_s in (None, 0.5):
        policy = ScriptedPolicy.make(tmp_path / f"p{stall_s}", observation_size=16)  # next_action: zeros
        c = Controller(policy, config=ControllerConfig(mode="hybrid", stall_s=stall_s))
        c.set_target(target)
        cmds = run(c, 2500)
        error = [float(np.linalg.norm(ROBOT.tcp_position(cmd.q) - target)) for cmd in cmds]
        assert error[240] == pytest.approx(distance, abs=1e-9)  # nothing moves in the first 0.5 s
        errors[stall_s] = error[-1]
    assert errors[None] == pytest.approx(distance, abs=1e-9)
    assert errors[0.5] < 1e-3, errors


def test_a_tracked_target_continues_the_reach_and_a_jump_starts_a_new_one(tmp_path: Path) -> None:
    """After the stall hand-over, small target moves keep the task term in the lead; a jump of more than
    ``hybrid_radius_m`` gives the lead back to the (here motionless) policy, so the arm comes to rest."""
    policy = ScriptedPolicy.make(tmp_path / "p", observation_size=16)  # next_action: zeros
    c = Controller(policy, config=ControllerConfig(mode="hybrid", stall_s=0.5))
    target = TCP0 + np.array([0.2, 0.1, -0.1])
    c.set_target(target)
    q, qd = Q0.copy(), np.zeros(6)
    speeds = []
    for k in range(900):
        if k >= 600:  # a target moving at 5 cm/s, updated every cycle
            c.set_target(target + np.array([0.0, 0.0, 1e-4 * (k - 600)]))
        cmd = c.step(RobotState(q, qd, k * 0.002))
        q, qd = cmd.q, cmd.qd
        speeds.append(float(np.max(np.abs(qd))))
    assert max(speeds[:240]) == 0.0 and min(speeds[400:900]) > 0.01  # stalled, then the task term leads
    c.set_target(target + np.array([-0.3, 0.0, 0.0]))  # a jump: a new reach, the policy leads
    for k in range(900, 1100):  # 0.4 s, less than stall_s
        cmd = c.step(RobotState(q, qd, k * 0.002))
        q, qd = cmd.q, cmd.qd
    assert float(np.max(np.abs(qd))) < 1e-9


def test_a_blocked_task_keeps_the_task_with_the_free_joints() -> None:
    """A validation scene (233) where the policy stalls behind an obstacle, and the task term, handed the lead by
    the stall detector, runs into the obstacle with its own joint velocity: projected onto the safe set it
    stops about 26 mm short; with the task in the filter's objective (``task_weight``) the joints the TCP
    position leaves free carry it around, the arm 1 mm outside the obstacle clearance. Ideal robot."""
    errors = {}
    for weight in (0.0, 100.0):
        c = Controller.from_pretrained(
            "ur5e_reach_obstacles", config=ControllerConfig(mode="hybrid", stall_s=1.0, task_weight=weight)
        )
        scene = scene_on(c, VALIDATION_SEED_BASE + 233)
        cmds = run(c, 5000)
        margins = clearance_margins(c.robot, [cmd.q for cmd in cmds], scene.obstacles, c.config.safety)
        assert 0.0 <= margins["obstacle"] < 2e-3 and min(margins.values()) >= 0.0, margins
        errors[weight] = float(np.linalg.norm(c.robot.tcp_position(cmds[-1].q) - scene.target))
    assert errors[0.0] > 5e-3 and errors[100.0] < 1e-4, errors


def test_warm_up_leaves_the_controller_as_it_was(tmp_path: Path) -> None:
    """warm_up compiles the kernels on a scratch scene: the same cycles follow with or without it."""
    policy = Policy.load(Policy.random(19, (16, 16), seed=3).save(tmp_path / "p"))
    runs = []
    for warm in (False, True):
        c = Controller(policy, RobotModel.from_name("ur5e"))
        c.set_target(ROBOT.tcp_position(np.array(START_Q)) + np.array([0.1, 0.0, 0.0]))
        c.set_obstacles([Sphere(ROBOT.tcp_position(np.array(START_Q)) + np.array([0.05, 0.1, 0.0]), 0.03)])
        if warm:
            assert c.warm_up() >= 0.0
            assert len(c.collision.obstacles) == 1 and c.stop_reason == ""
        q, qd, out = np.array(START_Q), np.zeros(6), []
        for k in range(60):
            cmd = c.step(RobotState(q, qd, k * 0.002))
            q, qd = cmd.q, cmd.qd
            out.append(cmd.q)
        runs.append(np.array(out))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_request_stop_brakes_to_rest_with_the_reason(scripted: ScriptedPolicy) -> None:
    c = Controller(scripted, RobotModel.from_name("ur5e"))
    c.set_target(ROBOT.tcp_position(np.array(START_Q)) + np.array([0.2, 0.0, 0.0]))
    scripted.next_action = np.full(6, 1.0)
    q, qd = np.array(START_Q), np.zeros(6)
    for k in range(100):  # moving
        cmd = c.step(RobotState(q, qd, k * 0.002))
        q, qd = cmd.q, cmd.qd
    assert np.max(np.abs(qd)) > 0.1
    c.request_stop("operator pressed stop")
    statuses = []
    for k in range(100, 600):
        cmd = c.step(RobotState(q, qd, k * 0.002))
        q, qd = cmd.q, cmd.qd
        statuses.append(cmd.status)
        assert cmd.diagnostics.reason == "operator pressed stop"
    assert statuses[0] == "stopping" and statuses[-1] == "stopped"
    assert not np.any(qd)


class RecordingPolicy(ScriptedPolicy):
    """Keeps every observation it is given and the action it answered: zero, or the next of ``next_actions``."""

    next_actions: Iterator[np.ndarray] = iter(())

    def act(self, obs: object) -> np.ndarray:
        self.__dict__.setdefault("seen", []).append(np.array(obs, dtype=float))
        self.__dict__.setdefault("answers", []).append(np.array(next(self.next_actions, np.zeros(6)), dtype=float))
        return self.answers[-1]


@pytest.mark.parametrize("count", [2, 4])
def test_geometry_observation_slots(tmp_path: Path, count: int) -> None:
    """A policy trained on ``obstacle_features="geometry"`` sees the nearest obstacles first, each with its
    six geometry values; empty slots hold an obstacle far above."""
    from ippo_ctrl.policy.features import Features
    from ippo_ctrl.robot.collision import CollisionModel

    kwargs = {"env_kwargs": {"obstacle_features": "geometry"}}
    policy = RecordingPolicy.make(tmp_path / "g", observation_size=37, **kwargs)
    controller = Controller(policy, ROBOT)
    target = np.array([0.45, -0.45, 0.35])
    spheres = [Sphere([0.2, -0.5, 0.6]), Sphere([0.5, -0.2, 0.3]), Sphere([0.6, -0.6, 0.5]), Sphere([0.1, -0.7, 0.3])]
    obstacles = spheres[:count]
    controller.set_target(target)
    controller.set_obstacles(obstacles)
    controller.step(RobotState(Q0, np.zeros(6), 0.0))
    seen = policy.seen[0]
    full = Features(ROBOT, CollisionModel(ROBOT, obstacles), "geometry")(Q0, target)
    d = full[16 : 16 + count]
    order = np.argsort(d)[:3]
    np.testing.assert_allclose(seen[:16], full[:16], atol=1e-12)
    geometry = full[16 + count :].reshape(count, 6)
    for slot in range(3):
        if slot < order.shape[0]:
            assert seen[16 + slot] == pytest.approx(d[order[slot]], abs=1e-12)
            np.testing.assert_allclose(seen[19 + 6 * slot : 25 + 6 * slot], geometry[order[slot]], atol=1e-12)
        else:
            far = controller.observation_spec.far_distance_m
            assert seen[16 + slot] == far
            np.testing.assert_array_equal(seen[19 + 6 * slot : 25 + 6 * slot], [0, 0, far, 0, 0, far])
    assert np.all(np.diff(seen[16:19]) >= 0)
    with pytest.raises(ConfigurationError, match="obstacle_features"):
        Controller(ScriptedPolicy.make(tmp_path / "bad", observation_size=20, **kwargs), ROBOT)


def test_a_query_observes_the_command_its_first_stage_starts_from(tmp_path: Path) -> None:
    """A query's observation (computed ``QUERY_STAGES`` cycles before its target takes effect) is the features
    at the command sent then, with the target of the time; a new reach runs its first query whole, at once,
    and a small target move keeps the query under way."""
    from ippo_ctrl.control.controller import QUERY_STAGES
    from ippo_ctrl.policy.features import Features
    from ippo_ctrl.robot.collision import CollisionModel

    policy = RecordingPolicy.make(tmp_path / "r", observation_size=19)
    controller = Controller(policy, ROBOT)
    first, moved = TCP0 + np.array([0.1, 0.0, 0.05]), TCP0 + np.array([0.0, 0.12, 0.0])
    nudged = moved + np.array([0.0, 0.0, 0.01])  # within hybrid_radius_m: the same reach
    obstacles = [Sphere([0.3, -0.6, 0.3]), Sphere([0.6, -0.2, 0.4]), Sphere([0.1, -0.8, 0.5])]
    controller.set_target(first)
    controller.set_obstacles(obstacles)
    features = Features(ROBOT, CollisionModel(ROBOT, obstacles))
    period, lead = controller.policy_period, QUERY_STAGES - 1
    q, qd = Q0.copy(), np.zeros(6)
    sent = [Q0.copy()]  # sent[k]: the last command before cycle k
    for k in range(4 * period + 1):
        if k == 2 * period:
            controller.set_target(moved)  # a new reach: query 2's answer, ready, is dropped
        if k == 4 * period - 1:
            controller.set_target(nudged)  # after query 4's observation: it keeps its target
        cmd = controller.step(RobotState(q, qd, k * 0.002))
        assert cmd.diagnostics.policy_queried == (k % period == 0)
        q, qd = cmd.q, cmd.qd
        sent.append(q.copy())
    # Query 2 ran its stages for the old reach (observed, never used), then whole for the new one.
    starts = [0, period - lead, 2 * period - lead, 2 * period, 3 * period - lead, 4 * period - lead]
    targets = [first, first, first, moved, moved, moved]
    assert len(policy.seen) == len(starts)
    for obs, start, target in zip(policy.seen, starts, targets, strict=True):
        expected = features(sent[start], target)
        expected[16:] = np.sort(expected[16:])  # the controller gives the nearest obstacle first
        np.testing.assert_allclose(obs, expected, atol=1e-12)


def test_a_capsule_tilting_past_level_near_the_table_is_braked_in_time() -> None:
    """A low, far target (validation seed 595 of the obstacle-free task, 0.87 m out and 5 cm up): the gripper
    capsule comes down to the table tilted, its far end lowest, and the table rows (one per capsule end, see
    DEVELOPERS.md, "Table pairs per capsule end") hold it 1 mm outside the clearance while the reach completes,
    without a stop."""
    c = Controller.from_pretrained("ur5e_reach", config=ControllerConfig(mode="hybrid"))
    target = scene_for_seed(VALIDATION_SEED_BASE + 595, c.robot, n_obstacles=0).target
    c.set_target(target)
    cmds = run(c, 4000)
    assert {cmd.status for cmd in cmds} <= {"ok", "limited"}, c.stop_reason
    assert sum("table" in cmd.diagnostics.active for cmd in cmds) > 100  # the table rows at work
    margins = clearance_margins(c.robot, [cmd.q for cmd in cmds], [], c.config.safety)
    assert 0.0 <= margins["table"] < 2e-3 and margins["self"] >= 0.0, margins
    assert float(np.linalg.norm(c.robot.tcp_position(cmds[-1].q) - target)) < 1e-4


def test_gradient_observation_slots(tmp_path: Path) -> None:
    """A policy trained on ``obstacle_features="gradient"``: the nearest obstacles first, each with its six
    distance derivatives; an empty slot is far and does not change."""
    from ippo_ctrl.policy.features import Features
    from ippo_ctrl.robot.collision import CollisionModel

    kwargs = {"env_kwargs": {"obstacle_features": "gradient"}}
    policy = RecordingPolicy.make(tmp_path / "g", observation_size=37, **kwargs)
    controller = Controller(policy, ROBOT)
    target = np.array([0.45, -0.45, 0.35])
    obstacles = [Sphere([0.5, -0.2, 0.3]), Sphere([0.2, -0.5, 0.6])]
    controller.set_target(target)
    controller.set_obstacles(obstacles)
    controller.step(RobotState(Q0, np.zeros(6), 0.0))
    seen = policy.seen[0]
    full = Features(ROBOT, CollisionModel(ROBOT, obstacles), "gradient")(Q0, target)
    order = np.argsort(full[16:18])
    for slot, k in enumerate(order):
        assert seen[16 + slot] == pytest.approx(full[16 + k], abs=1e-12)
        np.testing.assert_allclose(seen[19 + 6 * slot : 25 + 6 * slot], full[18 + 6 * k : 24 + 6 * k], atol=1e-12)
    assert seen[18] == controller.observation_spec.far_distance_m
    np.testing.assert_array_equal(seen[31:37], np.zeros(6))
