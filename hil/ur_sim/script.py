"""The script port (30003) and ur-rtde's control script, emulated.

URScript text is read until a complete top-level program (``def name():`` ... ``end``) has arrived, which then
replaces the running program (:meth:`URSimulator.run_program`; the text is kept in
:attr:`URSimulator.last_script`). URScript is not interpreted: ur-rtde's ``rtde_control`` program is recognised
by its name and emulated by :class:`ControlScript` (the register handshake, servoJ, speedJ, servoStop,
speedStop, stopJ/stopL, setWatchdog and its watchdog, stopScript, and a few commands without motion); any other
program is kept but not run. While a program runs, ``robot_status_bits`` has bit 1 (program running) and
``runtime_state`` is PLAYING (2); the dashboard's ``running``/``programState`` agree, and its ``stop`` ends it.
"""

from __future__ import annotations

import math
import re
from typing import TYPE_CHECKING

import numpy as np

from hil.ur_sim.arm import CONTROL_PERIOD_S, PROGRAM_STOP_DECELERATION_RAD_S2, ServoArm
from hil.ur_sim.rtde import _Client

if TYPE_CHECKING:
    from hil.ur_sim.simulator import URSimulator

#: Values of ``output_int_register_0`` (+ offset) that the control script writes: ready for a command, done.
SCRIPT_READY = 1
SCRIPT_DONE = 2
#: Command codes of ur-rtde's control script (``input_int_register_0`` + offset) that are emulated.
CMD_NONE = 0
CMD_SPEEDJ = 9
CMD_SERVOJ = 11
CMD_SPEED_STOP = 15
CMD_SERVO_STOP = 16
CMD_SET_PAYLOAD = 17
CMD_FORCE_MODE_SET_DAMPING = 20
CMD_FORCE_MODE_SET_GAIN_SCALING = 21
CMD_GET_STEPTIME = 26
CMD_SET_TCP = 29
CMD_PROTECTIVE_STOP = 31
CMD_STOPL = 33
CMD_STOPJ = 34
CMD_SET_WATCHDOG = 35
CMD_IS_STEADY = 47
CMD_STOP_SCRIPT = 255
#: Names of the emulated command codes (for logs and :attr:`ControlScript.commands`).
SCRIPT_COMMANDS: dict[int, str] = {
    CMD_SPEEDJ: "speedJ",
    CMD_SERVOJ: "servoJ",
    CMD_SPEED_STOP: "speedStop",
    CMD_SERVO_STOP: "servoStop",
    CMD_SET_PAYLOAD: "setPayload",
    CMD_FORCE_MODE_SET_DAMPING: "forceModeSetDamping",
    CMD_FORCE_MODE_SET_GAIN_SCALING: "forceModeSetGainScaling",
    CMD_GET_STEPTIME: "getStepTime",
    CMD_SET_TCP: "setTcp",
    CMD_PROTECTIVE_STOP: "triggerProtectiveStop",
    CMD_STOPL: "stopL",
    CMD_STOPJ: "stopJ",
    CMD_SET_WATCHDOG: "setWatchdog",
    CMD_IS_STEADY: "isSteady",
    CMD_STOP_SCRIPT: "stopScript",
}
#: Commands the script processes every loop iteration and answers with "ready" (ur-rtde does not wait for
#: "done"); the script's list, restricted to the emulated ones.
REALTIME_COMMANDS = frozenset({CMD_SPEEDJ, CMD_SERVOJ, CMD_GET_STEPTIME})
#: Commands that move the arm (they need a :class:`ServoArm` as the simulator's source).
MOTION_COMMANDS = frozenset({CMD_SERVOJ, CMD_SPEEDJ, CMD_SERVO_STOP, CMD_SPEED_STOP, CMD_STOPJ, CMD_STOPL})
#: Commands accepted without an effect on the simulated arm (payload, TCP, force-mode tuning).
NO_EFFECT_COMMANDS = frozenset(
    {CMD_SET_PAYLOAD, CMD_FORCE_MODE_SET_DAMPING, CMD_FORCE_MODE_SET_GAIN_SCALING, CMD_SET_TCP}
)
#: The name of ur-rtde's control program (its first line is ``def rtde_control():``).
CONTROL_SCRIPT_NAME = "rtde_control"
_PROGRAM_START = re.compile(r"^def\s+(\w+)\s*\(\s*\)\s*:", re.MULTILINE)
_PROGRAM_END = re.compile(r"^end[ \t]*(?:#[^\n]*)?$", re.MULTILINE)
_INT_OFFSET = re.compile(r"# int register offset\n\s*(\d+)")
_FLOAT_OFFSET = re.compile(r"# float register offset\n\s*(\d+)")


