"""The paper's samplers: every target and obstacle in its stated region, and seeds reproduce."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ippo_ctrl import ConfigurationError
from ippo_ctrl.robot import RobotModel
from ippo_ctrl.scene.sampling import START_Q, ObstacleRegion, SceneSampler, Workspace

ROBOT = RobotModel.from_name("ur5e")
SAMPLER = SceneSampler(ROBOT, n_obstacles=3)
seeds = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=200, deadline=None)
@given(seed=seeds)
def test_target_lies_in_the_quarter_annulus(seed: int) -> None:
    p = Workspace().sample(np.random.default_rng(seed))
    r = np.linalg.norm(p)
    assert 0.40 <= r <= 0.95
    assert p[1] <= 0.0
    assert p[2] >= 0.05
    assert Workspace().contains(p)


@settings(max_examples=60, deadline=None)
@given(seed=seeds)
def test_obstacles_lie_around_the_target_above_the_table_and_clear_of_the_start_pose(seed: int) -> None:
    scene = SAMPLER.sample(np.random.default_rng(seed))
    region = SAMPLER.region
    assert SAMPLER.workspace.contains(scene.target)
    assert len(scene.obstacles) == 3
    horizontal = np.array([scene.target[0], scene.target[1], 0.0])
    horizontal /= np.linalg.norm(horizontal)
    for obs in scene.obstacles:
        u = obs.center - scene.target
        assert 0.20 <= np.linalg.norm(u) <= 0.60
        assert u @ horizontal <= 1e-12  # toward the robot
        assert u[2] <= 1e-12  # at or below the target
        assert obs.center[2] - obs.radius >= 0.0  # wholly above the table top
        assert obs.radius == pytest.approx(0.025)  # 0.05 m diameter
        assert SAMPLER.start_clearance(obs.center) >= region.start_clearance
        assert region.contains(obs.center, scene.target)


@settings(max_examples=30, deadline=None)
@given(seed=seeds)
def test_same_seed_same_scene(seed: int) -> None:
    a = SAMPLER.sample(np.random.default_rng(seed))
    b = SAMPLER.sample(np.random.default_rng(seed))
    np.testing.assert_array_equal(a.target, b.target)
    for oa, ob in zip(a.obstacles, b.obstacles, strict=True):
        np.testing.assert_array_equal(oa.center, ob.center)


def test_different_seeds_differ() -> None:
    targets = {tuple(SAMPLER.sample(np.random.default_rng(s)).target.round(9)) for s in range(20)}
    assert len(targets) == 20


def test_targets_fill_the_region_uniformly_in_volume() -> None:
    # Uniform in volume over the quarter annulus cut at z >= 0.05: at radius r a share 0.05 / r of the quarter
    # sphere lies below the cut, so the radius density is proportional to r^2 - 0.05 r. Compare quartiles.
    rng = np.random.default_rng(0)
    radii = np.array([np.linalg.norm(Workspace().sample(rng)) for _ in range(20000)])
    grid = np.linspace(0.40, 0.95, 20001)
    cdf = (grid**3 - 0.40**3) / 3 - 0.05 * (grid**2 - 0.40**2) / 2
    cdf /= cdf[-1]
    for quantile in (0.25, 0.5, 0.75):
        expected = np.interp(quantile, cdf, grid)
        assert abs(np.quantile(radii, quantile) - expected) < 0.004


def test_obstacle_free_scene_and_custom_regions() -> None:
    scene = SceneSampler(ROBOT, n_obstacles=0).sample(np.random.default_rng(3))
    assert scene.obstacles == ()
    q_other = np.asarray(START_Q) + 0.3
    sampler = SceneSampler(ROBOT, n_obstacles=2, region=ObstacleRegion(radius=0.05), q_start=q_other)
    scene = sampler.sample(np.random.default_rng(4))
    assert [o.radius for o in scene.obstacles] == [0.05, 0.05]
    assert all(sampler.start_clearance(o.center, q_other) >= 0.02 for o in scene.obstacles)


def test_a_workspace_with_a_ceiling_draws_below_it() -> None:
    low = Workspace(r_min=0.8, z_max=0.15)
    rng = np.random.default_rng(0)
    points = np.array([low.sample(rng) for _ in range(200)])
    assert points[:, 2].max() <= 0.15 and np.linalg.norm(points, axis=1).min() >= 0.8
    assert all(low.contains(p) for p in points)
    assert not low.contains(np.array([0.0, -0.85, 0.3])) and Workspace().contains(np.array([0.0, -0.85, 0.3]))


def test_bad_regions_raise() -> None:
    with pytest.raises(ConfigurationError, match="r_min < r_max"):
        Workspace(r_min=0.9, r_max=0.5)
    with pytest.raises(ConfigurationError, match="z_min < min"):
        Workspace(z_min=0.2, z_max=0.1)
    with pytest.raises(ConfigurationError, match="radius must be > 0"):
        ObstacleRegion(radius=0.0)
    with pytest.raises(ConfigurationError, match="n_obstacles must be >= 0"):
        SceneSampler(ROBOT, n_obstacles=-1)
    # obstacles bigger than any room around the arm: the sampler gives up with a clear error
    impossible = SceneSampler(ROBOT, region=ObstacleRegion(radius=0.5, max_tries=5))
    with pytest.raises(ConfigurationError, match="no scene found"):
        impossible.sample(np.random.default_rng(0), max_targets=3)
