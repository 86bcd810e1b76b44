"""Write every shipped robot's folder, ``robots/<model>/``, from the numbers in ``ur_models.py``.

For each model it writes ``<model>.urdf`` (the arm, TCP = ``tool0``, the flange), ``<model>_<gripper>.urdf`` for
every tool in :data:`~robots.ur_models.GRIPPERS` (TCP = ``tcp``), ``limits.json`` (the limits a URDF cannot
hold, and the collision capsules for Coal) and ``README.md`` (the tables of every number with its source).
Run ``python -m robots.make_urdf`` from the repository root after changing a number (or
``python -m robots.make_urdf ur10e`` for one model); ``tests/test_urdf.py`` checks that the committed files
are what this script writes.

Frames. Each joint origin is one row of UR's published standard DH table folded into URDF form
(``Tz(d_i)`` moved in front of the joint rotation, which it commutes with, and ``Tx(a_i) Rx(alpha_i)``
carried into the next joint's origin). That is UR's own ROS convention for every link frame, with one
deliberate difference: our ``base_link`` is the controller's base frame (DH frame 0), so FK here equals the
pose that the teach pendant and RTDE report. UR's ROS ``base_link`` is that frame turned by pi about z.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from robots.ur_models import (
    ACCELERATION,
    DH_ALPHA,
    ELBOW_RANGE,
    FEATURE_LINKS,
    GRIPPERS,
    HOME,
    JERK,
    JOINT_RANGE,
    JOINTS,
    LINKS,
    MODELS,
    SELF_FAR,
    SELF_NEAR,
    TABLE_EXEMPT,
    CapsuleSpec,
    Gripper,
    URModel,
)

HERE = Path(__file__).resolve().parent
GENERATOR = "robots/make_urdf.py"

# Frames without a body (tool0, tcp) still get a negligible inertial: PyBullet gives a link without one a
# mass of 1 kg, which would be a phantom payload on the flange.
FRAME_INERTIAL = (
    '    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1e-06"/>'
    '<inertia ixx="1e-09" ixy="0" ixz="0" iyy="1e-09" iyz="0" izz="1e-09"/></inertial>'
)


def _frame_link(name: str) -> str:
    return f'  <link name="{name}">\n{FRAME_INERTIAL}\n  </link>'


def _fmt(values: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(f"{float(v):.10g}" for v in values)


def joint_origins(model: URModel) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """URDF ``(xyz, rpy)`` of the six joints, then of the fixed ``tool0`` joint, from the DH table.

    Joint i rotates about its own z axis. Its origin is ``Tx(a_{i-1}) Rx(alpha_{i-1}) Tz(d_i)``; written as
    translation-then-rotation that is ``xyz = (a_{i-1}, -sin(alpha_{i-1}) d_i, cos(alpha_{i-1}) d_i)`` and
    ``rpy = (alpha_{i-1}, 0, 0)``. ``tool0`` closes the chain with ``Tx(a_6) Rx(alpha_6)``.
    """
    origins = []
    prev_a, prev_alpha = 0.0, 0.0
    for d, a, alpha in zip(model.d, model.a, DH_ALPHA, strict=True):
        xyz = (prev_a, -math.sin(prev_alpha) * d, math.cos(prev_alpha) * d)
        origins.append((_clean(xyz), (prev_alpha, 0.0, 0.0)))
        prev_a, prev_alpha = a, alpha
    origins.append(((prev_a, 0.0, 0.0), (prev_alpha, 0.0, 0.0)))
    return origins


def _clean(v: tuple[float, ...]) -> tuple[float, float, float]:
    out = tuple(0.0 if abs(x) < 1e-15 else x for x in v)
    return out[0], out[1], out[2]


def _capsule_frame(c: CapsuleSpec) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre, rpy that turns z onto the segment, and the half length of a capsule."""
    a, b = np.asarray(c.a), np.asarray(c.b)
    axis = b - a
    length = float(np.linalg.norm(axis))
    z = axis / length
    # rotation taking (0, 0, 1) to z: pitch about y then yaw about z (URDF rpy = roll, pitch, yaw).
    pitch = math.acos(max(-1.0, min(1.0, z[2])))
    yaw = math.atan2(z[1], z[0]) if abs(pitch) > 1e-12 else 0.0
    return (a + b) / 2, np.array([0.0, pitch, yaw]), length / 2


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _inertia(mass: float, capsules: list[CapsuleSpec]) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass and inertia [kg m^2] of a solid cylinder filling the link's largest capsule."""
    main = max(capsules, key=lambda c: np.linalg.norm(np.subtract(c.b, c.a)) + 2 * c.radius)
    centre, rpy, half = _capsule_frame(main)
    r, length = main.radius, 2 * half + main.radius  # body length between the joint centres, rounded
    local = np.diag(
        [
            mass * (3 * r**2 + length**2) / 12,
            mass * (3 * r**2 + length**2) / 12,
            mass * r**2 / 2,
        ]
    )
    rot = _rpy_matrix(rpy)
    return centre, rot @ local @ rot.T


