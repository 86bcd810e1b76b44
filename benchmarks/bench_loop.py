"""The 500 Hz ControlLoop in real time on MockBackend (or over RTDE), full controller: failed periods, lateness.

Setup: ``Controller.from_pretrained("ur5e_reach_obstacles", ControllerConfig(mode="hybrid"))`` (the shipped
obstacle policy, three obstacles, the safety filter and Ruckig every cycle) in
``ControlLoop(controller, MockBackend(...), rate_hz=500)`` with :class:`~ippo_ctrl.hardware.RealClock` (absolute
deadlines on ``time.perf_counter``, sleep then spin the last ``--spin-us``). The scene is
``scene_for_seed(--seed)`` from the start pose; whenever the measured TCP comes within 2 mm of the target
(or ``--target-timeout`` seconds pass) the next target is set: drawn from the paper's workspace with a rng
seeded by ``--seed``, at least 0.1 m from every obstacle surface (the obstacles stay), so the controller keeps
working (policy far from the target, the task term near it, the filter around the obstacles) for the whole run.
The mock arm: first-order tracking (2 ms), one cycle of latency each way, noise, 0.1 % dropped packets.

Before each timed run the same controller reaches the first target once on the simulated clock (not timed):
the first calls compile the safety filter's kernels and warm lazy paths (seconds, not a cycle's latency); the
real-time loop then calls ``Controller.warm_up()`` itself before its first cycle (``LoopConfig.warm_up``).

Each run is a fresh Python process (this script with ``--one-run``), as a user's program is. The garbage
collector: ``--gc default`` leaves it as users get it (``ControlLoop`` does not touch it); ``--gc freeze``
freezes the objects alive after the warm-up (``gc.collect(); gc.freeze()``), so a collection during the run
only walks what the run allocated; ``--gc off`` disables it for the run; ``--gc both`` (the default) runs
``default`` and ``freeze`` alternately, ``--runs`` of each (3), so the two are measured side by side.

``--backend rtde`` runs the same benchmark over the hil RTDE path instead of the mock: the simulated UR controller
``hil.ur_sim.URSimProcess`` in a child process on a free loopback address (RTDE 30004, dashboard 29999, script
port 30003), and ``URRTDEBackend(host, control=True)``: the unmodified ur-rtde 1.6.5 receive and control
interfaces over TCP, the control interface's URScript emulated by the simulator, servoJ with the backend's
default ``ServoConfig`` (t 2 ms, lookahead 0.1 s, gain 300). The loop's stale-state watchdog gets 50 cycles
(100 ms) there instead of 5 (the simulator's 500 Hz sender is a Python thread on the same 2 cores); the stale
states are counted either way. Written to ``benchmarks/results/loop_rtde.json``, with what the simulated
controller saw (servoJ targets received, peak joint speed, safety status at the end, and how far its own
package schedule fell behind).

Reported (``benchmarks/results/loop.json``): every run, and per GC setting the median of each figure over its
runs. Per run: failed periods (a missed deadline, the command sent after its period's end, or a skipped
period, no command sent in it, after an overrun) over all periods the run went through; missed deadlines and
skipped periods on their own; lateness (``LoopStats.jitter_s``: each cycle's start against the absolute
schedule, so after an overrun against the first skipped period's deadline, not the boundary it waited for)
p50/p99/max; cycle time (read + step + send), ``Controller.step`` latency, the slowest and latest cycles, GC
collections during the run, targets reached, the load average before and after; and the machine, its load
average before and after all runs, and the code state. The targets: <= 0.5 % failed periods, lateness p99
<= 0.5 ms; ``meets_targets`` judges each setting's medians. The machine is shared: compare only numbers
measured in one invocation.

    python benchmarks/bench_loop.py                 # 3 x 60 s with the GC as users get it, 3 x 60 s frozen
    python benchmarks/bench_loop.py --duration 10 --runs 1 --out /tmp/loop.json   # a check
    python benchmarks/bench_loop.py --backend rtde  # the same over the hil RTDE path -> results/loop_rtde.json
    python benchmarks/bench_loop.py --record --gc default   # recording off and on -> results/loop_record.json
    python benchmarks/bench_loop.py --view --gc default --runs 1   # view + recording off and on -> loop_view.json

``--record`` measures the cost of telemetry: every setting runs twice, without and with
``ControlLoop(..., record=...)`` (a temporary MCAP file), alternately; ``record_cost`` gives, per GC setting,
the difference of the medians (with minus without) in missed deadlines [percentage points of cycles], failed
periods and lateness p99, against the issue's limits (at most 0.1 percentage points, 0.5 ms), and each recorded
run says how many cycles its recorder queued and dropped and how large its file grew.

``--view`` measures the cost of the live view with recording: every setting runs twice, without and with
``ControlLoop(..., view=LiveView(...), record=...)`` and a headless system Chromium page open on the view for the
whole run (:class:`ippo_ctrl.view.headless.HeadlessPage`: selenium, Debian's chromium and chromium-driver, the
browser at ``nice`` 19 without ``CAP_SYS_NICE``), alternately; ``view_cost`` gives the same differences against
the same limits (results/loop_view.json), and each viewed run says how many frames the view sent and drew and
whether the page stayed connected.
"""

