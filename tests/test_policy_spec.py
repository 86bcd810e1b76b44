"""The policy's observation and action spec: its layout, the Controller's observation and joint target from it,
and the mismatches it catches (another robot or TCP, another observation, another env)."""

from __future__ import annotations

import itertools
import warnings
from pathlib import Path

import numpy as np
import pytest

from ippo_ctrl import Controller, Sphere
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError
from ippo_ctrl.policy.action import ActionSpec
from ippo_ctrl.policy.features import OBSTACLE_FEATURES, Features, observation_names, observation_size
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.policy.spec import ObservationSpec, PolicyMismatchError, PolicySpec
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q
from tests.policy_helpers import ScriptedPolicy

Q0 = np.array(START_Q)
UR5E = RobotModel.from_name("ur5e")
GRIPPER = RobotModel.from_name("ur5e_2f140")


def hand_layout(obs: np.ndarray, n_present: int, slots: int, features: str, far: float) -> np.ndarray:
    """The observation layout spelled out by hand (16 base values, then the slots): the oracle that
    :meth:`ObservationSpec.arrange` must match bit for bit."""
    if slots == 0:
        return obs
    nb = 16
    base, d_obs = obs[:nb], obs[nb : nb + n_present]
    order = np.argsort(d_obs, kind="stable")[:slots]
    d = np.full(slots, far)
    d[: order.shape[0]] = d_obs[order]
    if features == "distance":
        return np.concatenate([base, d])
    geometry = np.zeros((slots, 6))
    if features == "geometry":
        geometry[:, 2] = geometry[:, 5] = far
    geometry[: order.shape[0]] = obs[nb + n_present :].reshape(n_present, 6)[order]
    return np.concatenate([base, d, geometry.ravel()])


def hand_joint_target(q, action, mode, low, high, max_delta, velocity, dt, q_low, q_high) -> np.ndarray:
    """The joint target spelled out by hand, an independent oracle for ``ActionSpec.joint_target``."""
    a = np.minimum(np.maximum(action, low), high)
    if mode == "delta":
        dq = max_delta * a
    else:
        step_limit = velocity * dt
        dq = np.minimum(np.maximum(a - q, -step_limit), step_limit)
    return np.minimum(np.maximum(q + dq, q_low), q_high)


@pytest.mark.parametrize("features", OBSTACLE_FEATURES)
@pytest.mark.parametrize("n", [0, 1, 3])
def test_the_layout_names_every_value_once(features: str, n: int) -> None:
    spec = ObservationSpec(n_obstacles=n, obstacle_features=features)
    assert spec.size == observation_size(n, features) == len(spec.names)
    assert spec.names == observation_names(n, features)
    bounds = list(spec.slots.values())
    assert bounds[0][0] == 0 and bounds[-1][1] == spec.size
    assert all(a[1] == b[0] for a, b in itertools.pairwise(bounds))  # contiguous, in order
    first = {name: spec.names[start] for name, (start, _) in spec.slots.items()}
    assert first["q"] == "q1" and first["tcp"] == "ee_x" and first["target"] == "target_x"
    assert first["error"] == "error" and first["error_xyz"] == "error_x"
    if n:
        assert first["d_obs"] == "d_obs_1"
        extra = {"geometry": ("obstacle_geometry", "obs_1_wx"), "gradient": ("d_obs_gradient", "d_obs_1_dq1")}
        if features in extra:
            assert first[extra[features][0]] == extra[features][1]
    assert len(spec.padding) == (1 if features == "distance" else 7)
    assert PolicySpec(spec, ActionSpec()) == PolicySpec.from_dict(PolicySpec(spec, ActionSpec()).to_dict())


