"""Against a real UR5e: skipped unless ``UR_ROBOT_IP`` is set (see docs/hardware.md).

The read-only test connects the receive side and checks the measured state. With ``UR_ROBOT_ALLOW_MOTION=1``
the motion test runs the full loop for 2 s at 10 % of every limit with the target at the current TCP (the arm
should hold still) and checks that the run ended by itself, with the robot commanded to stop.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from ippo_ctrl.control import Controller, ControllerConfig
from ippo_ctrl.hardware import ControlLoop, URRTDEBackend

HOST = os.environ.get("UR_ROBOT_IP", "")
pytestmark = [
    pytest.mark.hardware,
    pytest.mark.skipif(not HOST, reason="set UR_ROBOT_IP to run against a real UR5e"),
]


def test_reads_a_finite_state_from_the_robot() -> None:
    with URRTDEBackend(HOST, control=False) as backend:
        state = backend.read_state()
        health = backend.health()
    q, qd = np.asarray(state.q), np.asarray(state.qd)
    assert q.shape == (6,) and qd.shape == (6,)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and math.isfinite(state.t)
    assert health.connected, health


@pytest.mark.skipif(os.environ.get("UR_ROBOT_ALLOW_MOTION") != "1", reason="set UR_ROBOT_ALLOW_MOTION=1 to move")
def test_holds_still_at_ten_percent_for_two_seconds() -> None:
    config = ControllerConfig(mode="hybrid", velocity_scale=0.1, acceleration_scale=0.1, jerk_scale=0.1)
    controller = Controller.from_pretrained("ur5e_reach_obstacles", config=config)
    with URRTDEBackend(HOST) as backend:
        q0 = np.asarray(backend.read_state().q)
        controller.set_target(controller.robot.tcp_position(q0))
        controller.set_obstacles([])
        result = ControlLoop(controller, backend, rate_hz=500).run(duration_s=2.0)
    assert result.outcome == "completed", result.reason
    assert result.stop_sent, result.stop_error
    assert result.exception is None
