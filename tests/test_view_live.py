"""The live view (ippo_ctrl.view.live): a stalled view costs the loop nothing, drags and ``set_target`` reach the
controller on the loop's thread, the scene holds the robot, ghost, target, obstacles, clearance, trail and the
status text, the closed loop and a replay feed it, and a missing viser names the ``view`` extra."""

from __future__ import annotations

import importlib.util
import signal
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from ippo_ctrl.control import Controller
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.hardware import ControlLoop, LoopConfig, MockBackend, SimulatedClock
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.view.live import LiveView
from ippo_ctrl.view.live_scene import GREEN_MARGIN_M, LiveScene, clearance_color
from tests.hil_helpers import hybrid_controller, scene_on

pytest.importorskip("viser")

#: How long a test waits for the scene process to answer [s]: generous, for a host busy with other work (the
#: library's default is 10 s).
ANSWER_S = 60.0


@pytest.fixture(scope="module")
def controller() -> Controller:
    return hybrid_controller()


@pytest.fixture(scope="module")
def view() -> Any:
    with LiveView(port=18480) as live:
        live.query(3 * ANSWER_S)  # the scene process has started (its imports and the robot's meshes) before a test
        yield live


def run_cycles(controller: Controller, view: LiveView, cycles: int, pace_s: float = 0.0) -> ControlLoop:
    """A ControlLoop run of ``cycles`` cycles on the simulated clock, watched by ``view``; each cycle waits
    ``pace_s`` [s] of wall time after it (the view draws at its rate in wall time)."""
    scene_on(controller)
    with MockBackend(START_Q) as backend:
        control = ControlLoop(controller, backend, clock=SimulatedClock(), view=view)
        control.run(max_cycles=cycles, until=lambda cycle: bool(time.sleep(pace_s)))
    return control


def test_the_scene_holds_every_element_and_the_status(controller: Controller, view: LiveView) -> None:
    before = view.query(ANSWER_S)["frames"]
    loop = run_cycles(controller, view, 300, pace_s=0.003)
    assert loop.result is not None and loop.result.ok
    state = view.flush(ANSWER_S)
    names = set(state["names"])
    for name in ("/robot", "/ghost", "/target", "/obstacles", "/clearance", "/trail"):
        assert name in names, name
    n_obstacles = len(controller.collision.obstacles)
    assert {f"/obstacles/{i}" for i in range(n_obstacles)} <= names
    links = [n for n in names if n.startswith("/robot/")]
    assert any("forearm_link" in n for n in links) and any("/ghost/forearm_link" in n for n in names)
    text = state["status_text"]
    assert "**status**" in text and "**active constraints**" in text and "**min clearance**" in text
    assert "run ended: completed" in text
    assert state["errors"] == 0 and state["frames"] >= 1
    # one TCP point per frame of this run (the arm moves in each): a loaded host can leave the scene process
    # a single frame in the run
    assert state["trail_points"] >= min(2, state["frames"] - before)
    distance, kind, *_ = state["witness"]
    assert kind in ("obstacle", "table", "self") and np.isfinite(distance)
    assert state["t_s"] == pytest.approx(299 / 500)


def test_a_stalled_view_costs_the_loop_nothing(controller: Controller, view: LiveView) -> None:
    """The scene process stopped (SIGSTOP) and the socket to it stuck: every cycle is still handed over and the
    run ends on time; only the view's own thread waits."""
    stuck, calls = threading.Event(), []
    conn = view._conn
    real_send = conn.send

    def blocked_send(message: Any) -> None:
        calls.append(message[0])
        stuck.wait(30.0)
        real_send(message)

    view._process.send_signal(signal.SIGSTOP)
    conn.send = blocked_send  # type: ignore[method-assign]
    try:
        published = view.published
        done: list[ControlLoop] = []
        runner = threading.Thread(target=lambda: done.append(run_cycles(controller, view, 400)), daemon=True)
        runner.start()
        runner.join(60.0)
        assert done, "the loop did not finish while the view was stalled"
        result = done[0].result
        assert result is not None and result.ok and result.stats.cycles == 400
        assert view.published - published == 400
        assert calls, "the view's thread never tried to send (it would have blocked there, not in the loop)"
    finally:
        conn.send = real_send  # type: ignore[method-assign]
        stuck.set()
        view._process.send_signal(signal.SIGCONT)
    view.flush(ANSWER_S)  # the view recovers


def test_dragged_values_reach_the_controller_on_the_loop_thread(controller: Controller, view: LiveView) -> None:
    scene_on(controller)
    target = controller.target
    assert target is not None
    obstacles = controller.collision.obstacles
    moved = target + np.array([0.0, 0.03, 0.02])
    center = obstacles[1].center + np.array([0.0, 0.0, 0.05])
    # What the scene process sends when the target and obstacle 1 are dragged in the browser.
    view._receive(("target", moved.tolist()))
    view._receive(("obstacle", 1, center.tolist()))
    np.testing.assert_array_equal(controller.target, target)  # nothing applied outside the loop's thread
    applied_on: list[str] = []
    original = controller.set_target

    def set_target(*args: Any, **kwargs: Any) -> None:
        applied_on.append(threading.current_thread().name)
        original(*args, **kwargs)

    controller.set_target = set_target  # type: ignore[method-assign]
    try:
        with MockBackend(START_Q) as backend:
            loop = ControlLoop(controller, backend, clock=SimulatedClock(), view=view)
            loop.start()
            controller.set_target(target)  # the run's own scene
            applied_on.clear()
            loop.step_once()
            loop.step_once()
            loop.finish()
    finally:
        del controller.set_target
    np.testing.assert_allclose(controller.target, moved)
    now = controller.collision.obstacles
    np.testing.assert_allclose(now[1].center, center)
    assert now[1].radius == obstacles[1].radius
    np.testing.assert_array_equal(now[0].center, obstacles[0].center)
    assert applied_on == [threading.current_thread().name]  # once, on the thread that runs the loop