def _link_xml(name: str, mass: float, capsules: list[CapsuleSpec]) -> str:
    com, inertia = _inertia(mass, capsules)
    lines = [f'  <link name="{name}">']
    lines.append("    <inertial>")
    lines.append(f'      <origin xyz="{_fmt(com)}" rpy="0 0 0"/>')
    lines.append(f'      <mass value="{mass:.10g}"/>')
    i = inertia
    lines.append(
        f'      <inertia ixx="{i[0, 0]:.6g}" ixy="{i[0, 1]:.6g}" ixz="{i[0, 2]:.6g}" '
        f'iyy="{i[1, 1]:.6g}" iyz="{i[1, 2]:.6g}" izz="{i[2, 2]:.6g}"/>'
    )
    lines.append("    </inertial>")
    for c in capsules:
        centre, rpy, half = _capsule_frame(c)
        origin = f'<origin xyz="{_fmt(centre)}" rpy="{_fmt(rpy)}"/>'
        # URDF has no capsule (urdfdom, and so Pinocchio's parser, rejects one), so the collision capsule is
        # written as a cylinder plus a sphere at each end: the same solid, in elements every URDF tool reads.
        # The library's Coal model builds true capsules from limits.json; a test checks the two agree.
        lines.append(f'    <visual name="{c.name}">')
        lines.append(f"      {origin}")
        lines.append(f'      <geometry><cylinder radius="{c.radius:.10g}" length="{2 * half:.10g}"/></geometry>')
        lines.append('      <material name="ur_grey"/>')
        lines.append("    </visual>")
        lines.append(f'    <collision name="{c.name}">')
        lines.append(f"      {origin}")
        lines.append(f'      <geometry><cylinder radius="{c.radius:.10g}" length="{2 * half:.10g}"/></geometry>')
        lines.append("    </collision>")
        for end, point in (("a", c.a), ("b", c.b)):
            lines.append(f'    <collision name="{c.name}_cap_{end}">')
            lines.append(f'      <origin xyz="{_fmt(point)}" rpy="0 0 0"/>')
            lines.append(f'      <geometry><sphere radius="{c.radius:.10g}"/></geometry>')
            lines.append("    </collision>")
    lines.append("  </link>")
    return "\n".join(lines)


