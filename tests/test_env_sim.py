"""The PyBullet wrapper (ippo_ctrl/sim): same frames as Pinocchio, same contacts as Coal, motors that follow."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

from ippo_ctrl import Sphere
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.robot import CollisionModel, RobotModel
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.sim import PyBulletSim, SimConfig, SimError


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.from_name("ur5e")


@pytest.fixture(scope="module")
def sim(robot: RobotModel):
    with PyBulletSim(robot) as s:
        yield s


def test_link_frames_match_pinocchio(robot: RobotModel, sim: PyBulletSim) -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = np.array(START_Q) + rng.uniform(-1.5, 1.5, size=6)
        sim.reset_joints(q)
        np.testing.assert_array_equal(sim.joint_positions(), q)
        expected = robot.link_positions(q)
        for name, pos in sim.link_positions().items():
            np.testing.assert_allclose(pos, expected[name], atol=1e-6, err_msg=name)


def test_contacts_agree_with_coal(robot: RobotModel, sim: PyBulletSim) -> None:
    """Cylinder + two spheres in the URDF is Coal's capsule: clear overlaps and clear gaps agree per kind."""
    rng = np.random.default_rng(1)
    obstacle = Sphere(np.array([0.3, -0.45, 0.25]), 0.05)
    collision = CollisionModel(robot, [obstacle])
    sim.set_obstacles([obstacle])
    seen = {"obstacle": 0, "table": 0, "self": 0}
    for _ in range(150):
        q = np.array(START_Q) + rng.uniform(-2.0, 2.0, size=6)
        q[2] = np.clip(q[2], -3.1, 3.1)
        d = collision.all_distances(q)
        sim.reset_joints(q)
        contacts = sim.detect_contacts()
        flags = {"obstacle": bool(contacts.obstacles), "table": contacts.table, "self": contacts.self_collision}
        for kind in seen:
            nearest = min(x for x, pair in zip(d.distance, d.pairs, strict=True) if pair.kind == kind)
            if nearest < -2e-3:
                assert flags[kind], f"{kind}: Coal {nearest:.4f} m, PyBullet no contact at q={q.tolist()}"
                seen[kind] += 1
            elif nearest > 2e-3:
                assert not flags[kind], f"{kind}: Coal {nearest:.4f} m, PyBullet contact at q={q.tolist()}"
    assert all(count > 0 for count in seen.values()), seen
    sim.set_obstacles([])


def test_start_pose_is_contact_free(sim: PyBulletSim) -> None:
    sim.set_obstacles([])
    sim.reset_joints(np.array(START_Q))
    contacts = sim.detect_contacts()
    assert not contacts.any
    assert contacts == (tuple(), False, False)


def test_self_collision_pose(robot: RobotModel, sim: PyBulletSim) -> None:
    q = np.array([1.57, -1.57, 3.0, 0.0, -1.57, 0.0])  # elbow folded: the wrist lies on the upper arm
    sim.reset_joints(q)
    contacts = sim.detect_contacts()
    assert contacts.self_collision and not contacts.table and not contacts.obstacles
    assert CollisionModel(robot, []).min_distance(q) < 0


def test_move_to_follows_a_reachable_target(robot: RobotModel, sim: PyBulletSim) -> None:
    q0 = np.array(START_Q)
    sim.reset_joints(q0)
    target = q0 + np.array([0.05, -0.05, 0.05, 0.05, -0.05, 0.05])
    sim.move_to(target, 4)
    q, qd = sim.joint_states()
    np.testing.assert_allclose(q, target, atol=1e-3)
    assert np.all(np.abs(qd) <= robot.limits.velocity + 1e-6)


def test_velocity_limit_holds(robot: RobotModel, sim: PyBulletSim) -> None:
    sim.reset_joints(np.array(START_Q))
    sim.set_joint_targets(np.array(START_Q) + 1.0)  # far: the motors run at their limits
    for _ in range(8):
        sim.step()
        _, qd = sim.joint_states()
        assert np.all(np.abs(qd) <= robot.limits.velocity + 1e-6)


