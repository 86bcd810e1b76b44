"""A simulated UR e-Series controller on loopback: RTDE (30004), a minimal dashboard (29999) and the script port
(30003), on which ur-rtde's control script is accepted and emulated.

The unmodified ``ur-rtde`` 1.6.5 interfaces connect to it: ``rtde_receive.RTDEReceiveInterface`` and
``rtde_control.RTDEControlInterface`` (which uploads its URScript and drives the arm through RTDE registers).
Run it with ``python -m hil.ur_sim`` or, from Python next to ``ur-rtde``, in a child process with
:class:`URSimProcess` (``ur-rtde``'s constructors hold the GIL, so a simulator in the same process never
answers).

The parts, one module each:

* :mod:`hil.ur_sim.wire`: the RTDE wire format (package types, header, field types and their packing);
* :mod:`hil.ur_sim.rtde`: the RTDE server (recipes, input packages, the output stream);
* :mod:`hil.ur_sim.dashboard`: the dashboard server;
* :mod:`hil.ur_sim.script`: the script port and ur-rtde's control script, emulated (:class:`ControlScript`);
* :mod:`hil.ur_sim.arm`: the safety state and the simulated arm (:class:`ServoArm`, :class:`IntegratorSource`);
* :mod:`hil.ur_sim.simulator`: :class:`URSimulator`, which composes them, and its fault injection;
* :mod:`hil.ur_sim.process`: :class:`URSimProcess` (the simulator in a child process) and the command line.

Not simulated: URScript itself (only ur-rtde's control script, emulated), the primary/secondary interfaces
(30001/30002) and the real-time state stream of 30003 (nothing is sent back on the script port), the ~10 s
disconnect of a client that does not read. ``hil/README.md`` lists precisely what the emulation covers.
"""

from hil.ur_sim.arm import (
    CONTROL_PERIOD_S,
    JOINT_MODE_RUNNING,
    JOINT_SPEED_LIMIT_RAD_S,
    JOINT_SPEED_TOLERANCE_RAD_S,
    PROGRAM_STOP_DECELERATION_RAD_S2,
    ROBOT_MODE_RUNNING,
    ROBOT_STATUS_POWER_ON,
    ROBOT_STATUS_PROGRAM_RUNNING,
    RUNTIME_STATE_PLAYING,
    RUNTIME_STATE_STOPPED,
    SAFETY_BIT,
    SAFETY_EMERGENCY_STOP,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE_STOP,
    IntegratorSource,
    ServoArm,
    StateSource,
    servo_time_constant,
)
from hil.ur_sim.process import (
    REMOTE_METHODS,
    URSimProcess,
    main,
)
from hil.ur_sim.script import (
    CMD_FORCE_MODE_SET_DAMPING,
    CMD_FORCE_MODE_SET_GAIN_SCALING,
    CMD_GET_STEPTIME,
    CMD_IS_STEADY,
    CMD_NONE,
    CMD_PROTECTIVE_STOP,
    CMD_SERVO_STOP,
    CMD_SERVOJ,
    CMD_SET_PAYLOAD,
    CMD_SET_TCP,
    CMD_SET_WATCHDOG,
    CMD_SPEED_STOP,
    CMD_SPEEDJ,
    CMD_STOP_SCRIPT,
    CMD_STOPJ,
    CMD_STOPL,
    CONTROL_SCRIPT_NAME,
    MOTION_COMMANDS,
    NO_EFFECT_COMMANDS,
    REALTIME_COMMANDS,
    SCRIPT_COMMANDS,
    SCRIPT_DONE,
    SCRIPT_READY,
    ControlScript,
    split_programs,
)
from hil.ur_sim.simulator import (
    URSimulator,
)
from hil.ur_sim.wire import (
    HEADER,
    RTDE_CONTROL_PACKAGE_PAUSE,
    RTDE_CONTROL_PACKAGE_SETUP_INPUTS,
    RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS,
    RTDE_CONTROL_PACKAGE_START,
    RTDE_DATA_PACKAGE,
    RTDE_GET_URCONTROL_VERSION,
    RTDE_OUTPUT_TYPES,
    RTDE_REQUEST_PROTOCOL_VERSION,
    RTDE_TEXT_MESSAGE,
    TYPE_FORMATS,
    rtde_type,
)

__all__ = [
    "CMD_FORCE_MODE_SET_DAMPING",
    "CMD_FORCE_MODE_SET_GAIN_SCALING",
    "CMD_GET_STEPTIME",
    "CMD_IS_STEADY",
    "CMD_NONE",
    "CMD_PROTECTIVE_STOP",
    "CMD_SERVOJ",
    "CMD_SERVO_STOP",
    "CMD_SET_PAYLOAD",
    "CMD_SET_TCP",
    "CMD_SET_WATCHDOG",
    "CMD_SPEEDJ",
    "CMD_SPEED_STOP",
    "CMD_STOPJ",
    "CMD_STOPL",
    "CMD_STOP_SCRIPT",
    "CONTROL_PERIOD_S",
    "CONTROL_SCRIPT_NAME",
    "HEADER",
    "JOINT_MODE_RUNNING",
    "JOINT_SPEED_LIMIT_RAD_S",
    "JOINT_SPEED_TOLERANCE_RAD_S",
    "MOTION_COMMANDS",
    "NO_EFFECT_COMMANDS",
    "PROGRAM_STOP_DECELERATION_RAD_S2",
    "REALTIME_COMMANDS",
    "REMOTE_METHODS",
    "ROBOT_MODE_RUNNING",
    "ROBOT_STATUS_POWER_ON",
    "ROBOT_STATUS_PROGRAM_RUNNING",
    "RTDE_CONTROL_PACKAGE_PAUSE",
    "RTDE_CONTROL_PACKAGE_SETUP_INPUTS",
    "RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS",
    "RTDE_CONTROL_PACKAGE_START",
    "RTDE_DATA_PACKAGE",
    "RTDE_GET_URCONTROL_VERSION",
    "RTDE_OUTPUT_TYPES",
    "RTDE_REQUEST_PROTOCOL_VERSION",
    "RTDE_TEXT_MESSAGE",
    "RUNTIME_STATE_PLAYING",
    "RUNTIME_STATE_STOPPED",
    "SAFETY_BIT",
    "SAFETY_EMERGENCY_STOP",
    "SAFETY_NORMAL",
    "SAFETY_PROTECTIVE_STOP",
    "SCRIPT_COMMANDS",
    "SCRIPT_DONE",
    "SCRIPT_READY",
    "TYPE_FORMATS",
    "ControlScript",
    "IntegratorSource",
    "ServoArm",
    "StateSource",
    "URSimProcess",
    "URSimulator",
    "main",
    "rtde_type",
    "servo_time_constant",
    "split_programs",
]
