"""The fixed-rate control loop: read, step, guard, send, once per period, and a clean stop whatever happens.

One cycle of :meth:`ControlLoop.step_once` (period ``T = 1 / rate_hz``, deadline ``t_k = t_0 + k T``):

1. wait for ``t_k`` (the clock: :class:`~ippo_ctrl.hardware.RealClock` sleeps, then spins;
   :class:`~ippo_ctrl.hardware.SimulatedClock` jumps);
2. ``state = backend.read_state()``. The state is *fresh* when it is finite and its timestamp is later than
   the last fresh one's. The **stale-state watchdog** ends the run after ``max_stale_cycles`` cycles in a row
   without a fresh state; until then the controller gets what came (it integrates its own command and
   checks the state against it, so a few stale states are harmless; a non-finite one starts its own stop);
3. ``command = controller.step(state)``; a ``"fault"`` status (the controller's stop failed its guard) ends
   the run without sending;
4. the **continuity guard** (:class:`~ippo_ctrl.hardware.guard.CommandGuard`) checks the command against the
   limits and the last one sent; a failure ends the run without sending it;
5. ``backend.send(command)``;
6. **deadline accounting**: the cycle *missed its deadline* when its command left after ``t_k + T``;
   ``max_missed_in_row`` misses in a row end the run (an overrun). After an overrun the loop waits for the
   next period boundary and drops the periods that have begun (:attr:`LoopStats.skipped_periods`): it never
   sends a burst of commands to catch up; a cycle only slightly late (under :data:`LATE_START_FRACTION` of a
   period) starts at once. Missed deadlines and skipped periods are both *failed periods*
   (:attr:`LoopStats.failed_periods`); lateness runs against the absolute schedule across skipped periods, so
   an overrun shows in the next cycle's (:attr:`LoopStats.jitter_s`).

A command with status ``"stopped"`` (the controller brought the arm to rest after its own stop, whose reason
is in ``command.diagnostics.reason``) ends the run too (``end_on_controller_stop``): the controller streams
its controlled stop to the end, then the loop hands over.

**Every run ends with** ``backend.stop()``: the robot's own controlled stop (UR ``stopJ``, CiA 402 quick
stop), whatever ended it: the duration, the ``until`` callback, a fault of the loop, or an exception in the
backend, the controller or the callback. No exception leaves a cycle: each becomes the run's end, kept in
:attr:`LoopResult.exception`. ``KeyboardInterrupt`` (and any other ``BaseException``) stops the robot too,
leaves its :class:`LoopResult` in :attr:`ControlLoop.result`, and is then raised again. If ``stop`` itself
fails (the link is gone: the robot's watchdog must stop it), :attr:`LoopResult.stop_error` says so.

**Observers** (:mod:`ippo_ctrl.hardware.events`) watch a run: the :class:`~ippo_ctrl.hardware.events.EventLog`
logs its events to the ``ippo_ctrl`` logger; ``record="run.mcap"`` adds a telemetry recorder
(:class:`ippo_ctrl.view.record.Recorder`, the ``record`` extra), which queues each cycle for a thread of its own
and closes the file when the run ends, however it ends; ``view=True`` (or a
:class:`ippo_ctrl.view.live.LiveView`, the ``view`` extra) shows the run in the browser, from a thread of its own,
and hands what is dragged there to the controller between two cycles, on the loop's thread.

The cycle and the types that report on it (:class:`LoopStats`, :class:`LoopResult`) share this module, a little
over 600 lines: what the cycle counts and what each count means are read side by side.
"""

from __future__ import annotations

import math
import os
from array import array
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from ippo_ctrl.control import Controller, JointCommand, RobotState
from ippo_ctrl.exceptions import ConfigurationError
from ippo_ctrl.hardware.backend import Backend, BackendHealth
from ippo_ctrl.hardware.clock import Clock, RealClock
from ippo_ctrl.hardware.events import EventLog, LoopCycle, LoopObserver, Observers
from ippo_ctrl.hardware.guard import CommandGuard