def test_a_stored_layout_must_be_the_one_its_fields_imply() -> None:
    fields = ObservationSpec(n_obstacles=3, obstacle_features="gradient").to_dict()
    for key, wrong in (("size", 19), ("padding", [1.0]), ("names", ["q1"])):
        with pytest.raises(ConfigurationError, match=f"observation spec's {key} must be the one its fields imply"):
            ObservationSpec.from_dict({**fields, key: wrong})
    with pytest.raises(ConfigurationError, match="obstacle_features 'geometry'"):
        ObservationSpec.from_settings({"obstacle_features": "geometry"}, observation_size=20)
    with pytest.raises(ConfigurationError, match="must be 19"):
        ObservationSpec.from_settings({"n_obstacles": 3}, observation_size=37)
    derived = ObservationSpec.from_settings({"robot": "ur5e_2f140", "obstacle_features": "gradient"}, 37)
    assert derived == ObservationSpec("ur5e_2f140", "tcp", 3, "gradient")


@pytest.mark.parametrize("features", OBSTACLE_FEATURES)
@pytest.mark.parametrize("count", [0, 2, 3, 4])
def test_arrange_is_the_hand_written_layout_bit_for_bit(features: str, count: int) -> None:
    rng = np.random.default_rng(count)
    spheres = [Sphere(rng.uniform([0.1, -0.7, 0.2], [0.6, -0.2, 0.6]), 0.03) for _ in range(count)]
    features_of = Features(UR5E, CollisionModel(UR5E, spheres), features)
    for far in (1.0, 0.7):
        spec = ObservationSpec(n_obstacles=3, obstacle_features=features, far_distance_m=far)
        for _ in range(5):
            q = Q0 + rng.uniform(-0.3, 0.3, 6)
            obs = features_of(q, rng.uniform(-0.5, 0.5, 3))
            got = spec.arrange(obs, count)
            assert got.shape == (spec.size,)
            np.testing.assert_array_equal(got, hand_layout(obs, count, 3, features, far))


