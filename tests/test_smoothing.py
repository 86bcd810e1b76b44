"""The Ruckig wrapper: jerk-limited cycles toward a target and to rest; errors become the library's."""

from __future__ import annotations

import numpy as np
import pytest

from ippo_ctrl.control.smoothing import Smoother, SmoothingError
from ippo_ctrl.exceptions import IppoCtrlError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import MotionState

DT = 0.002
LIM = RobotModel.from_name("ur5e").limits


def _check(prev: MotionState, new: MotionState) -> None:
    tol = 1e-9
    assert np.all(np.abs(new.qd) <= LIM.velocity * (1 + tol))
    assert np.all(np.abs(new.qdd) <= LIM.acceleration * (1 + tol))
    assert np.all(np.abs(new.qdd - prev.qdd) <= LIM.jerk * DT * (1 + tol))


def test_step_reaches_the_target_within_the_limits() -> None:
    s = Smoother(LIM, DT)
    state = MotionState(np.zeros(6), np.zeros(6), np.zeros(6))
    target = np.array([0.5, -0.3, 0.2, 1.0, -1.0, 0.05])
    for _ in range(1500):
        new = s.step(state, target)
        _check(state, new)
        state = new
    np.testing.assert_allclose(state.q, target, atol=1e-9)
    np.testing.assert_allclose(state.qd, 0.0, atol=1e-9)


def test_target_changes_every_cycle_stay_jerk_limited() -> None:
    rng = np.random.default_rng(0)
    s = Smoother(LIM, DT)
    state = MotionState(np.zeros(6), np.zeros(6), np.zeros(6))
    for _ in range(500):
        new = s.step(state, rng.uniform(-2, 2, 6))
        _check(state, new)
        state = new


def test_stop_brakes_to_rest_jerk_limited() -> None:
    s = Smoother(LIM, DT)
    state = MotionState(np.zeros(6), np.full(6, 2.0), np.full(6, 3.0))
    for _ in range(400):
        new = s.stop(state)
        _check(state, new)
        state = new
    np.testing.assert_allclose(state.qd, 0.0, atol=1e-12)


def test_bad_input_is_a_smoothing_error() -> None:
    s = Smoother(LIM, DT)
    good = MotionState(np.zeros(6), np.zeros(6), np.zeros(6))
    with pytest.raises(SmoothingError, match="finite"):
        s.step(good, np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(SmoothingError, match="finite"):
        s.stop(MotionState(np.full(6, np.inf), np.zeros(6), np.zeros(6)))
    with pytest.raises(SmoothingError):
        s.step(good, np.zeros(5))
    assert issubclass(SmoothingError, IppoCtrlError)