def _joint_xml(
    name: str,
    parent: str,
    child: str,
    xyz: tuple[float, ...],
    rpy: tuple[float, ...],
    limit: tuple[float, float, float] | None = None,
) -> str:
    """A joint: revolute about z with ``limit = (range [rad], velocity [rad/s], effort [N m])``, else fixed."""
    kind = "fixed" if limit is None else "revolute"
    lines = [f'  <joint name="{name}" type="{kind}">']
    lines.append(f'    <parent link="{parent}"/>')
    lines.append(f'    <child link="{child}"/>')
    lines.append(f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>')
    if limit is not None:
        lim, velocity, effort = limit
        lines.append('    <axis xyz="0 0 1"/>')
        lines.append(
            f'    <limit lower="{-lim:.10g}" upper="{lim:.10g}" velocity="{velocity:.10g}" effort="{effort:.10g}"/>'
        )
        lines.append('    <dynamics damping="0" friction="0"/>')
    lines.append("  </joint>")
    return "\n".join(lines)


#: Half range [rad] of each joint: +-2 pi, the elbow +-pi (see ``ur_models.JOINT_RANGE``).
POSITION_LIMITS = tuple(ELBOW_RANGE if joint == "elbow_joint" else JOINT_RANGE for joint in JOINTS)


def velocity_limits(model: URModel) -> tuple[float, ...]:
    """Joint speed limits [rad/s]."""
    return tuple(math.radians(v) for v in model.velocity_deg)


def robot_name(model: URModel, gripper: Gripper | None) -> str:
    """``"ur10e"``, or ``"ur10e_2f140"`` with a gripper: the URDF's stem and the name ``RobotModel`` knows."""
    return model.name if gripper is None else f"{model.name}_{gripper.name}"


def urdf(model: URModel, gripper: Gripper | None = None) -> str:
    """The URDF of ``model``, with ``gripper`` on its flange when given."""
    parts = [
        '<?xml version="1.0"?>',
        f"<!-- Generated by {GENERATOR} from UR's published DH table and specs; do not edit. -->",
        f'<robot name="{robot_name(model, gripper)}">',
        '  <material name="ur_grey"><color rgba="0.7 0.7 0.72 1"/></material>',
    ]
    by_link: dict[str, list[CapsuleSpec]] = {link: [] for link in LINKS}
    for c in model.capsules:
        by_link[c.link].append(c)
    origins = joint_origins(model)
    limits = zip(POSITION_LIMITS, velocity_limits(model), model.effort, strict=True)
    for i, (link, limit) in enumerate(zip(LINKS, limits, strict=False)):
        parts.append(_link_xml(link, model.mass[link], by_link[link]))
        xyz, rpy = origins[i]
        parts.append(_joint_xml(JOINTS[i], link, LINKS[i + 1], xyz, rpy, limit))
    parts.append(_link_xml(LINKS[-1], model.mass[LINKS[-1]], by_link[LINKS[-1]]))
    xyz, rpy = origins[-1]
    parts.append(_frame_link("tool0"))
    parts.append(_joint_xml("wrist_3_link-tool0_fixed_joint", "wrist_3_link", "tool0", xyz, rpy))
    if gripper is not None:
        parts.append(_link_xml("tool_link", gripper.mass, list(gripper.capsules)))
        parts.append(_joint_xml("tool0-tool_link_fixed_joint", "tool0", "tool_link", (0, 0, 0), (0, 0, 0)))
        parts.append(_frame_link("tcp"))
        parts.append(
            _joint_xml("tool_link-tcp_fixed_joint", "tool_link", "tcp", (0, 0, gripper.tcp_offset_m), (0, 0, 0))
        )
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


def _capsule_json(capsules: Sequence[CapsuleSpec]) -> list[dict[str, Any]]:
    return [{"link": c.link, "name": c.name, "a": list(c.a), "b": list(c.b), "radius": c.radius} for c in capsules]


def limits(model: URModel) -> dict[str, Any]:
    """The limits the URDF cannot hold (acceleration, jerk) and the capsules, as JSON for the library: the arm's
    under ``"capsules"``, each tool's under ``"grippers"`` with the TCP frame its variant uses; the collision
    layout under ``"collision"``; the start pose under ``"home"``."""
    return {
        "_comment": f"Generated by {GENERATOR}; see README.md in this folder for sources.",
        "joints": list(JOINTS),
        "acceleration": [ACCELERATION] * len(JOINTS),
        "jerk": [JERK] * len(JOINTS),
        "capsules": _capsule_json(model.capsules),
        "grippers": {g.name: {"tcp_frame": "tcp", "capsules": _capsule_json(g.capsules)} for g in GRIPPERS.values()},
        "collision": {
            "table_exempt": list(TABLE_EXEMPT),
            "self_pairs": [[a, b] for a in SELF_NEAR for b in SELF_FAR],
            "feature_links": {k: list(v) for k, v in FEATURE_LINKS.items()},
        },
        "home": list(HOME),
    }


def _num(x: float) -> str:
    return f"{x:.10g}"


def _angle(x: float) -> str:
    return {0.0: "0", math.pi / 2: "pi/2", -math.pi / 2: "-pi/2"}[x]


def readme(model: URModel) -> str:
    """The model folder's README: every number of the description with its source."""
    t = model.title
    files = ", ".join(f"`{robot_name(model, g)}.urdf`" for g in (None, *GRIPPERS.values()))
    lines = [
        f"# {t} robot description",
        "",
        f"Generated by `{GENERATOR}` from `robots/ur_models.py`; do not edit (see [../README.md](../README.md) for",
        f"the frames, the capsule format and how to regenerate). Files: {files}, `limits.json`.",
        f"{t}: reach {model.reach_m:g} m, payload {model.payload_kg:g} kg (datasheet).",
        "",
        "## Kinematics: UR's published DH table",
        "",
        "| joint | d [m] | a [m] | alpha [rad] |",
        "|---|---|---|---|",
    ]
    for joint, d, a, alpha in zip(JOINTS, model.d, model.a, DH_ALPHA, strict=True):
        lines.append(f"| {joint} | {_num(d)} | {_num(a)} | {_angle(alpha)} |")
    lines += ["", f"Source: {model.dh_source}.", "", "## Joint limits", ""]
    lines += ["| joint | position [rad] | velocity [deg/s] | effort [N m] | acceleration [rad/s^2] | jerk [rad/s^3] |"]
    lines += ["|---|---|---|---|---|---|"]
    for joint, lim, v, e in zip(JOINTS, POSITION_LIMITS, model.velocity_deg, model.effort, strict=True):
        rng = "+-pi" if lim == ELBOW_RANGE else "+-2 pi"
        lines.append(f"| {joint} | {rng} | {_num(v)} | {_num(e)} | {_num(ACCELERATION)} | {_num(JERK)} |")
    lines += [
        "",
        f"Sources: position, velocity and effort: {model.limits_source} (position +-360 deg, the elbow +-180 deg,"
        " where the arm blocks it).",
        "Acceleration and jerk: **our defaults**; UR publishes no joint acceleration or jerk limit"
        " (ur_description: `has_acceleration_limits: false`), and URScript accepts up to 40 rad/s^2.",
        "",
        "## Link masses",
        "",
        "| link | mass [kg] |",
        "|---|---|",
    ]
    lines += [f"| {link} | {_num(model.mass[link])} |" for link in LINKS]
    lines += [
        "",
        f"Source: {model.mass_source}. UR's inertia tensors are not used: each link's inertia is that of a solid",
        "cylinder of its mass filling its largest capsule (good enough for position-controlled simulation).",
        "",
        "## Collision capsules",
        "",
        "| link | capsule | from [m] | to [m] | radius [m] | source |",
        "|---|---|---|---|---|---|",
    ]
    for c in (*model.capsules, *(c for g in GRIPPERS.values() for c in g.capsules)):
        a, b = (f"({', '.join(_num(x) for x in p)})" for p in (c.a, c.b))
        lines.append(f"| {c.link} | {c.name} | {a} | {b} | {_num(c.radius)} | {c.source} |")
    lines += ["", "## Tool variants", ""]
    for g in GRIPPERS.values():
        lines.append(
            f"- `{robot_name(model, g)}` (`RobotModel.from_name({model.name!r}, gripper={g.name!r})`): {g.title}, "
            f"{_num(g.mass)} kg, TCP `tcp` {_num(g.tcp_offset_m)} m along the flange's z axis. {g.source}."
        )
    return "\n".join(lines) + "\n"


def files(model: URModel) -> dict[str, str]:
    """Every file of ``robots/<model>/``, by name, as this script writes it."""
    out = {f"{model.name}.urdf": urdf(model)}
    for g in GRIPPERS.values():
        out[f"{robot_name(model, g)}.urdf"] = urdf(model, g)
    out["limits.json"] = json.dumps(limits(model), indent=2) + "\n"
    out["README.md"] = readme(model)
    return out


def main(argv: Sequence[str] = ()) -> None:
    """Write the folders of the models named in ``argv`` (all when none)."""
    for name in argv or MODELS:
        folder = HERE / name
        folder.mkdir(exist_ok=True)
        for file, text in files(MODELS[name]).items():
            (folder / file).write_text(text)


if __name__ == "__main__":
    main(sys.argv[1:])
