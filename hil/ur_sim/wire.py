"""The RTDE wire format (protocol version 2): package types, the header, and each field's RTDE type and packing.

A package is a big-endian ``uint16 size`` (header included) and a ``uint8 type``, then its payload. Fields are
typed as a UR e-Series controller (software 5.x) types them: :data:`RTDE_OUTPUT_TYPES`, and the
``{input,output}_{bit,int,double}_register_N`` patterns (:func:`rtde_type`); :data:`TYPE_FORMATS` gives each
type's ``struct`` format.
"""

from __future__ import annotations

import re
import struct

RTDE_REQUEST_PROTOCOL_VERSION = 86  # 'V'
RTDE_GET_URCONTROL_VERSION = 118  # 'v'
RTDE_TEXT_MESSAGE = 77  # 'M'
RTDE_DATA_PACKAGE = 85  # 'U'
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # 'O'
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = 73  # 'I'
RTDE_CONTROL_PACKAGE_START = 83  # 'S'
RTDE_CONTROL_PACKAGE_PAUSE = 80  # 'P'

HEADER = struct.Struct(">HB")

#: struct format (big-endian, no prefix) of each RTDE data type.
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_V6 = "VECTOR6D"
_V3 = "VECTOR3D"

#: Output fields a UR e-Series controller (software 5.x) knows, with their RTDE types (UR's RTDE guide). The
#: ``output_/input_ {bit,int,double}_register_N`` fields are matched by :func:`rtde_type`.
RTDE_OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": _V6,
    "target_qd": _V6,
    "target_qdd": _V6,
    "target_current": _V6,
    "target_moment": _V6,
    "actual_q": _V6,
    "actual_qd": _V6,
    "actual_current": _V6,
    "actual_current_window": _V6,
    "joint_control_output": _V6,
    "actual_TCP_pose": _V6,
    "actual_TCP_speed": _V6,
    "actual_TCP_force": _V6,
    "target_TCP_pose": _V6,
    "target_TCP_speed": _V6,
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": _V6,
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": _V3,
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": _V6,
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": _V3,
    "elbow_velocity": _V3,
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE",
    "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "payload": "DOUBLE",
    "payload_cog": _V3,
    "payload_inertia": _V6,
    "script_control_line": "UINT32",
    "ft_raw_wrench": _V6,
    "joint_position_deviation_ratio": "DOUBLE",
    "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "UINT32",
    "tool_output_mode": "UINT8",
    "tool_digital_output0_mode": "UINT8",
    "tool_digital_output1_mode": "UINT8",
    "actual_current_as_torque": _V6,
    # Inputs may be read back as outputs too.
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "external_force_torque": _V6,
}

_REGISTER = re.compile(r"^(input|output)_(bit|int|double)_register_(\d+)$")
_REGISTER_TYPES = {"bit": "BOOL", "int": "INT32", "double": "DOUBLE"}
#: Register numbers a controller has (bit registers 64-127, int/double 0-47).
_REGISTER_RANGE = {"bit": range(64, 128), "int": range(48), "double": range(48)}


#: Name prefixes of the fields a client may write (input recipes).
_INPUT_PREFIXES = ("input_", "speed_slider", "standard_", "configurable_", "tool_digital_output", "external_")


def rtde_type(name: str) -> str | None:
    """The RTDE type of field ``name`` (``"DOUBLE"``, ``"VECTOR6D"``, ...), or ``None`` (``NOT_FOUND``)."""
    match = _REGISTER.match(name)
    if match:
        kind, number = match.group(2), int(match.group(3))
        return _REGISTER_TYPES[kind] if number in _REGISTER_RANGE[kind] else None
    return RTDE_OUTPUT_TYPES.get(name)


def _width(rtde: str) -> int:
    """How many values a field of RTDE type ``rtde`` has (6 for ``VECTOR6D``, 1 for ``DOUBLE``)."""
    fmt = TYPE_FORMATS[rtde]
    return int(fmt[:-1]) if len(fmt) > 1 else 1


def _zero(rtde: str) -> object:
    fmt = TYPE_FORMATS[rtde]
    n = int(fmt[:-1]) if len(fmt) > 1 else 1
    value: object = False if rtde == "BOOL" else (0.0 if fmt[-1] == "d" else 0)
    return [value] * n if n > 1 else value