def test_clearances_agree_with_coal(robot: RobotModel, sim: PyBulletSim) -> None:
    """PyBullet's closest points robot-obstacle and robot-table: Coal's distances, at most 1 mm less (margin)."""
    obstacles = [Sphere(np.array([0.3, -0.45, 0.25]), 0.05), Sphere(np.array([-0.2, -0.5, 0.4]), 0.03)]
    collision = CollisionModel(robot, obstacles, self_collision=False)
    sim.set_obstacles(obstacles)
    rng = np.random.default_rng(2)
    for _ in range(40):
        q = np.array(START_Q) + rng.uniform(-1.5, 1.5, size=6)
        sim.reset_joints(q)
        got = sim.clearances(max_distance_m=2.0)
        d = collision.all_distances(q)
        for i in range(2):
            coal_d = min(x for x, pair in zip(d.distance, d.pairs, strict=True) if pair.obstacle == i)
            assert coal_d - 1e-3 - 1e-6 <= got.obstacles[i] <= coal_d + 1e-6
        coal_table = min(x for x, pair in zip(d.distance, d.pairs, strict=True) if pair.kind == "table")
        assert coal_table - 1e-3 - 1e-6 <= got.table <= coal_table + 1e-6
        assert got.obstacle == min(got.obstacles)
    far = sim.clearances(max_distance_m=1e-3)  # nothing that close: PyBullet reports no point
    assert far.table == np.inf and far.obstacle == np.inf
    sim.set_obstacles([])


def test_velocity_target_leads_the_position_target(robot: RobotModel) -> None:
    """With gains 1 a joint lands on the set-point; a target velocity makes it overshoot by qd_target * dt
    (2 ms steps, as in the closed loop; the wrist joints, whose effort limits allow the jump)."""
    q0 = np.array(START_Q)
    step, wrist = 0.002, slice(3, 6)
    with PyBulletSim(robot, config=SimConfig(time_step_s=0.002)) as fast:
        for qd_target, lead in ((None, 0.0), (np.full(6, 0.5), 0.5 * 0.002)):
            fast.reset_joints(q0)
            fast.set_joint_targets(q0 + step, qd_target)
            fast.step()
            np.testing.assert_allclose(fast.joint_positions()[wrist], q0[wrist] + step + lead, atol=2e-5)


def test_render_is_an_image(sim: PyBulletSim) -> None:
    sim.reset_joints(np.array(START_Q))
    sim.set_target([0.3, -0.5, 0.3])
    image = sim.render(64, 48)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 5


def test_config_validation() -> None:
    with pytest.raises(ConfigurationError, match=r"SimConfig.time_step_s must be in \(0, 0.05\] s. Got: 0.1"):
        SimConfig(time_step_s=0.1)
    with pytest.raises(ConfigurationError, match=r"SimConfig.position_gain must be in \(0, 1\]. Got: 2.0"):
        SimConfig(position_gain=2.0)


def test_gui_without_display_raises(robot: RobotModel, monkeypatch: pytest.MonkeyPatch) -> None:
    if not sys.platform.startswith("linux"):
        pytest.skip("the DISPLAY check is for Linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(SimError, match=re.escape("the PyBullet GUI needs a display. Got: DISPLAY unset")):
        PyBulletSim(robot, gui=True)


def test_only_sim_imports_pybullet() -> None:
    """``import ippo_ctrl`` registers the envs but loads neither pybullet nor the env modules."""
    code = (
        "import sys, ippo_ctrl, ippo_ctrl.policy.features, ippo_ctrl.training.envs, gymnasium;"
        "assert 'pybullet' not in sys.modules, 'pybullet';"
        "assert 'ippo_ctrl.training.envs.reach' not in sys.modules, 'reach';"
        "assert 'ippo_ctrl/UR5eReach-v0' in gymnasium.registry;"
        "assert 'ippo_ctrl/UR5eReachObstacles-v0' in gymnasium.registry"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