def test_set_target_moves_the_controllers_target_at_the_next_cycle(controller: Controller, view: LiveView) -> None:
    scene_on(controller)
    new = controller.target + np.array([0.02, -0.02, 0.0])  # type: ignore[operator]
    with MockBackend(START_Q) as backend:
        loop = ControlLoop(controller, backend, clock=SimulatedClock(), view=view)
        loop.start()
        view.set_target(new)
        assert not np.allclose(controller.target, new)  # type: ignore[arg-type]
        loop.step_once()
        loop.finish()
    np.testing.assert_allclose(controller.target, new)  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="3 finite numbers"):
        view.set_target([0.1, 0.2])


def test_the_scene_sends_drags_back_and_keeps_the_dragged_control_still() -> None:
    """The scene process's side: a transform control's callback sends the position back to the view."""
    sent: list[tuple[Any, ...]] = []
    scene = LiveScene("127.0.0.1", 18490, send=lambda *message: sent.append(message))
    try:
        robot = RobotModel.from_name("ur5e")
        scene.bind(robot, {"obstacle": 0.02}, None)
        drag = scene._dragged("target")
        handle = SimpleNamespace(position=np.array([0.4, 0.1, 0.3]))
        drag(SimpleNamespace(phase="start", target=handle))
        assert "target-1" in scene.dragging
        drag(SimpleNamespace(phase="end", target=handle))
        scene._dragged("obstacle", 2)(SimpleNamespace(phase="update", target=handle))
        assert sent == [("target", [0.4, 0.1, 0.3])] * 2 + [("obstacle", 2, [0.4, 0.1, 0.3])]
        assert not scene.dragging
    finally:
        scene.close()


def test_clearance_colour_runs_from_red_at_the_clearance_to_green() -> None:
    assert clearance_color(0.0) == (230, 0, 0)
    assert clearance_color(-0.01) == (230, 0, 0)
    assert clearance_color(GREEN_MARGIN_M / 2) == (230, 200, 0)
    assert clearance_color(GREEN_MARGIN_M) == (0, 200, 0)
    assert clearance_color(float("inf")) == (0, 200, 0)


def test_the_closed_loop_feeds_the_view(controller: Controller, view: LiveView) -> None:
    pytest.importorskip("pybullet")
    from ippo_ctrl.sim.closed_loop import ClosedLoop, ClosedLoopConfig, scene_for_seed

    scene = scene_for_seed(5, controller.robot)
    before = view.published
    with ClosedLoop(controller, ClosedLoopConfig(duration_s=0.3, warm_up_cycles=0)) as loop:
        result = loop.run(scene, seed=5, view=view)
    assert view.published - before == result.trace.t_s.size
    state = view.flush(ANSWER_S)
    assert "episode ended (seed 5)" in state["status_text"]
    assert state["t_s"] == pytest.approx(result.trace.t_s[-2])


def test_a_record_replays_into_the_view(controller: Controller, view: LiveView, tmp_path: Path) -> None:
    pytest.importorskip("mcap")
    from ippo_ctrl.view.replay import read_record, replay_into

    scene_on(controller)
    path = tmp_path / "run.mcap"
    with MockBackend(START_Q) as backend:
        ControlLoop(controller, backend, clock=SimulatedClock(), record=path).run(max_cycles=250)
    frames = replay_into(view, read_record(path), speed=20.0)
    assert frames == len(range(0, 249, round(500 / view.rate_hz))) + 1
    state = view.flush(ANSWER_S)
    assert "replayed run 1 (loop)" in state["status_text"]
    assert state["t_s"] == pytest.approx(249 / 500)


def test_a_missing_viser_names_the_view_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "viser" else real(name, *a))
    with pytest.raises(ConfigurationError, match=r"ippo-ctrl\[view\]"):
        LiveView()


def test_loop_view_true_makes_a_default_view(controller: Controller) -> None:
    with MockBackend(START_Q) as backend:
        loop = ControlLoop(controller, backend, clock=SimulatedClock(), view=False)
        assert loop.view is None
    config = LoopConfig()
    with MockBackend(START_Q) as backend:
        loop = ControlLoop(controller, backend, clock=SimulatedClock(), config=config, view=True)
        try:
            assert isinstance(loop.view, LiveView) and loop.view.url.startswith("http://127.0.0.1:")
        finally:
            loop.view.close()  # type: ignore[union-attr]


def test_replay_view_plays_a_record_into_the_live_view(
    controller: Controller, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("mcap")
    from ippo_ctrl.cli import main

    scene_on(controller)
    path = tmp_path / "run.mcap"
    with MockBackend(START_Q) as backend:
        ControlLoop(controller, backend, clock=SimulatedClock(), record=path).run(max_cycles=100)
    assert main(["replay", str(path), "--view", "--view-port", "18520", "--speed", "10"]) == 0
    out = capsys.readouterr().out
    assert "live view: http://127.0.0.1:" in out and "replayed 7 frames into the live view" in out
