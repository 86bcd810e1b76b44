"""The clearance layer: a policy's joint increment projected onto the clearance rows of its own observation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ippo_ctrl.exceptions import ConfigurationError, DataFileError, UnknownNameError
from ippo_ctrl.policy.clearance import ClearanceLayer, StepProjection
from ippo_ctrl.policy.features import observation_size
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.training.envs import UR5eReachEnv, UR5eReachObstacles
from tests.policy_helpers import write_random_policy

CLEARANCE = 0.03
KWARGS = {
    "mode": "kinematic",
    "obstacle_features": "gradient",
    "projection_m": CLEARANCE,
    "projection_rows": "observation",
}


def _env() -> UR5eReachObstacles:
    return UR5eReachObstacles(**KWARGS)


def test_the_rows_are_the_observations_distances_and_gradients() -> None:
    env = _env()
    obs, _ = env.reset(seed=3)
    layer = env.clearance_layer
    assert isinstance(layer, ClearanceLayer)
    obs64 = env._obs64
    start = observation_size(0)
    d = obs64[start : start + 3]
    grad = obs64[start + 3 : start + 21].reshape(3, 6)
    g, h = layer.rows(obs64)
    near = d < CLEARANCE + layer.reach_m
    m = int(near.sum())
    assert np.array_equal(h[:m], d[near] - CLEARANCE) and np.array_equal(g[:m], -grad[near])
    # Then the table and self pairs' rows at the observation's joint positions, as the env's pair projection
    # computes them for an obstacle-free scene.
    structure = StepProjection(env.robot, CollisionModel(env.robot), CLEARANCE)
    g_structure, h_structure = structure.rows(obs64[:6])
    assert h_structure.size > 0 and g.shape == (m + h_structure.size, 6)
    assert np.allclose(g[m:], g_structure) and np.allclose(h[m:], h_structure)
    # The observation's gradient is the obstacle distance's: a small step changes d by about grad @ x.
    q = env.q
    x = np.random.default_rng(0).normal(0.0, 1e-3, 6)
    assert env._collision.obstacle_distances(q + x) == pytest.approx(d + grad @ x, abs=2e-5)
    assert np.allclose(obs, obs64.astype(np.float32))


def test_random_actions_keep_the_rows_and_clear_ones_pass_unchanged() -> None:
    env = _env()
    layer = env.clearance_layer
    assert layer is not None
    rng = np.random.default_rng(1)
    changed = 0
    for episode in range(6):
        env.reset(seed=episode)
        for _ in range(40):
            obs = env._obs64.copy()
            action = rng.uniform(-1.0, 1.0, 6)
            out = layer.apply(obs, action)
            g, h = layer.rows(obs)
            q = obs[:6]
            x = np.clip(q + layer.max_delta_rad * out, layer.lower, layer.upper) - q
            if out is action:  # untouched: the request already keeps every row
                assert np.all(g @ x <= h + 1e-9)
            else:
                changed += 1
                assert np.all(g @ x <= h + 1e-6)  # the projected increment keeps them
                assert np.all(np.abs(out) <= 1.0 + 1e-9)
            env.step(out)
    assert changed > 0  # the scenes do bring obstacles close enough for the layer to act


def test_far_obstacles_give_no_rows() -> None:
    layer = ClearanceLayer(CLEARANCE, 0.05, (-6.0,) * 6, (6.0,) * 6, n_obstacles=3)
    obs = np.zeros(observation_size(3, "gradient"))
    obs[16:19] = [0.5, 0.9, 1.2]  # beyond clearance + reach
    obs[19:] = 1.0
    g, h = layer.rows(obs)
    assert g.shape == (0, 6) and h.shape == (0,)
    action = np.full(6, 0.5)
    assert layer.apply(obs, action) is action


def test_the_layer_round_trips_through_json() -> None:
    limits = tuple(np.arange(1.0, 7.0))
    layer = ClearanceLayer(0.04, 0.05, tuple(-v for v in limits), limits, 3, reach_m=0.15, robot="ur5e_2f140")
    assert ClearanceLayer.from_dict(json.loads(json.dumps(layer.to_dict()))) == layer


def test_a_policy_with_a_layer_applies_it(tmp_path: Path) -> None:
    env = _env()
    layer = env.clearance_layer
    assert layer is not None
    folder = write_random_policy(
        tmp_path / "p", observation_size=observation_size(3, "gradient"), scale=3.0, env_kwargs=KWARGS
    )
    meta = json.loads((folder / "config.json").read_text())
    meta["clearance_layer"] = layer.to_dict()
    (folder / "config.json").write_text(json.dumps(meta))
    policy = Policy.load(folder)
    assert policy.clearance_layer == layer
    differed = 0
    for episode in range(4):
        env.reset(seed=episode)
        for _ in range(30):
            obs = env._obs64.copy()
            network = policy.act_network(obs)
            action = policy.act(obs)
            assert action == pytest.approx(layer.apply(obs, network), abs=1e-9)
            assert policy.act_reference(obs) == pytest.approx(action, abs=1e-4)
            differed += not np.allclose(action, network)
            env.step(action)
    assert differed > 0
    assert policy.clearance_layer == layer  # act_network leaves the layer in place


def test_a_malformed_layer_is_refused(tmp_path: Path) -> None:
    folder = write_random_policy(tmp_path / "p", observation_size=observation_size(3, "gradient"))
    meta = json.loads((folder / "config.json").read_text())
    meta["clearance_layer"] = {"clearance_m": 0.03}
    (folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(DataFileError, match="clearance_layer"):
        Policy.load(folder)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"obstacle_features": "distance"},
        {"obstacle_features": "gradient", "action_mode": "absolute"},
    ],
)
def test_observation_rows_need_gradient_features_and_delta_actions(kwargs: dict[str, str]) -> None:
    with pytest.raises(ConfigurationError, match="projection_rows"):
        UR5eReachObstacles(mode="kinematic", projection_m=CLEARANCE, projection_rows="observation", **kwargs)


def test_unknown_projection_rows_are_refused() -> None:
    with pytest.raises(UnknownNameError, match="projection_rows"):
        UR5eReachObstacles(mode="kinematic", projection_rows="nearest")


def test_without_obstacles_the_layer_keeps_the_table_and_self_rows() -> None:
    env = UR5eReachEnv(mode="kinematic", projection_m=0.01, projection_rows="observation")
    layer = env.clearance_layer
    assert layer is not None and layer.n_obstacles == 0
    structure = StepProjection(env.robot, CollisionModel(env.robot), 0.01)
    changed = 0
    env.reset(seed=4)
    action = np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0])  # shoulder and elbow at full speed: down into the table
    for _ in range(40):
        obs = env._obs64.copy()
        g, h = layer.rows(obs)
        g_structure, h_structure = structure.rows(obs[:6])
        assert np.allclose(g, g_structure) and np.allclose(h, h_structure)
        out = layer.apply(obs, action)
        changed += out is not action
        _, _, _, _, info = env.step(out)
        assert not info["collision"]
    assert changed > 0
