"""Telemetry in MCAP: a ControlLoop run and a closed-loop episode read back equal to what the run saw, by our
reader and by an independent one (mcap-ros2-support's CDR decoder); a full queue drops and counts; a run that
ends in an error or an interrupt still finishes its file; ``ippo-ctrl replay --plot`` draws the demo's figure."""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from PIL import Image

from ippo_ctrl.cli import main
from ippo_ctrl.control import Controller, JointCommand, RobotState
from ippo_ctrl.control.types import Diagnostics
from ippo_ctrl.hardware import ControlLoop, Fault, LoopConfig, LoopCycle, MockBackend, SimulatedClock
from ippo_ctrl.scene.sampling import START_Q
from ippo_ctrl.view.record import CYCLE_TOPICS, JOINT_STATE, SCHEMAS, Recorder
from ippo_ctrl.view.replay import episode_results, read_record
from tests.hil_helpers import hybrid_controller, scene_on

#: A state at the start pose and a command that holds it (the recorder's own tests need no controller).
START_STATE = RobotState(np.asarray(START_Q, dtype=float), np.zeros(6), 0.0)
AT_REST = JointCommand(START_STATE.q, np.zeros(6), np.zeros(6), "ok", Diagnostics(np.inf, (), 0.0, "", False))
#: Sends that take 2.5 ms from cycle 40 for 15 cycles (a 2 ms period): missed deadlines and skipped periods.
SLOW_SENDS = Fault("delay", 40, 15, delay_s=0.0025)


@pytest.fixture(scope="module")
def controller() -> Controller:
    return hybrid_controller()


def recorded_loop_run(controller: Controller, path: Path, cycles: int = 200) -> tuple[ControlLoop, list[LoopCycle]]:
    """A ControlLoop run of ``cycles`` cycles on the simulated clock with slow sends, recorded to ``path``; the
    loop and every cycle it completed."""
    scene_on(controller)
    clock = SimulatedClock()
    seen: list[LoopCycle] = []
    with MockBackend(START_Q, faults=[SLOW_SENDS], sleep=clock.advance) as backend:
        loop = ControlLoop(controller, backend, config=LoopConfig(max_missed_in_row=100), clock=clock, record=path)
        loop.run(max_cycles=cycles, until=lambda cycle: seen.append(cycle) or False)
    return loop, seen


