"""CANopen (CiA 301) and CiA 402 constants shared by :class:`~ippo_ctrl.hardware.CANBackend` and ``hil.can_drives``.

Nothing here talks to a bus; it is the wire vocabulary (REFERENCE §5):

* COB-IDs (11-bit): NMT ``0x000``, SYNC ``0x080``, TPDO1 ``0x180 + id``, RPDO1 ``0x200 + id``, heartbeat
  ``0x700 + id``.
* NMT: command frame ``[command, node id]`` (id 0: every node); node states reported in the heartbeat.
* PDO1 mapping used here, little endian: RPDO1 = controlword 0x6040 (``uint16``) + target position 0x607A
  (``int32`` [counts]); TPDO1 = statusword 0x6041 (``uint16``) + position actual value 0x6064 (``int32``
  [counts]), i.e. :data:`PDO1`.
* The CiA 402 power state machine: controlword commands (``CW_*``), the statusword of each state
  (:data:`STATUSWORD`) and how a statusword is read back (:func:`state_of`, with the masks of the standard).
"""

from __future__ import annotations

import math
import struct

# -- CiA 301 ---------------------------------------------------------------------------------------------------

COB_NMT = 0x000
COB_SYNC = 0x080
COB_TPDO1 = 0x180
COB_RPDO1 = 0x200
COB_HEARTBEAT = 0x700

NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

#: NMT states as a heartbeat reports them (0x00 is the boot-up message).
NMT_BOOT_UP = 0x00
NMT_STOPPED = 0x04
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL_STATE = 0x7F
NMT_STATE_NAMES = {
    NMT_BOOT_UP: "boot-up",
    NMT_STOPPED: "stopped",
    NMT_OPERATIONAL: "operational",
    NMT_PRE_OPERATIONAL_STATE: "pre-operational",
}

#: RPDO1 and TPDO1 payload: ``uint16`` control/statusword + ``int32`` position [counts], little endian.
PDO1 = struct.Struct("<Hi")
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1

#: A 20-bit encoder per revolution: 2**20 / (2 pi) counts per radian (resolution ~6e-6 rad).
DEFAULT_COUNTS_PER_RAD = 2**20 / (2 * math.pi)

# -- CiA 402 controlword 0x6040 ----------------------------------------------------------------------------------

CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80

# -- CiA 402 statusword 0x6041 -----------------------------------------------------------------------------------

SW_FAULT_BIT = 0x0008
SW_VOLTAGE_ENABLED = 0x0010
SW_REMOTE = 0x0200
#: Cyclic synchronous position: "drive follows the command value".
SW_FOLLOWING = 0x1000

STATES = (
    "not_ready_to_switch_on",
    "switch_on_disabled",
    "ready_to_switch_on",
    "switched_on",
    "operation_enabled",
    "quick_stop_active",
    "fault_reaction_active",
    "fault",
)

#: The state bits of each state (bits 0-3, 5, 6); a drive adds bits such as voltage enabled and remote.
STATUSWORD = {
    "not_ready_to_switch_on": 0x0000,
    "switch_on_disabled": 0x0040,
    "ready_to_switch_on": 0x0021,
    "switched_on": 0x0023,
    "operation_enabled": 0x0027,
    "quick_stop_active": 0x0007,
    "fault_reaction_active": 0x000F,
    "fault": 0x0008,
}

# (mask, value, state), checked in this order (CiA 402 table of statusword bits).
_DECODE = (
    (0x4F, 0x00, "not_ready_to_switch_on"),
    (0x4F, 0x40, "switch_on_disabled"),
    (0x6F, 0x21, "ready_to_switch_on"),
    (0x6F, 0x23, "switched_on"),
    (0x6F, 0x27, "operation_enabled"),
    (0x6F, 0x07, "quick_stop_active"),
    (0x4F, 0x0F, "fault_reaction_active"),
    (0x4F, 0x08, "fault"),
)


def state_of(statusword: int) -> str:
    """The CiA 402 state a statusword reports (one of :data:`STATES`, or ``"unknown"``)."""
    for mask, value, state in _DECODE:
        if statusword & mask == value:
            return state
    return "unknown"


def is_fault(statusword: int) -> bool:
    """Whether the statusword's fault bit (bit 3) is set: fault or fault reaction active."""
    return bool(statusword & SW_FAULT_BIT)


#: The controlword that moves a drive one step toward "operation enabled" from each state (the master's walk:
#: shutdown, switch on, enable operation; quick stop active goes round through switch on disabled). A fault
#: needs :data:`CW_FAULT_RESET` (a rising edge of bit 7), which the backend sends only when asked to.
TOWARD_ENABLED = {
    "not_ready_to_switch_on": CW_DISABLE_VOLTAGE,
    "switch_on_disabled": CW_SHUTDOWN,
    "ready_to_switch_on": CW_SWITCH_ON,
    "switched_on": CW_ENABLE_OPERATION,
    "operation_enabled": CW_ENABLE_OPERATION,
    "quick_stop_active": CW_DISABLE_VOLTAGE,
    "fault_reaction_active": CW_DISABLE_VOLTAGE,
    "fault": CW_DISABLE_VOLTAGE,
    "unknown": CW_DISABLE_VOLTAGE,
}