def test_the_controller_maps_actions_with_the_action_spec_bit_for_bit(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    for mode in ("delta", "absolute"):
        policy = ScriptedPolicy.make(tmp_path / mode, observation_size=16, env_kwargs={"action_mode": mode})
        c = Controller(policy)
        assert c.action_spec == ActionSpec(mode=mode)
        bound = c.action_spec.bound
        for _ in range(200):
            q = rng.uniform(c.limits.lower, c.limits.upper)
            action = rng.uniform(-2 * bound, 2 * bound, 6)
            expected = hand_joint_target(
                q, action, mode, -bound, bound, 0.1, UR5E.limits.velocity, 0.05, c.q_low, c.q_high
            )
            np.testing.assert_array_equal(c._joint_target(q, action), expected)


def test_a_shape_mismatch_names_the_policys_observation_and_its_env() -> None:
    policy = Policy.from_pretrained("ur5e_reach_obstacles")
    with pytest.raises(PolicyMismatchError) as err:
        policy.act(np.zeros(19))
    message = str(err.value)
    assert message.startswith("observation must have shape (37,). Got: (19,): this policy reads 37 values")
    assert "robot 'ur5e_2f140' (TCP 'tcp'), 3 obstacle slots ('gradient')" in message
    assert "policy.make_env()" in message and "Controller.from_pretrained(name)" in message
    assert isinstance(err.value, InvalidInputError) and isinstance(err.value, ConfigurationError)
    with pytest.raises(InvalidInputError, match="observation must be finite"):
        policy.act(np.full(37, np.nan))


def test_a_first_observation_from_another_tcp_is_refused() -> None:
    """The issue's silent case: ``ur5e_reach`` (trained with the 2F-140's TCP) given the observations of the
    default env, whose robot is ``ur5e`` (TCP at the flange, 0.2 m away)."""
    target = np.array([0.4, 0.2, 0.3])
    flange = Features(UR5E)(Q0, target)
    with pytest.raises(PolicyMismatchError, match=r"200\.0 mm from the policy's .* comes from robot 'ur5e'"):
        Policy.from_pretrained("ur5e_reach").act(flange)
    policy = Policy.from_pretrained("ur5e_reach")
    policy.act(Features(GRIPPER)(Q0, target))  # its own TCP: checked once, then never again
    policy.act(flange)
    synthetic = Policy.from_pretrained("ur5e_reach")
    synthetic.act(np.zeros(16))  # no shipped robot's TCP: act lets it pass, the strict check does not
    with pytest.raises(PolicyMismatchError, match="comes from another robot or TCP"):
        synthetic.check_observation(np.zeros(16))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        synthetic.check_observation(flange, allow_mismatch=True)
    assert len(caught) == 1 and "comes from robot 'ur5e'" in str(caught[0].message)


def test_the_controller_refuses_another_robot_unless_allowed() -> None:
    with pytest.raises(PolicyMismatchError) as err:
        Controller.from_pretrained("ur5e_reach", robot=UR5E)
    message = str(err.value)
    assert "robot 'ur5e' (the policy's: 'ur5e_2f140'); TCP frame 'tool0' (the policy's: 'tcp')" in message
    assert "Controller(policy) or Controller.from_pretrained(name) (robot=None)" in message
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        c = Controller.from_pretrained("ur5e_reach", robot=RobotModel.from_name("ur5e"), allow_mismatch=True)
    assert len(caught) == 2  # the robot's name and TCP, and the observation's TCP position
    c.set_target(UR5E.tcp_position(Q0) + np.array([0.1, 0.0, 0.0]))
    from ippo_ctrl.control import RobotState

    cmd = c.step(RobotState(Q0, np.zeros(6), 0.0))
    assert cmd.status == "ok" and cmd.diagnostics.policy_queried
    assert Controller.from_pretrained("ur5e_reach").robot.tcp_frame == "tcp"


def test_the_controller_pads_with_the_specs_distance_unless_configured(tmp_path: Path) -> None:
    from ippo_ctrl.control import ControllerConfig

    policy = ScriptedPolicy.make(tmp_path / "p", observation_size=19)
    assert Controller(policy).observation_spec.far_distance_m == 1.0
    c = Controller(policy, config=ControllerConfig(far_distance_m=0.6))
    assert c.observation_spec == ObservationSpec(n_obstacles=3, far_distance_m=0.6)
    obs = c._observation(Q0, UR5E.tcp_position(Q0))
    np.testing.assert_array_equal(obs[16:19], [0.6, 0.6, 0.6])


def test_make_env_rebuilds_the_training_env_and_refuses_another() -> None:
    from ippo_ctrl.training.envs.policy_env import check_env, env_spec

    policy = Policy.from_pretrained("ur5e_reach")
    env = policy.make_env(mode="kinematic")
    try:
        assert env_spec(env) == policy.spec
        assert env.unwrapped.config.focus_targets == 0.0  # a training-only setting, off as in evaluation
        obs, _ = env.reset(seed=1)
        assert policy.act(np.asarray(obs, dtype=np.float64)).shape == (6,)
    finally:
        env.close()
    with pytest.raises(PolicyMismatchError, match=r"env ippo_ctrl/UR5eReach-v0 differs .* robot 'ur5e' \(the policy's"):
        policy.make_env(mode="kinematic", robot="ur5e")
    import gymnasium as gym

    default = gym.make("ippo_ctrl/UR5eReachObstacles-v0", mode="kinematic")  # 19 values, robot ur5e
    try:
        obstacles = Policy.from_pretrained("ur5e_reach_obstacles")
        with pytest.raises(PolicyMismatchError) as err:
            check_env(obstacles, default, "ippo_ctrl/UR5eReachObstacles-v0")
        assert "robot 'ur5e' (the policy's: 'ur5e_2f140')" in str(err.value)
        assert "obstacle_features 'distance' (the policy's: 'gradient')" in str(err.value)
        with pytest.warns(UserWarning, match="allowed: allow_mismatch=True"), pytest.raises(PolicyMismatchError):
            check_env(obstacles, default, "ippo_ctrl/UR5eReachObstacles-v0", allow_mismatch=True)  # 19 != 37
    finally:
        default.close()