#: How a run can end. ``completed`` and ``until`` are the normal ends; every other one is a fault.
OUTCOMES = (
    "completed",  # the duration or cycle count ran out, or finish() was called
    "until",  # the until callback asked to end
    "controller_stopped",  # the controller stopped the arm on its own (reason in LoopResult.reason)
    "controller_fault",  # the controller's stop failed its final guard (status "fault")
    "controller_error",  # Controller.step raised
    "stale_state",  # the watchdog: no fresh state for max_stale_cycles cycles
    "discontinuity",  # the continuity guard refused a command
    "overrun",  # max_missed_in_row deadlines missed in a row
    "backend_error",  # connect, read_state or send raised
    "error",  # anything else raised (the until callback, ...)
    "interrupted",  # KeyboardInterrupt or another BaseException (raised again after the stop)
)
NORMAL_OUTCOMES = ("completed", "until")
#: A cycle that can start at most this fraction of a period after its deadline starts at once; a later one
#: (after an overrun) waits for the next period boundary, and the periods in between are dropped.
LATE_START_FRACTION = 0.25


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


@dataclass(frozen=True)
class LoopConfig:
    """Watchdog, guard and shutdown settings of a :class:`ControlLoop`.

    Attributes:
        max_stale_cycles: End the run after this many cycles in a row without a fresh state (5 cycles =
            10 ms at 500 Hz; libfranka tolerates 3 lost packets, MoveIt Servo stops after 100 ms).
        max_missed_in_row: End the run after this many missed deadlines in a row (a UR e-Series slows down
            or protective-stops when servoJ targets arrive late).
        start_tolerance_rad: Largest gap between the first command and the measured positions [rad];
            ``None`` takes the controller's ``tracking_tolerance_rad``.
        guard_rtol: Relative slack of the continuity guard's bounds (rounding only).
        end_on_controller_stop: End the run when the controller reports ``"stopped"`` after a stop of its own.
        warm_up: Before the first run on a :class:`~ippo_ctrl.hardware.RealClock`, call
            ``Controller.warm_up()`` (compiles the safety filter's kernels: seconds on a fresh install, ~0.3 s
            from numba's cache, which would otherwise land in the first cycles). Runs on a simulated clock
            skip it: their time does not depend on it.
    """

    max_stale_cycles: int = 5
    max_missed_in_row: int = 3
    start_tolerance_rad: float | None = None
    guard_rtol: float = 1e-6
    end_on_controller_stop: bool = True
    warm_up: bool = True

    def __post_init__(self) -> None:
        for name in ("max_stale_cycles", "max_missed_in_row"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ConfigurationError(f"LoopConfig.{name} must be an int >= 1. Got: {value!r}")
        tol = self.start_tolerance_rad
        if tol is not None and not (isinstance(tol, int | float) and math.isfinite(tol) and tol > 0):
            raise ConfigurationError(f"LoopConfig.start_tolerance_rad must be None or a number > 0. Got: {tol!r}")
        rtol = self.guard_rtol
        if not (isinstance(rtol, int | float) and math.isfinite(rtol) and 0 <= rtol < 1e-3):
            raise ConfigurationError(f"LoopConfig.guard_rtol must be in [0, 1e-3). Got: {rtol!r}")


class Percentiles(NamedTuple):
    """Median, 99th percentile and maximum of a per-cycle time [s] (``nan`` with no cycles)."""

    p50: float
    p99: float
    max: float

    @classmethod
    def of(cls, values: array) -> Percentiles:
        """The percentiles of ``values`` [s]."""
        if len(values) == 0:
            return cls(math.nan, math.nan, math.nan)
        v = np.frombuffer(values, dtype=float)
        p50, p99 = np.percentile(v, [50, 99])
        return cls(float(p50), float(p99), float(v.max()))

    def to_us(self) -> dict[str, float | None]:
        """The values in [us] for JSON (``None`` when not finite)."""
        return {k: (round(1e6 * v, 3) if math.isfinite(v) else None) for k, v in self._asdict().items()}


@dataclass(frozen=True)
class LoopStats:
    """Timing and freshness over one run.

    Attributes:
        rate_hz: The loop rate [Hz].
        cycles: Cycles whose command was sent.
        missed_deadlines: Of those, cycles whose command left after their deadline ``t_k + T``.
        max_missed_in_row: Most missed deadlines in a row.
        skipped_periods: Periods dropped after overruns (no command was sent in them).
        stale_states: Cycles whose state was not fresh (old timestamp or non-finite).
        max_stale_in_row: Most stale states in a row.
        statuses: Command status -> cycles.
        jitter_s: Start lateness ``t_start - t_j`` [s], ``t_j`` the deadline of the period after the previous
            cycle's: after skipped periods the first skipped one (not the boundary the cycle waited for).
        cycle_time_s: Work per cycle, from its start until its command was sent [s].
        step_s: Time of ``Controller.step`` [s].
        wall_s: Time from the first deadline to the end of the run [s] (on the loop's clock).
    """

    rate_hz: float
    cycles: int
    missed_deadlines: int
    max_missed_in_row: int
    skipped_periods: int
    stale_states: int
    max_stale_in_row: int
    statuses: dict[str, int]
    jitter_s: Percentiles
    cycle_time_s: Percentiles
    step_s: Percentiles
    wall_s: float

    @property
    def missed_fraction(self) -> float:
        """``missed_deadlines / cycles`` (0 without cycles): the sent commands that were late."""
        return self.missed_deadlines / self.cycles if self.cycles else 0.0

    @property
    def periods(self) -> int:
        """Periods the run went through: ``cycles + skipped_periods``."""
        return self.cycles + self.skipped_periods

    @property
    def failed_periods(self) -> int:
        """Periods that failed: a missed deadline or a skipped period (no command), ``missed + skipped``."""
        return self.missed_deadlines + self.skipped_periods

    @property
    def failed_fraction(self) -> float:
        """``failed_periods / periods`` (0 without periods): the share of periods without a timely command."""
        return self.failed_periods / self.periods if self.periods else 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready values (times in [us])."""
        return {
            "rate_hz": self.rate_hz,
            "cycles": self.cycles,
            "missed_deadlines": self.missed_deadlines,
            "missed_deadlines_percent": round(100.0 * self.missed_fraction, 4),
            "max_missed_in_row": self.max_missed_in_row,
            "skipped_periods": self.skipped_periods,
            "periods": self.periods,
            "failed_periods": self.failed_periods,
            "failed_percent": round(100.0 * self.failed_fraction, 4),
            "stale_states": self.stale_states,
            "max_stale_in_row": self.max_stale_in_row,
            "statuses": dict(self.statuses),
            "jitter_us": self.jitter_s.to_us(),
            "cycle_time_us": self.cycle_time_s.to_us(),
            "step_latency_us": self.step_s.to_us(),
            "wall_s": round(self.wall_s, 6),
        }


@dataclass(frozen=True, eq=False)
class LoopResult:
    """How a run ended.

    Attributes:
        outcome: One of :data:`OUTCOMES`.
        reason: What ended it, in words (the controller's stop reason for ``controller_stopped``).
        exception: The exception that ended it, if one did.
        stats: See :class:`LoopStats`.
        stop_sent: Whether ``backend.stop()`` returned without an error.
        stop_error: Why ``backend.stop()`` failed ('' if it did not).
        controller_stop_reason: ``Controller.stop_reason`` at the end ('' if it was not stopping).
        last_command: The last command sent, or ``None``.
        health: ``backend.health()`` after the stop (``None`` if it raised).
    """

    outcome: str
    reason: str
    exception: BaseException | None
    stats: LoopStats
    stop_sent: bool
    stop_error: str
    controller_stop_reason: str
    last_command: JointCommand | None = field(repr=False)
    health: BackendHealth | None

    @property
    def ok(self) -> bool:
        """Whether the run ended normally (``completed`` or ``until``)."""
        return self.outcome in NORMAL_OUTCOMES

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready values."""
        return {
            "outcome": self.outcome,
            "reason": self.reason,
            "exception": None if self.exception is None else _describe(self.exception),
            "stop_sent": self.stop_sent,
            "stop_error": self.stop_error,
            "controller_stop_reason": self.controller_stop_reason,
            "stats": self.stats.to_dict(),
            "health": None if self.health is None else self.health.to_dict(),
        }


class LoopSeries(NamedTuple):
    """Per-cycle times of the current or last run [s], one entry per completed cycle (copies).

    Attributes:
        jitter_s: Start lateness against the schedule, across skipped periods (:attr:`LoopStats.jitter_s`) [s].
        cycle_time_s: Work from the cycle's start until its command was sent [s].
        step_s: Time of ``Controller.step`` [s].
    """

    jitter_s: np.ndarray
    cycle_time_s: np.ndarray
    step_s: np.ndarray


class ControlLoop:
    """Runs ``controller`` against ``backend`` at ``rate_hz``; see the module docs.

    Args:
        controller: The controller (its ``control_rate_hz`` must be ``rate_hz``: it integrates at that period).
        backend: The robot; connected by :meth:`start` if it is not.
        rate_hz: The loop rate [Hz] (500: the UR e-Series servo rate).
        config: See :class:`LoopConfig`.
        clock: :class:`~ippo_ctrl.hardware.RealClock` (default) or a
            :class:`~ippo_ctrl.hardware.SimulatedClock` for tests.
        record: An MCAP file to record each run into (rewritten by each run), or a
            :class:`~ippo_ctrl.view.record.Recorder` the caller closes; ``None`` records nothing.
        observers: More observers of each run (:class:`~ippo_ctrl.hardware.events.LoopObserver`), called after
            the event log and before the recorder.
        view: A live view (:class:`~ippo_ctrl.view.live.LiveView`, the ``view`` extra), called last, or
            ``True`` for one at ``http://127.0.0.1:8080``; the caller closes it (``loop.view.close()``).

    The per-cycle times of a run stay in memory for :meth:`series` and the percentiles: 24 bytes a cycle
    (43 MB for an hour at 500 Hz). An ``until`` callback runs inside the period, after the send: its time
    delays the next cycle's start.
    """

    def __init__(
        self,
        controller: Controller,
        backend: Backend,
        rate_hz: float = 500.0,
        config: LoopConfig | None = None,
        clock: Clock | None = None,
        record: str | os.PathLike[str] | LoopObserver | None = None,
        observers: Sequence[LoopObserver] = (),
        view: LoopObserver | bool | None = None,
    ) -> None:
        self.config = config = LoopConfig() if config is None else config
        if not isinstance(config, LoopConfig):
            raise ConfigurationError(f"config must be a LoopConfig. Got: {type(config).__name__}")
        if not isinstance(backend, Backend):
            raise ConfigurationError(f"backend must be a Backend. Got: {type(backend).__name__}")
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigurationError(f"rate_hz must be a finite number > 0 [Hz]. Got: {rate_hz!r}")
        controller_rate = controller.config.control_rate_hz
        if abs(rate_hz - controller_rate) > 1e-9 * controller_rate:
            raise ConfigurationError(
                f"rate_hz must be the controller's control_rate_hz = {controller_rate} Hz. Got: {rate_hz}"
            )
        self.controller = controller
        self.backend = backend
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.clock: Clock = RealClock() if clock is None else clock
        tol = config.start_tolerance_rad
        tol = controller.config.tracking_tolerance_rad if tol is None else tol
        self.guard = CommandGuard(controller.limits, self.period_s, tol, config.guard_rtol)
        #: The result of the last run (also after a ``KeyboardInterrupt``), ``None`` before one ended.
        self.result: LoopResult | None = None
        #: The last completed cycle, ``None`` before one.
        self.last_cycle: LoopCycle | None = None
        self._phase = "idle"  # idle -> running -> ended (start() runs again)
        self._warm = not (config.warm_up and isinstance(self.clock, RealClock))
        #: How long ``Controller.warm_up()`` took before the first run [s] (``nan`` if it did not run).
        self.warm_up_s = math.nan
        if isinstance(record, str | os.PathLike):
            from ippo_ctrl.view.record import Recorder  # the record extra

            record = Recorder(record, close_on_end=True)
        if view is True:
            from ippo_ctrl.view.live import LiveView  # the view extra

            view = LiveView()
        #: The live view (``view=``), ``None`` without one.
        self.view: LoopObserver | None = view or None
        # The view comes last: an edit it applies takes effect in the next cycle, which the recorder records.
        extra = [o for o in (record, self.view) if o is not None]
        self.observers = Observers([EventLog(), *observers, *extra])

    # -- run state --------------------------------------------------------------------------------------------

    @property
    def running(self) -> bool:
        """Whether a run has started and not ended."""
        return self._phase == "running"

    def start(self) -> bool:
        """Begin a run: connect the backend if needed, reset the controller (it starts from the first measured
        state), the guard and the statistics; the first deadline is now. A run under way is ended first
        (``completed``, the robot commanded to stop). Returns whether it started (a failed connect ends the
        run at once, in :attr:`result`)."""
        if self._phase == "running":
            self._end("completed", "a new run was started")
        self._phase = "running"
        self.result, self.last_cycle = None, None
        self._cycles = self._missed = self._missed_row = self._max_missed_row = self._skipped = 0
        self._stale = self._stale_row = self._max_stale_row = 0
        self._statuses: Counter[str] = Counter()
        self._jitter, self._cycle_time, self._step = array("d"), array("d"), array("d")
        self._last_fresh_t = -math.inf
        self._last_command: JointCommand | None = None
        self.guard.reset()
        if not self._warm:
            self._warm = True
            try:
                self.warm_up_s = float(self.controller.warm_up())
            except Exception as exc:
                self._t0 = self._deadline = self._due = self.clock.now()
                self._end("controller_error", f"Controller.warm_up raised {_describe(exc)}", exc)
                return False
        self.controller.reset()
        try:
            connect = not self.backend.health().connected
            if connect:
                self.backend.connect()
        except Exception as exc:
            self._t0 = self._deadline = self._due = self.clock.now()
            self._end("backend_error", f"connect failed: {_describe(exc)}", exc)
            return False
        self.observers.start(self.controller, self.rate_hz, connect)
        self._t0 = self._deadline = self._due = self.clock.now()
        return True

    def series(self) -> LoopSeries:
        """The per-cycle times of the current or last run (see :class:`LoopSeries`); empty before one."""
        if self._phase == "idle":
            empty = np.zeros(0)
            return LoopSeries(empty, empty.copy(), empty.copy())
        return LoopSeries(*(np.array(a, dtype=float) for a in (self._jitter, self._cycle_time, self._step)))

    def finish(self, reason: str = "finished by the caller") -> LoopResult:
        """End the run now (``completed``): stop the robot and return the result (the last one if ended)."""
        if self.running:
            self._end("completed", reason)
        if self.result is None:
            raise ConfigurationError("finish() needs a run: call start(), step_once() or run() first")
        return self.result

    def _end(self, outcome: str, reason: str, exc: BaseException | None = None) -> bool:
        """End the run: ``backend.stop()``, then the result. Returns False (for ``step_once``)."""
        if self._phase != "running":
            return False
        self._phase = "ended"
        stop_error = ""
        try:
            self.backend.stop()
        except Exception as stop_exc:
            stop_error = _describe(stop_exc)
        try:
            health: BackendHealth | None = self.backend.health()
        except Exception:
            health = None
        stats = LoopStats(
            rate_hz=self.rate_hz,
            cycles=self._cycles,
            missed_deadlines=self._missed,
            max_missed_in_row=self._max_missed_row,
            skipped_periods=self._skipped,
            stale_states=self._stale,
            max_stale_in_row=self._max_stale_row,
            statuses=dict(self._statuses),
            jitter_s=Percentiles.of(self._jitter),
            cycle_time_s=Percentiles.of(self._cycle_time),
            step_s=Percentiles.of(self._step),
            wall_s=self.clock.now() - self._t0,
        )
        self.result = LoopResult(
            outcome=outcome,
            reason=reason,
            exception=exc,
            stats=stats,
            stop_sent=not stop_error,
            stop_error=stop_error,
            controller_stop_reason=self.controller.stop_reason,
            last_command=self._last_command,
            health=health,
        )
        self.observers.end(self.result)
        return False

    # -- the cycle --------------------------------------------------------------------------------------------

    def step_once(self) -> bool:
        """Wait for the next deadline and run one cycle (see the module docs); starts a run if none is under
        way (not after one ended: call :meth:`start` for a new one). Returns whether the run goes on; when it
        has ended, :attr:`result` holds how."""
        if self._phase == "idle":
            self.start()
        if self._phase != "running":
            return False
        try:
            return self._cycle()
        except Exception as exc:  # the loop's own code: still never escapes
            return self._end("error", f"the loop failed: {_describe(exc)}", exc)
        except BaseException as exc:
            self._end("interrupted", f"interrupted: {_describe(exc)}", exc)
            raise

    def _cycle(self) -> bool:
        clock, cfg, period = self.clock, self.config, self.period_s
        deadline = self._deadline
        clock.sleep_until(deadline)
        t_start = clock.now()
        try:
            state = self.backend.read_state()
        except Exception as exc:
            return self._end("backend_error", f"read_state failed: {_describe(exc)}", exc)
        fresh = self._fresh(state)
        if fresh:
            self._stale_row = 0
        else:
            self._stale += 1
            self._stale_row += 1
            self._max_stale_row = max(self._max_stale_row, self._stale_row)
            if self._stale_row >= cfg.max_stale_cycles:
                return self._end(
                    "stale_state",
                    f"no fresh state for {self._stale_row} cycles (last fresh t = {self._last_fresh_t:.6g} s, "
                    f"read t = {_time_of(state)})",
                )
        t_step = clock.now()
        try:
            command = self.controller.step(state)
        except Exception as exc:
            return self._end("controller_error", f"Controller.step raised {_describe(exc)}", exc)
        step_s = clock.now() - t_step
        if command.status == "fault":
            return self._end("controller_fault", f"controller fault: {command.diagnostics.reason}")
        problem = self.guard.check(command, state)
        if problem:
            return self._end("discontinuity", f"continuity guard: {problem}")
        try:
            self.backend.send(command)
        except Exception as exc:
            return self._end("backend_error", f"send failed: {_describe(exc)}", exc)
        t_sent = clock.now()
        self.guard.accept(command)
        self._last_command = command
        index = self._cycles
        self._cycles += 1
        self._statuses[command.status] += 1
        jitter_s = t_start - self._due  # against the schedule: across skipped periods
        self._jitter.append(jitter_s)
        self._cycle_time.append(t_sent - t_start)
        self._step.append(step_s)
        missed = t_sent > deadline + period
        self.last_cycle = cycle = LoopCycle(
            index, deadline - self._t0, state, command, fresh, jitter_s, t_sent - t_start, step_s, missed
        )
        self.observers.cycle(cycle)
        if missed:
            self._missed += 1
            self._missed_row += 1
            self._max_missed_row = max(self._max_missed_row, self._missed_row)
            if self._missed_row >= cfg.max_missed_in_row:
                return self._end(
                    "overrun",
                    f"{self._missed_row} deadlines missed in a row (the last cycle took "
                    f"{1e3 * (t_sent - t_start):.3f} ms of a {1e3 * period:.3f} ms period)",
                )
        else:
            self._missed_row = 0
        if command.status == "stopped" and cfg.end_on_controller_stop:
            return self._end("controller_stopped", f"controller stopped: {command.diagnostics.reason}")
        # The next deadline. A little late (< LATE_START_FRACTION of a period): start at once. Later (an overrun):
        # drop the periods that have begun and wait for the next boundary (never a burst to catch up).
        deadline += period
        self._due = deadline
        late = clock.now() - deadline
        if late > LATE_START_FRACTION * period:
            skip = math.ceil(late / period)
            deadline += skip * period
            self._skipped += skip
        self._deadline = deadline
        return True

    def _fresh(self, state: RobotState) -> bool:
        """Finite, and later than the last fresh state (updates the last fresh time)."""
        try:
            t = float(state.t)
            # inf - inf and NaN both give NaN; a sum of finite floats is finite unless it overflows.
            total = t + sum(np.asarray(state.q, dtype=float).tolist()) + sum(np.asarray(state.qd, dtype=float).tolist())
        except (AttributeError, TypeError, ValueError):
            return False
        if math.isfinite(total) and t > self._last_fresh_t:
            self._last_fresh_t = t
            return True
        return False

    # -- runs -------------------------------------------------------------------------------------------------

    def run(
        self,
        duration_s: float | None = None,
        until: Callable[[LoopCycle], bool] | None = None,
        max_cycles: int | None = None,
    ) -> LoopResult:
        """Run until ``duration_s`` [s] have passed on the loop's clock, ``max_cycles`` cycles have run,
        ``until(cycle)`` returns true (called after each completed cycle), or a fault ends it; with none of
        the three it runs until a fault or a ``KeyboardInterrupt``. The robot is commanded to stop at the
        end in every case (see the module docs). Returns the :class:`LoopResult` (also in :attr:`result`);
        a ``KeyboardInterrupt`` is raised again after the stop."""
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
            raise ConfigurationError(f"duration_s must be None or a finite number > 0 [s]. Got: {duration_s!r}")
        if max_cycles is not None and not (isinstance(max_cycles, int) and max_cycles >= 1):
            raise ConfigurationError(f"max_cycles must be None or an int >= 1. Got: {max_cycles!r}")
        try:
            if not self.start():
                return self._result()
            end_s = None if duration_s is None else self._t0 + duration_s - 0.5 * self.period_s
            while True:
                if end_s is not None and self._deadline >= end_s:
                    self._end("completed", f"ran {duration_s} s")
                    break
                if max_cycles is not None and self._cycles >= max_cycles:
                    self._end("completed", f"ran {max_cycles} cycles")
                    break
                if not self.step_once():
                    break
                if until is not None and self.last_cycle is not None:
                    try:
                        done = until(self.last_cycle)
                    except Exception as exc:
                        self._end("error", f"the until callback raised {_describe(exc)}", exc)
                        break
                    if done:
                        self._end("until", "the until callback ended the run")
                        break
        except BaseException as exc:
            self._end("interrupted", f"interrupted: {_describe(exc)}", exc)  # no-op if the run has ended
            raise
        return self._result()

    def _result(self) -> LoopResult:
        if self.result is None:  # every way out of a run sets it
            raise RuntimeError("ControlLoop: the run ended without a result")
        return self.result


def _time_of(state: object) -> str:
    try:
        return f"{float(state.t):.6g} s"  # type: ignore[attr-defined]
    except (AttributeError, TypeError, ValueError):
        return "unreadable"


__all__ = [
    "NORMAL_OUTCOMES",
    "OUTCOMES",
    "ControlLoop",
    "LoopConfig",
    "LoopCycle",
    "LoopResult",
    "LoopSeries",
    "LoopStats",
    "Percentiles",
]