def split_programs(text: str) -> tuple[list[tuple[str, str]], str]:
    """The complete top-level programs (``def name():`` ... ``end`` at column 0) in ``text``, as
    ``(name, program text)``, and the text after the last one (an incomplete program so far)."""
    programs: list[tuple[str, str]] = []
    rest = text
    while True:
        start = _PROGRAM_START.search(rest)
        if start is None:
            return programs, rest
        end = _PROGRAM_END.search(rest, start.end())
        if end is None:
            return programs, rest[start.start() :]
        programs.append((start.group(1), rest[start.start() : end.end()] + "\n"))
        rest = rest[end.end() :].lstrip("\n")


class ControlScript:
    """What ur-rtde's URScript (``rtde_control``) does with the RTDE registers, in Python.

    The register protocol (all numbers plus the register offset the script was uploaded with, 0 or 24):

    * the script's main loop reads the command code in ``input_int_register_0`` and answers in
      ``output_int_register_0``: ``1`` ready, ``2`` done;
    * "real-time" commands (:data:`REALTIME_COMMANDS`: servoJ, speedJ, getStepTime) are applied every loop and
      answered with ready; ur-rtde sends the next one as soon as it sees ready;
    * any other command runs once (``executing``) to its end, which may take time (a stop lasts until the arm
      is at rest), then the script writes done; it runs again only after the client has cleared the command
      register (code 0), which makes the script write ready;
    * ``255`` (stopScript) ends the script without writing done.

    Arguments come in the input double registers (servoJ: q in 0-5, speed 6, acceleration 7, ``t`` 8,
    lookahead 9, gain 10; speedJ: qd in 0-5, acceleration 6, time 7; stops: deceleration in 0, ``async`` in
    int register 1; setWatchdog: minimum frequency in 0). Invalid servo arguments and commands that are not
    emulated are runtime errors: the program stops (as a URScript runtime error stops a real program), with
    the reason in :attr:`error`.

    The script runs in the simulator: :meth:`step` is called for every input package that carries the
    command register, :meth:`tick` every controller cycle (it finishes blocking commands and runs the RTDE
    watchdog set by setWatchdog: no input package with the command register for ``1 / min_frequency`` s
    stops the program, the watchdog action ``"stop"``).
    """

    def __init__(self, sim: URSimulator, text: str) -> None:
        self.sim = sim
        self.text = text
        int_offset = _INT_OFFSET.search(text)
        float_offset = _FLOAT_OFFSET.search(text)
        self.int_offset = int(int_offset.group(1)) if int_offset else 0
        self.float_offset = int(float_offset.group(1)) if float_offset else 0
        self.running = True
        self.executing = False
        #: When [controller s] the blocking command under way ends (``None``: none).
        self.busy_until: float | None = None
        self.error = ""
        self.end_reason = ""
        #: How often each command code was processed (realtime commands once per package).
        self.commands: dict[int, int] = {}
        self.watchdog_period_s: float | None = None
        self.last_command_input_s = sim.now()

    # -- registers ----------------------------------------------------------------------------------------------

    @property
    def command_register(self) -> str:
        """The input register that carries the command code."""
        return f"input_int_register_{self.int_offset}"

    def command(self) -> int:
        """The command code in the command register now."""
        return self._in_int(0)

    def _in_int(self, k: int) -> int:
        return int(self.sim.inputs.get(f"input_int_register_{k + self.int_offset}", 0))  # type: ignore[call-overload]

    def _in_double(self, k: int) -> float:
        return float(self.sim.inputs.get(f"input_double_register_{k + self.float_offset}", 0.0))  # type: ignore[arg-type]

    def _out_int(self, k: int, value: int) -> None:
        self.sim._registers[f"output_int_register_{k + self.int_offset}"] = int(value)

    def _out_double(self, k: int, value: float) -> None:
        self.sim._registers[f"output_double_register_{k + self.float_offset}"] = float(value)

    def signal_ready(self) -> None:
        """``output_int_register_0 = 1``."""
        self._out_int(0, SCRIPT_READY)

    def signal_done(self) -> None:
        """``output_int_register_0 = 2``."""
        self._out_int(0, SCRIPT_DONE)

    # -- the main loop ------------------------------------------------------------------------------------------

    def start(self) -> None:
        """The script's start: reset the async progress register, then ready."""
        self._out_int(2, 1 << 16)  # reset_async_progress(): change count 1, no operation running
        self.signal_ready()

    def step(self, now_s: float) -> None:
        """One pass of the script's main loop over the current command register."""
        if not self.running or self.busy_until is not None:
            return
        cmd = self._in_int(0)
        if cmd in REALTIME_COMMANDS:
            self._process(cmd, now_s)
            if self.running:
                self.signal_ready()
        elif cmd == CMD_NONE:
            self.executing = False
            self.signal_ready()
        elif not self.executing:
            self.executing = True
            self._process(cmd, now_s)
            if self.running and self.busy_until is None and cmd != CMD_STOP_SCRIPT:
                self.signal_done()

    def tick(self, now_s: float) -> None:
        """Every controller cycle: finish a blocking command whose motion has ended; the RTDE watchdog."""
        if not self.running:
            return
        arm = self.sim.arm
        if self.busy_until is not None and now_s >= self.busy_until and (arm is None or arm.at_rest(now_s)):
            self.busy_until = None
            self.signal_done()
            self.step(now_s)
        period = self.watchdog_period_s
        if period is not None and now_s - self.last_command_input_s > period:
            late = now_s - self.last_command_input_s
            self.end(f"RTDE watchdog: no input on {self.command_register} for {late:.3f} s (> {period:.3f} s)")

    def end(self, reason: str, error: str = "") -> None:
        """The program ends (stopScript, a runtime error, a stop from outside): the arm comes to rest."""
        if not self.running:
            return
        self.running = False
        self.busy_until = None
        self.end_reason = reason
        self.error = self.error or error
        self.sim._say(f"control script ended: {reason}")
        arm = self.sim.arm
        if arm is not None and arm.mode in ("servo", "speed"):
            arm.stop(PROGRAM_STOP_DECELERATION_RAD_S2, self.sim.now())

    def _process(self, cmd: int, now_s: float) -> None:
        self.commands[cmd] = self.commands.get(cmd, 0) + 1
        totals = self.sim.command_counts
        totals[cmd] = totals.get(cmd, 0) + 1
        name = SCRIPT_COMMANDS.get(cmd)
        if cmd not in REALTIME_COMMANDS:
            self.sim._say(f"control script: {name or cmd}")
        arm = self.sim.arm
        if cmd in MOTION_COMMANDS:
            if arm is None:
                self.end("runtime error", f"{name}: the simulator's state source is not a ServoArm")
            else:
                self._motion(cmd, arm, now_s)
        elif cmd == CMD_SET_WATCHDOG:
            frequency = self._in_double(0)
            self.watchdog_period_s = 1.0 / frequency if math.isfinite(frequency) and frequency > 0 else None
            self.last_command_input_s = now_s
        elif cmd == CMD_GET_STEPTIME:
            self._out_double(0, CONTROL_PERIOD_S)
        elif cmd == CMD_IS_STEADY:
            self._out_int(1, int(arm is not None and arm.at_rest(now_s)))
        elif cmd == CMD_PROTECTIVE_STOP:
            self.sim.protective_stop()
        elif cmd == CMD_STOP_SCRIPT:
            self.end("stopScript")
        elif cmd not in NO_EFFECT_COMMANDS:
            self.end("runtime error", f"command {cmd} is not emulated by hil.ur_sim (see hil/README.md)")

    def _motion(self, cmd: int, arm: ServoArm, now_s: float) -> None:
        """servoJ, speedJ and the stops (see the class docs for their registers)."""
        name = SCRIPT_COMMANDS[cmd]
        if cmd == CMD_SERVOJ:
            q = np.array([self._in_double(k) for k in range(6)])
            t, lookahead, gain = self._in_double(8), self._in_double(9), self._in_double(10)
            problem = _servo_problem(q, t, lookahead, gain)
            if problem:
                self.end("runtime error", f"servoj: {problem}")
                return
            arm.servo(q, t, lookahead, gain, now_s)
        elif cmd == CMD_SPEEDJ:
            qd = np.array([self._in_double(k) for k in range(6)])
            acceleration = self._in_double(6)
            if not (np.all(np.isfinite(qd)) and math.isfinite(acceleration) and acceleration > 0):
                self.end("runtime error", f"speedj: bad arguments qd={qd.tolist()}, a={acceleration!r}")
                return
            arm.speed(qd, acceleration, now_s)
        else:
            deceleration = self._in_double(0)
            if not (math.isfinite(deceleration) and deceleration > 0):
                self.end("runtime error", f"{name}: deceleration must be > 0. Got: {deceleration!r}")
                return
            ends = arm.stop(deceleration, now_s)
            asynchronous = cmd in (CMD_STOPJ, CMD_STOPL) and self._in_int(1) == 1
            if not asynchronous:
                self.busy_until = ends