from __future__ import annotations

import argparse
import gc
import json
import random
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from _report import code_state, load_average, machine  # benchmarks/_report.py (this script's folder is on sys.path)

from ippo_ctrl.control import Controller, ControllerConfig
from ippo_ctrl.hardware import (
    NORMAL_OUTCOMES,
    Backend,
    ControlLoop,
    LoopConfig,
    LoopCycle,
    MockBackend,
    MockConfig,
    RealClock,
    SimulatedClock,
    URRTDEBackend,
)
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q, Workspace
from ippo_ctrl.sim.closed_loop import scene_for_seed

RESULTS = Path(__file__).resolve().parent / "results"
POLICY = "ur5e_reach_obstacles"
TARGETS = {"failed_periods_percent_max": 0.5, "jitter_p99_us_max": 500.0}
#: What recording may cost (issue 23): the change in missed deadlines [percentage points] and lateness p99 [us].
RECORD_LIMITS = {"missed_deadlines_pp_max": 0.1, "jitter_p99_us_max": 500.0}
MOCK = MockConfig(
    time_constant_s=0.002,
    command_delay_cycles=1,
    state_delay_cycles=1,
    noise_rad=1e-5,
    noise_rad_s=1e-3,
    drop_probability=0.001,
    seed=0,
    record=False,
)
REACHED_M = 2e-3
TARGET_CLEARANCE_M = 0.1
#: The ports ur-rtde dials (fixed): RTDE, dashboard, script.
UR_RTDE_PORTS = (30004, 29999, 30003)
#: Stale-state watchdog of the loop over RTDE [cycles] (see the module docs).
RTDE_MAX_STALE_CYCLES = 50


def free_loopback_host(ports: tuple[int, ...] = UR_RTDE_PORTS) -> str:
    """127.0.0.1 if every port in ``ports`` is free there, else a random 127.x.y.z where they are."""
    rng = random.Random()
    candidates = ["127.0.0.1"] + [f"127.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}.2" for _ in range(50)]
    for host in candidates:
        free = True
        for port in ports:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
                try:
                    probe.bind((host, port))
                except OSError:
                    free = False
                    break
        if free:
            return host
    raise RuntimeError(f"no loopback address with ports {ports} free")


@contextmanager
def rtde_backend(sim_info: dict[str, Any]) -> Iterator[Backend]:
    """The hil RTDE path: the simulated controller in a child process and URRTDEBackend(control=True) against it;
    fills ``sim_info`` with what the simulator saw when the run is over."""
    from hil.ur_sim import URSimProcess, servo_time_constant  # only this backend needs the rig

    host = free_loopback_host()
    with URSimProcess(host=host, q0=tuple(START_Q)) as sim:
        backend = URRTDEBackend(host, control=True)
        try:
            yield backend
        finally:
            backend.close()
            status = sim.program_status()
            servo = backend.servo
            sim_info.update(
                host=host,
                servo_config={"t_s": servo.time_s, "lookahead_time_s": servo.lookahead_time_s, "gain": servo.gain},
                servo_time_constant_s=servo_time_constant(servo.lookahead_time_s, servo.gain),
                servoj_targets_received=status["commands_total"].get(11, 0),  # type: ignore[index, union-attr]
                scripts_received=status["scripts_received"],  # type: ignore[index]
                peak_joint_speed_rad_s=round(float(sim.peak_joint_speed()), 4),  # type: ignore[arg-type]
                safety_status_bits_at_end=sim.safety_status_bits(),
                simulator_max_output_delay_ms=round(1e3 * float(sim.max_output_delay_s()), 3),  # type: ignore[arg-type]
            )