def test_loop_record_holds_every_cycle_as_the_run_saw_it(controller: Controller, tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    loop, seen = recorded_loop_run(controller, path)
    result = loop.result
    assert result is not None and result.ok and result.stats.missed_deadlines > 0
    (run,) = read_record(path)
    assert run.kind == "loop" and run.cycles == result.stats.cycles == len(seen) == 200
    assert run.info["joint_names"] == list(controller.robot.joint_names) and run.info["rate_hz"] == 500.0
    # The run's end: its LoopResult, as JSON, and nothing dropped.
    assert run.end == {"result": json.loads(json.dumps(result.to_dict())), "recorder": {"queued": 200, "dropped": 0}}
    # Every cycle, exactly.
    states, commands = run.rows["/joint_states"], run.rows["/joint_command"]
    for k, cycle in enumerate(seen):
        assert run.rows["/controller"][k]["cycle"] == cycle.index == k
        np.testing.assert_array_equal(states[k]["position"], cycle.state.q)
        np.testing.assert_array_equal(states[k]["velocity"], cycle.state.qd)
        np.testing.assert_array_equal(commands[k]["position"], cycle.command.q)
        np.testing.assert_array_equal(commands[k]["velocity"], cycle.command.qd)
        np.testing.assert_array_equal(run.rows["/controller"][k]["qdd"], cycle.command.qdd)
        diag = cycle.command.diagnostics
        row = run.rows["/controller"][k]
        assert (row["status"], row["reason"], tuple(row["active"])) == (cycle.command.status, diag.reason, diag.active)
        assert row["min_clearance_m"] == diag.min_clearance_m and row["fresh"] == cycle.fresh
        assert row["clearance_pair"] == diag.clearance_pair and "-" in diag.clearance_pair  # its pair, named
        assert row["t_s"] == cycle.t_s and row["state_t_s"] == cycle.state.t
        assert run.rows["/timing"][k]["missed"] == cycle.missed
    series = loop.series()
    np.testing.assert_array_equal(run.column("/timing", "jitter_s"), series.jitter_s)
    np.testing.assert_array_equal(run.column("/timing", "cycle_time_s"), series.cycle_time_s)
    np.testing.assert_array_equal(run.column("/timing", "step_s"), series.step_s)
    assert int(run.column("/timing", "missed").sum()) == result.stats.missed_deadlines
    statuses = dict(zip(*np.unique(run.column("/controller", "status").astype(str), return_counts=True), strict=True))
    assert statuses == result.stats.statuses
    # The scene: written once (nothing moved), the controller's target and obstacles.
    (scene,) = run.scenes
    np.testing.assert_array_equal(scene["target"], controller.target)
    assert [o["center"] for o in scene["obstacles"]] == [o.center.tolist() for o in controller.collision.obstacles]
    assert states[0]["name"] == list(controller.robot.joint_names)


def test_an_independent_reader_decodes_the_record(controller: Controller, tmp_path: Path) -> None:
    """mcap-ros2-support's own CDR decoder reads the JointState channels; every JSON channel is JSON with a
    JSON schema; the file's summary counts one message per cycle on each per-cycle channel."""
    path = tmp_path / "run.mcap"
    _, seen = recorded_loop_run(controller, path, cycles=120)
    decoded: dict[str, list] = {"/joint_states": [], "/joint_command": []}
    with path.open("rb") as stream:
        ros2 = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, _, message in ros2.iter_decoded_messages(topics=list(decoded)):
            assert schema is not None and schema.name == JOINT_STATE and schema.encoding == "ros2msg"
            decoded[channel.topic].append(message)
    assert len(decoded["/joint_states"]) == len(decoded["/joint_command"]) == len(seen)
    for cycle, state, command in zip(seen, decoded["/joint_states"], decoded["/joint_command"], strict=True):
        assert list(state.position) == list(cycle.state.q) and list(state.velocity) == list(cycle.state.qd)
        assert list(command.position) == list(cycle.command.q) and list(command.velocity) == list(cycle.command.qd)
        assert list(state.name) == list(controller.robot.joint_names)
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        counts = {ch.topic: summary.statistics.channel_message_counts.get(i, 0) for i, ch in summary.channels.items()}
        for _, channel, message in reader.iter_messages(topics=list(SCHEMAS)):
            schema = summary.schemas[channel.schema_id]
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert json.loads(schema.data) == SCHEMAS[channel.topic][1] and isinstance(json.loads(message.data), dict)
    assert {t: counts[t] for t in CYCLE_TOPICS[:4]} == dict.fromkeys(CYCLE_TOPICS[:4], len(seen))
    assert counts["/scene"] == 1 and counts["/sim"] == 0 and counts["/run"] == 2


def test_a_full_queue_drops_and_counts_without_waiting(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path / "drops.mcap", queue_size=3)
    release, busy = threading.Event(), threading.Event()
    write = recorder._write

    def slow_write(*item: object) -> None:  # the writer's thread holds the first record until released
        busy.set()
        release.wait()
        write(*item)

    recorder._write = slow_write  # type: ignore[method-assign]
    recorder.begin("loop", {"joint_names": []})
    assert busy.wait(5.0)
    started = time.perf_counter()
    for k in range(10):
        recorder.cycle(k, 0.002 * k, START_STATE, AT_REST, (0.0, 0.0, 0.0, False), None, ())
    assert time.perf_counter() - started < 0.5  # never waited for the writer
    assert (recorder.queued, recorder.dropped) == (3, 7)
    recorder.end({})
    release.set()
    recorder.close()
    (run,) = read_record(tmp_path / "drops.mcap")
    assert run.cycles == 3 and [r["cycle"] for r in run.rows["/controller"]] == [0, 1, 2]
    assert run.end == {"recorder": {"queued": 3, "dropped": 7}}


def test_a_run_that_fails_or_is_interrupted_still_finishes_its_file(controller: Controller, tmp_path: Path) -> None:
    scene_on(controller)
    failed = tmp_path / "failed.mcap"
    with MockBackend(START_Q, faults=[Fault("send_error", 60)]) as backend:
        result = ControlLoop(controller, backend, clock=SimulatedClock(), record=failed).run(duration_s=1.0)
    assert result.outcome == "backend_error"
    (run,) = read_record(failed)
    assert run.cycles == 60 and run.end is not None and run.end["result"]["outcome"] == "backend_error"

    interrupted = tmp_path / "interrupted.mcap"

    def interrupt(cycle: LoopCycle) -> bool:
        if cycle.index == 30:
            raise KeyboardInterrupt
        return False

    with MockBackend(START_Q) as backend:
        loop = ControlLoop(controller, backend, clock=SimulatedClock(), record=interrupted)
        with pytest.raises(KeyboardInterrupt):
            loop.run(duration_s=1.0, until=interrupt)
    (run,) = read_record(interrupted)
    assert run.cycles == 31 and run.end is not None and run.end["result"]["outcome"] == "interrupted"
    with interrupted.open("rb") as stream:
        assert make_reader(stream).get_summary() is not None  # finished: index and summary written


def test_a_file_cut_off_mid_run_still_reads(controller: Controller, tmp_path: Path) -> None:
    """A process killed outright: the chunks flushed so far read back (no index, no summary, no run end)."""
    path, copy = tmp_path / "live.mcap", tmp_path / "cut.mcap"
    recorder = Recorder(path, flush_every_s=0.01)
    recorder.begin("loop", {"joint_names": []})
    for k in range(50):
        recorder.cycle(k, 0.002 * k, START_STATE, AT_REST, (0.0, 0.0, 0.0, False), None, ())
    deadline = time.monotonic() + 10.0
    while recorder._queue and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)  # the next flush
    shutil.copyfile(path, copy)
    recorder.close()
    (run,) = read_record(copy)
    assert run.cycles == 50 and run.end is None