def _servo_problem(q: np.ndarray, t: float, lookahead: float, gain: float) -> str:
    """Why ``servoj(q, t, lookahead_time, gain)`` is a runtime error on a UR ('' if it is not)."""
    if not np.all(np.isfinite(q)):
        return f"q must be finite. Got: {q.tolist()}"
    if not (math.isfinite(t) and t > 0):
        return f"t must be > 0. Got: {t!r}"
    if not (math.isfinite(lookahead) and 0.03 <= lookahead <= 0.2):
        return f"lookahead_time must be in [0.03, 0.2]. Got: {lookahead!r}"
    if not (math.isfinite(gain) and 100 <= gain <= 2000):
        return f"gain must be in [100, 2000]. Got: {gain!r}"
    return ""


class ScriptPortServer:
    """The script port of :class:`~hil.ur_sim.simulator.URSimulator`, which mixes it in (programs run through
    its :meth:`~hil.ur_sim.simulator.URSimulator.run_program`)."""

    def _serve_script(self, client: _Client) -> None:
        """Read URScript text; every complete top-level program (``def name():`` ... ``end``) runs (see
        :meth:`run_program`). Nothing is sent back (a real controller streams its real-time state here)."""
        buffer = ""
        while self._running and not client.closed.is_set():
            chunk = client.sock.recv(65536)
            if not chunk:
                if buffer.strip():
                    self._say(f"script port: {len(buffer)} characters without a complete program, ignored")
                return
            buffer += chunk.decode(errors="replace")
            programs, buffer = split_programs(buffer)
            for name, text in programs:
                self._say(f"script port: program {name} ({len(text)} characters)")
                self.run_program(text)