def target_sequence(seed: int, obstacles: tuple, count: int = 1000) -> list[np.ndarray]:
    """Workspace targets drawn with ``default_rng(seed)``, each >= ``TARGET_CLEARANCE_M`` from every obstacle."""
    rng, workspace, out = np.random.default_rng(seed), Workspace(), []
    while len(out) < count:
        t = workspace.sample(rng)
        if all(np.linalg.norm(t - o.center) - o.radius >= TARGET_CLEARANCE_M for o in obstacles):
            out.append(t)
    return out


class Retargeter:
    """The ``until`` callback: a new target whenever the measured TCP is within 2 mm (or after a timeout)."""

    def __init__(self, controller: Controller, targets: list[np.ndarray], timeout_s: float) -> None:
        self.controller = controller
        # Forward kinematics on a model of its own: the controller's Data stays untouched.
        self.robot = RobotModel.from_name(str(controller.policy.env_kwargs.get("robot", "ur5e")))
        self.targets = targets
        self.timeout_cycles = round(timeout_s * controller.config.control_rate_hz)
        self.index = 0
        self.since = 0
        self.reached = 0
        self.timeouts = 0
        self.reach_cycles: list[int] = []

    def __call__(self, cycle: LoopCycle) -> bool:
        self.since += 1
        target = self.targets[self.index % len(self.targets)]
        if cycle.index % 5 == 0:
            error = float(np.linalg.norm(self.robot.tcp_position(cycle.state.q) - target))
            if error < REACHED_M or self.since >= self.timeout_cycles:
                if error < REACHED_M:
                    self.reached += 1
                    self.reach_cycles.append(self.since)
                else:
                    self.timeouts += 1
                self.index += 1
                self.since = 0
                self.controller.set_target(self.targets[self.index % len(self.targets)])
        return False


#: ``--gc`` settings and the runs each one makes, in order (``both``: default and freeze alternately).
GC_SETTINGS = {"both": ("default", "freeze"), "default": ("default",), "freeze": ("freeze",), "off": ("off",)}