def test_each_run_rewrites_its_file(controller: Controller, tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    scene_on(controller)
    with MockBackend(START_Q) as backend:
        loop = ControlLoop(controller, backend, clock=SimulatedClock(), record=path)
        loop.run(max_cycles=20)
        loop.run(max_cycles=30)
    (run,) = read_record(path)
    assert run.cycles == 30


def test_closed_loop_record_rebuilds_the_episode(tmp_path: Path) -> None:
    """A closed-loop episode with a moving obstacle: the record rebuilds its Trace and EpisodeResult exactly."""
    from ippo_ctrl.scene.motion import approaching_obstacle
    from ippo_ctrl.sim.closed_loop import ClosedLoop, ClosedLoopConfig, scene_for_seed

    controller = Controller.from_pretrained("ur5e_reach_obstacles")
    scene, motion = approaching_obstacle(scene_for_seed(3, controller.robot), controller.robot, speed_m_s=0.5)
    path = tmp_path / "episode.mcap"
    with ClosedLoop(controller, ClosedLoopConfig(duration_s=0.3)) as loop, Recorder(path, drop_when_full=False) as rec:
        episode = loop.run(scene, motion, seed=3, record=rec)
    (rebuilt,), (scene_back,), limit = episode_results(read_record(path))
    for name in episode.trace.__dataclass_fields__:
        got, want = getattr(rebuilt.trace, name), getattr(episode.trace, name)
        assert got.shape == want.shape and np.array_equal(got, want), name
    assert {**rebuilt.to_dict(), "wall_s": 0} == {**episode.to_dict(), "wall_s": 0}
    np.testing.assert_array_equal(scene_back.target, scene.target)
    assert [o.center.tolist() for o in scene_back.obstacles] == [o.center.tolist() for o in scene.obstacles]
    np.testing.assert_array_equal(limit, controller.robot.limits.velocity)


def test_replay_plot_draws_the_demos_figure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    demo_out, replay_out = tmp_path / "demo", tmp_path / "replay"
    record = demo_out / "run.mcap"
    args = ["demo", "--scenes", "1", "--duration", "0.2", "--out", str(demo_out), "--no-progress"]
    assert main([*args, "--record", str(record)]) == 0
    assert main(["replay", str(record)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.startswith("run 2: episode (seed 1), 100 cycles") for line in lines)
    assert main(["replay", str(record), "--plot", "--out", str(replay_out)]) == 0
    original = np.asarray(Image.open(demo_out / "demo.png"))
    replayed = np.asarray(Image.open(replay_out / "demo.png"))
    assert original.shape == replayed.shape and np.array_equal(original, replayed)


def test_replay_of_a_missing_file_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(tmp_path / "nothing.mcap")]) == 2
    assert "no such record" in capsys.readouterr().err
