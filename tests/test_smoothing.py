"""The Ruckig wrapper: jerk-limited cycles toward a target, toward a velocity and to rest, each cycle one motion
with the one before (its position and velocity follow from the last by what it reports); errors become the
library's."""

from __future__ import annotations

import numpy as np
import pytest

from ippo_ctrl.control.smoothing import Smoother, SmoothingError
from ippo_ctrl.exceptions import IppoCtrlError
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.safety import MotionState
from tests.motion_oracle import Sample, limit_violation, residuals

DT = 0.002
LIM = RobotModel.from_name("ur5e").limits


def _check(prev: MotionState, new: MotionState) -> None:
    """``new`` within every limit, and one Ruckig cycle from ``prev``: its position and velocity follow from
    ``prev`` by the velocity and accelerations reported (``tests/motion_oracle.py``), not merely bounded."""
    before, after = Sample(*prev), Sample(*new)
    problem = limit_violation(before, after, LIM, DT)
    assert not problem, problem
    position, velocity = residuals(before, after, DT, LIM.jerk)["ruckig"]
    assert position <= 0.0 and velocity <= 0.0, (position, velocity, (new.q - prev.q).tolist(), (new.qd * DT).tolist())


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


def test_track_reaches_the_velocity_as_one_motion() -> None:
    s = Smoother(LIM, DT)
    state = MotionState(np.zeros(6), np.zeros(6), np.zeros(6))
    velocity = np.array([1.0, -0.5, 0.2, 2.5, -3.0, 0.0])
    for _ in range(300):
        new = s.track(state, velocity)
        _check(state, new)
        state = new
    np.testing.assert_allclose(state.qd, velocity, atol=1e-9)
    np.testing.assert_allclose(state.qdd, 0.0, atol=1e-9)


def test_the_check_tells_a_cycle_from_a_jump() -> None:
    """The check itself: one Ruckig cycle passes; the same cycle with its position moved by a tenth of its own
    step (or put at the target, as a smoother that jumps there would) does not."""
    s = Smoother(LIM, DT)
    state = MotionState(np.zeros(6), np.full(6, 1.0), np.zeros(6))
    target = np.full(6, 0.5)
    new = s.step(state, target)
    _check(state, new)
    for q in (new.q + 0.1 * (new.q - state.q), target):
        with pytest.raises(AssertionError):
            _check(state, MotionState(q, new.qd, new.qdd))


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