def measure(args: argparse.Namespace, gc_mode: str) -> dict[str, Any]:
    """One timed run in this process with the garbage collector set by ``gc_mode`` (recorded to
    ``args.record_to`` if given); its JSON row."""
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    load_before = load_average()
    controller = Controller.from_pretrained(POLICY, config=ControllerConfig(mode="hybrid"))
    scene = scene_for_seed(args.seed, controller.robot)
    targets = [scene.target, *target_sequence(args.seed, scene.obstacles)]
    controller.set_obstacles(scene.obstacles)

    # Warm-up: one reach of the first target on the simulated clock (compiles kernels; not timed).
    controller.set_target(targets[0])
    warm_started = time.perf_counter()
    with MockBackend(START_Q, MOCK) as backend:
        warm = ControlLoop(controller, backend, clock=SimulatedClock()).run(duration_s=4.0)
    warm_s = time.perf_counter() - warm_started

    controller.set_target(targets[0])
    retarget = Retargeter(controller, targets, args.target_timeout)
    clock = RealClock(spin_s=args.spin_us * 1e-6)
    # A long run must not end on a burst of misses: count them all, end only on a real fault.
    rtde = args.backend == "rtde"
    config = LoopConfig(max_missed_in_row=1000, max_stale_cycles=RTDE_MAX_STALE_CYCLES if rtde else 5)
    sim_info: dict[str, Any] = {}
    record = None
    if args.record_to is not None:
        from ippo_ctrl.view.record import Recorder

        record = Recorder(args.record_to, close_on_end=True)
    view = page = None
    if args.with_view:
        from ippo_ctrl.view.headless import HeadlessPage
        from ippo_ctrl.view.live import LiveView

        view = LiveView(port=free_port())
        page = HeadlessPage(view.url, size=(1024, 720))
        page.wait_for_text("Connected", timeout_s=120.0)
    gc_was_enabled = gc.isenabled()
    if gc_mode == "freeze":
        gc.collect()
        gc.freeze()
    elif gc_mode == "off":
        gc.collect()
        gc.disable()
    gc_before = [s["collections"] for s in gc.get_stats()]
    try:
        with rtde_backend(sim_info) if rtde else MockBackend(START_Q, MOCK) as backend:
            loop = ControlLoop(controller, backend, rate_hz=500, config=config, clock=clock, record=record, view=view)
            result = loop.run(duration_s=args.duration, until=retarget)
            series = loop.series()
    finally:
        if gc_was_enabled:
            gc.enable()
        if gc_mode == "freeze":
            gc.unfreeze()
    viewed: dict[str, Any] = {}
    if view is not None and page is not None:
        state = view.query()
        viewed = {
            "view": {
                "cycles_published": view.published,
                "frames_sent": view.sent,
                "frames_drawn": state["frames"],
                "draw_errors": state["errors"],
                "browser_clients_at_end": state["clients"],
                "page_connected_at_end": "Connected" in page.text(),
            }
        }
        page.close()
        view.close()
    gc_collections = [a - b for a, b in zip((s["collections"] for s in gc.get_stats()), gc_before, strict=True)]

    stats = result.stats
    summary = stats.to_dict()
    slowest = np.argsort(series.cycle_time_s)[::-1][:10]
    latest = np.argsort(series.jitter_s)[::-1][:10]
    jitter_us = series.jitter_s * 1e6
    measured = {
        "failed_periods_percent": summary["failed_percent"],
        "failed_periods": stats.failed_periods,
        "missed_deadlines": stats.missed_deadlines,
        "skipped_periods": stats.skipped_periods,
        "periods": stats.periods,
        "missed_deadlines_percent_of_cycles": summary["missed_deadlines_percent"],
        "jitter_p50_us": summary["jitter_us"]["p50"],
        "jitter_p99_us": summary["jitter_us"]["p99"],
        "jitter_max_us": summary["jitter_us"]["max"],
        "step_p50_us": summary["step_latency_us"]["p50"],
        "step_p99_us": summary["step_latency_us"]["p99"],
        "cycle_time_p99_us": summary["cycle_time_us"]["p99"],
    }
    config_row: dict[str, Any] = {
        "duration_s": args.duration,
        "rate_hz": 500,
        "policy": POLICY,
        "mode": "hybrid",
        "scene_seed": args.seed,
        "obstacles": len(scene.obstacles),
        "clock": f"RealClock(spin_s={args.spin_us * 1e-6:g})",
        "backend": args.backend,
        "loop_config": {"max_stale_cycles": config.max_stale_cycles, "max_missed_in_row": config.max_missed_in_row},
        "retarget": f"measured TCP within {REACHED_M * 1e3:g} mm, or after {args.target_timeout} s",
    }
    if not rtde:
        config_row["mock"] = {
            "time_constant_s": MOCK.time_constant_s,
            "command_delay_cycles": MOCK.command_delay_cycles,
            "state_delay_cycles": MOCK.state_delay_cycles,
            "noise_rad": MOCK.noise_rad,
            "noise_rad_s": MOCK.noise_rad_s,
            "drop_probability": MOCK.drop_probability,
        }
    recorded = {}
    if record is not None:
        size = record.path.stat().st_size
        recorded = {"record": {"queued": record.queued, "dropped": record.dropped, "file_bytes": size}}
    return {
        "gc": gc_mode,
        "recording": args.record_to is not None,
        "viewing": args.with_view,
        **recorded,
        **viewed,
        "started": started,
        "load_average_1_5_15": load_before,
        "load_average_1_5_15_after": load_average(),
        "config": config_row,
        **({"rtde": sim_info} if rtde else {}),
        "measured": measured,
        "meets_targets": meets_targets(measured),
        "result": result.to_dict(),
        "jitter_cycles_over_us": {str(t): int(np.sum(jitter_us > t)) for t in (50, 100, 250, 500, 1000, 2000)},
        "slowest_cycles": [
            {
                "index": int(k),
                "cycle_time_us": round(1e6 * series.cycle_time_s[k], 1),
                "step_us": round(1e6 * series.step_s[k], 1),
                "jitter_us": round(1e6 * series.jitter_s[k], 1),
            }
            for k in slowest
        ],
        "latest_starts": [{"index": int(k), "jitter_us": round(1e6 * series.jitter_s[k], 1)} for k in latest],
        "gc_collections_during_run": gc_collections,
        "work": {
            "targets_reached": retarget.reached,
            "target_timeouts": retarget.timeouts,
            "median_reach_s": (float(np.median(retarget.reach_cycles)) / 500.0) if retarget.reach_cycles else None,
        },
        "warm_up": {"wall_s": round(warm_s, 3), "outcome": warm.outcome, "loop_warm_up_s": round(loop.warm_up_s, 4)},
    }


def meets_targets(measured: dict[str, Any]) -> dict[str, bool]:
    """Whether ``measured`` (one run's figures or a setting's medians) meets each of :data:`TARGETS`."""
    failed, p99 = measured["failed_periods_percent"], measured["jitter_p99_us"]
    return {
        "failed_periods": failed is not None and failed <= TARGETS["failed_periods_percent_max"],
        "jitter_p99": p99 is not None and p99 <= TARGETS["jitter_p99_us_max"],
    }


def medians(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The median of each measured figure over ``rows``, an odd number of runs: the middle value, so one that was
    measured (``None`` where a run has none)."""
    if len(rows) % 2 != 1:
        raise ValueError(f"the median needs an odd number of runs. Got: {len(rows)}")
    out: dict[str, Any] = {}
    for key in rows[0]["measured"]:
        values = [row["measured"][key] for row in rows]
        out[key] = None if any(v is None for v in values) else sorted(values)[len(values) // 2]
    return out


def record_cost(median: dict[str, dict[str, Any]], suffix: str = "+record") -> dict[str, Any]:
    """Per GC setting, the medians with recording (``suffix``: :data:`RECORDING`, or :data:`VIEWING` for the view
    with recording) minus those without, and whether they are within :data:`RECORD_LIMITS`."""
    out: dict[str, Any] = {}
    for setting, on in median.items():
        if not setting.endswith(suffix):
            continue
        gc_mode = setting.removesuffix(suffix)
        off = median[gc_mode]
        delta = {
            key: None if on[key] is None or off[key] is None else round(on[key] - off[key], 4)
            for key in ("missed_deadlines_percent_of_cycles", "failed_periods_percent", "jitter_p99_us")
        }
        missed, p99 = delta["missed_deadlines_percent_of_cycles"], delta["jitter_p99_us"]
        out[gc_mode] = {
            "with_minus_without": delta,
            "within_limits": {
                "missed_deadlines": missed is not None and abs(missed) <= RECORD_LIMITS["missed_deadlines_pp_max"],
                "jitter_p99": p99 is not None and abs(p99) <= RECORD_LIMITS["jitter_p99_us_max"],
            },
        }
    return out


#: The suffix of a setting measured with recording on (``--record``), and with the view and recording (``--view``).
RECORDING = "+record"
VIEWING = "+view+record"


def free_port() -> int:
    """A TCP port free on the loopback interface now (for the live view's server)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def run_in_child(args: argparse.Namespace, setting: str, row_path: Path) -> dict[str, Any]:
    """One run in a fresh Python process (``--one-run``), as a user's program starts; its JSON row. ``setting``
    is a GC setting, with :data:`RECORDING` appended for a recorded run."""
    gc_mode = setting.removesuffix(VIEWING).removesuffix(RECORDING)
    record = ("--record-to", str(row_path.with_suffix(".mcap"))) if setting.endswith(RECORDING) else ()
    if setting.endswith(VIEWING):
        record = (*record, "--with-view")
    command = [
        sys.executable,
        str(Path(__file__).resolve()),
        *("--duration", str(args.duration), "--seed", str(args.seed), "--spin-us", str(args.spin_us)),
        *("--target-timeout", str(args.target_timeout), "--backend", args.backend),
        *("--gc", gc_mode, "--one-run", str(row_path), *record),
    ]
    done = subprocess.run(command, check=False)
    if not row_path.exists():
        raise RuntimeError(f"the {gc_mode!r} run wrote no results (exit status {done.returncode}): {command}")
    return json.loads(row_path.read_text())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="each timed run [s] (default 60)")
    parser.add_argument("--runs", type=int, default=3, help="runs per GC setting, odd (default 3)")
    parser.add_argument("--seed", type=int, default=1001, help="scene seed (below 2**31: not an evaluation seed)")
    parser.add_argument("--spin-us", type=float, default=300.0, help="spin this long before each deadline [us]")
    parser.add_argument(
        "--gc", choices=tuple(GC_SETTINGS), default="both", help="garbage collector (both: default and freeze)"
    )
    parser.add_argument("--target-timeout", type=float, default=8.0, help="next target after this long [s]")
    parser.add_argument("--backend", choices=("mock", "rtde"), default="mock", help="MockBackend or the hil RTDE path")
    parser.add_argument("--out", type=Path, default=None, help="results/loop.json (mock), results/loop_rtde.json")
    parser.add_argument("--record", action="store_true", help="each setting without and with recording (MCAP)")
    parser.add_argument("--one-run", type=Path, default=None, help=argparse.SUPPRESS)  # a child: one run -> this file
    parser.add_argument("--record-to", type=Path, default=None, help=argparse.SUPPRESS)  # a child: record to this
    parser.add_argument(
        "--view", action="store_true", help="each setting without and with the live view (a headless page) + recording"
    )
    parser.add_argument("--with-view", action="store_true", help=argparse.SUPPRESS)  # a child: view and page
    args = parser.parse_args(argv)

    if args.one_run is not None:
        if args.gc == "both":
            parser.error("--one-run needs a single --gc setting")
        row = measure(args, args.gc)
        args.one_run.write_text(json.dumps(row, indent=1) + "\n")
        return 0 if row["result"]["outcome"] in NORMAL_OUTCOMES else 1
    if not (args.runs >= 1 and args.runs % 2 == 1):
        parser.error(f"--runs must be odd and >= 1 (the median is one of the runs). Got: {args.runs}")
    name = "loop_rtde" if args.backend == "rtde" else "loop"
    if args.record and args.view:
        parser.error("--record and --view measure apart: choose one")
    mode = "_record" if args.record else "_view" if args.view else ""
    out = args.out if args.out is not None else RESULTS / f"{name}{mode}.json"

    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    before = machine(cpu_model=True)
    code = code_state()
    settings = GC_SETTINGS[args.gc]
    if args.record or args.view:  # each GC setting without and with recording (and the view), alternately
        suffix = RECORDING if args.record else VIEWING
        settings = tuple(s for gc_mode in settings for s in (gc_mode, gc_mode + suffix))
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.runs):
            for setting in settings:  # alternately, so all settings see the same moments of a shared machine
                row = run_in_child(args, setting, Path(tmp) / f"run{len(runs)}.json")
                runs.append({"run": len(runs), "setting": setting, **row})
                print(
                    f"run {len(runs)}/{args.runs * len(settings)} ({setting}, {k + 1}/{args.runs}): "
                    f"{json.dumps(row['measured'])}; load {row['load_average_1_5_15']} -> "
                    f"{row['load_average_1_5_15_after']}; outcome {row['result']['outcome']}",
                    flush=True,
                )

    median = {setting: medians([r for r in runs if r["setting"] == setting]) for setting in settings}
    where = (
        "over the hil RTDE path (URRTDEBackend(control=True), ur-rtde 1.6.5, hil.ur_sim in a child process)"
        if args.backend == "rtde"
        else "on MockBackend"
    )
    report = {
        "benchmark": f"ControlLoop at 500 Hz in real time {where}, full controller (hybrid, obstacle policy)",
        "command": " ".join(["python benchmarks/bench_loop.py", *(sys.argv[1:] if argv is None else argv)]),
        "started": started,
        "machine": {**before, "load_average_1_5_15_after": load_average()},
        "code": code,
        "config": {
            **runs[0]["config"],
            "settings": list(settings),
            "runs_per_setting": args.runs,
            "order": [r["setting"] for r in runs],
            "process": "each run a fresh Python process",
        },
        "targets": TARGETS,
        "median": median,
        "meets_targets": {gc_mode: meets_targets(m) for gc_mode, m in median.items()},
        **({"record_limits": RECORD_LIMITS, "record_cost": record_cost(median)} if args.record else {}),
        **({"view_limits": RECORD_LIMITS, "view_cost": record_cost(median, VIEWING)} if args.view else {}),
        "runs": [{key: value for key, value in r.items() if key != "config"} for r in runs],  # config: above
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    shown = ("median", "meets_targets", "record_cost", "view_cost")
    print(json.dumps({key: report[key] for key in shown if key in report}, indent=1))
    print(f"wrote {out}")
    return 0 if all(r["result"]["outcome"] in NORMAL_OUTCOMES for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
