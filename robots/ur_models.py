"""Every number of the shipped UR e-Series descriptions, each with its source.

``make_urdf.py`` turns these into each model's folder (``robots/<model>/``); the README it writes there
repeats the tables with the sources given here. Lengths in [m], angles in [rad], masses in [kg].

Sources, by the short names used below:

* ``UR DH``: Universal Robots, "DH Parameters for calculations of kinematics and dynamics" (article on
  universal-robots.com, tables per model; UR20 and UR30 in their own tables on the same page).
* ``ur_description``: UR's ROS 2 description, github.com/UniversalRobots/Universal_Robots_ROS2_Description
  (release 2.4.5): ``config/<model>/default_kinematics.yaml`` (the same DH values, as link offsets),
  ``joint_limits.yaml`` (position, speed and effort limits), ``physical_parameters.yaml`` (link masses and
  the tube offsets of the upper arm and forearm) and ``meshes/<model>/collision/*.stl`` (the outer shape of
  every link, which ``fit_capsules.py`` measures the capsules against).
* ``datasheet``: UR's e-Series technical specifications per model (joint ranges and speeds, footprint).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from ippo_ctrl.robot.model import JOINT_NAMES
from ippo_ctrl.scene.sampling import START_Q

#: The twist of every UR arm's standard DH table (UR DH).
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

LINKS = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)
#: UR's joint names, base to wrist (the library's).
JOINTS = JOINT_NAMES

#: The collision layout of every UR arm (``limits.json``'s ``"collision"``, read by the library's
#: ``CollisionLayout``): the base and the shoulder stand on the table; the wrists and the tool are checked against
#: the base, the shoulder and the upper arm (the pairs an arm of this shape can bring together: the forearm and
#: upper arm meet only at the elbow, where their capsules touch by design); the paper's five moving links
#: carry the policy's ``d_obs`` feature, the tool with the last wrist.
TABLE_EXEMPT = ("base_link", "shoulder_link")
SELF_NEAR = ("wrist_1_link", "wrist_2_link", "wrist_3_link", "tool_link")
SELF_FAR = ("base_link", "shoulder_link", "upper_arm_link")
FEATURE_LINKS = {
    "upper_arm_link": ("upper_arm_link",),
    "forearm_link": ("forearm_link",),
    "wrist_1_link": ("wrist_1_link",),
    "wrist_2_link": ("wrist_2_link",),
    "wrist_3_link": ("wrist_3_link", "tool_link"),
}
#: The start pose of every reach (the paper's, ``ippo_ctrl.scene.sampling.START_Q``) [rad].
HOME = START_Q

#: Position range of every joint but the elbow, and of the elbow (ur_description joint_limits.yaml: +-360 deg
#: and +-180 deg; the datasheets give +-360 deg for every joint, but the arm blocks the elbow near +-180 deg).
#: The UR3e's wrist 3 turns without limit (datasheet: infinite rotation); it keeps +-2 pi here so that every
#: joint has a finite range for the safety filter.
JOINT_RANGE = 2 * math.pi
ELBOW_RANGE = math.pi

#: Acceleration [rad/s^2] and jerk [rad/s^3] limits: **our defaults**, the same on every joint of every model.
#: UR publishes neither (ur_description: ``has_acceleration_limits: false`` on every joint); URScript and
#: ur_rtde accept up to 40 rad/s^2. At 8 rad/s^2 a joint at 180 deg/s stops in about 0.4 s; at 100 rad/s^3
#: full acceleration builds up in 0.08 s.
ACCELERATION = 8.0
JERK = 100.0


@dataclass(frozen=True)
class CapsuleSpec:
    """A capsule in a link frame: the segment ``a``-``b`` [m] swept by a sphere of ``radius`` [m].

    ``source`` says where its size comes from (the README's capsule table prints it)."""

    link: str
    name: str
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float
    source: str = ""


@dataclass(frozen=True)
class URModel:
    """One UR arm: its DH table, limits, link masses and collision capsules, with the source of each.

    Attributes:
        name: The folder and URDF name (``"ur10e"``).
        title: The product name (``"UR10e"``).
        d, a: UR's DH offsets d_i and lengths a_i, joints 1-6 [m] (alpha is :data:`DH_ALPHA`).
        dh_source: Where the DH table comes from.
        velocity_deg: Joint speed limits [deg/s], joints 1-6.
        effort: Joint torque limits [N m], joints 1-6.
        limits_source: Where the speed and torque limits come from.
        mass: Link masses [kg] keyed by link (the base's does not move and is uncertain).
        mass_source: Where the masses come from.
        capsules: The collision capsules of the arm.
        reach_m, payload_kg: The datasheet's reach [m] and rated payload [kg] (for the README).
    """

    name: str
    title: str
    d: tuple[float, float, float, float, float, float]
    a: tuple[float, float, float, float, float, float]
    dh_source: str
    velocity_deg: tuple[float, float, float, float, float, float]
    effort: tuple[float, float, float, float, float, float]
    limits_source: str
    mass: dict[str, float]
    mass_source: str
    capsules: tuple[CapsuleSpec, ...]
    reach_m: float
    payload_kg: float


@dataclass(frozen=True)
class Gripper:
    """A tool on the flange: a body ``tool_link`` at ``tool0`` and a TCP frame ``tcp`` ``tcp_offset_m`` [m]
    along the flange's z axis.

    Attributes:
        name: The variant suffix (``"2f140"``: ``RobotModel.from_name("ur10e", gripper="2f140")``).
        title: The product name.
        mass: Its mass [kg].
        capsules: Its collision capsules, in the ``tool_link`` frame (= ``tool0``).
        tcp_offset_m: Distance from the flange to the TCP [m].
        source: Where the numbers come from.
    """

    name: str
    title: str
    mass: float
    capsules: tuple[CapsuleSpec, ...]
    tcp_offset_m: float
    source: str


def _dh(model: str, extra: str = "") -> str:
    return f"UR DH ({model} table); ur_description config/{model.lower()}/default_kinematics.yaml{extra}"


def _limits(model: str) -> str:
    return f"datasheet ({model}); ur_description config/{model.lower()}/joint_limits.yaml"


def _mesh(model: str, fit_mm: float, note: str = "") -> str:
    """The source of a capsule fitted by ``fit_capsules.py``: the radius that covers UR's mesh, rounded up."""
    extra = f"; {note}" if note else ""
    return f"covers ur_description's {model} collision mesh at radius {fit_mm:g} mm, rounded up to 5 mm{extra}"


def _sibling(
    base: URModel,
    *,
    name: str,
    title: str,
    a: tuple[float, float, float, float, float, float],
    mass: dict[str, float],
    mass_source: str,
    tubes: dict[str, tuple[float, float, float]],
    reach_m: float,
    payload_kg: float,
    dh_note: str = "",
    fits: dict[str, float] | None = None,
) -> URModel:
    """A model that shares ``base``'s d offsets, limits and joint housings but has its own arm lengths ``a``.

    ``tubes``: ``{capsule: (offset [m], radius [m], fitted radius [mm])}`` of the upper-arm and forearm tubes,
    which run along the new lengths; ``fits``: the fitted radius [mm] of other capsules where this model's
    mesh measures differently from ``base``'s (the same rounded radius)."""
    lengths = {"upper_arm_tube": a[1], "forearm_tube": a[2]}
    notes = {"upper_arm_tube": "shoulder_offset", "forearm_tube": "elbow_offset"}
    capsules = []
    for c in base.capsules:
        if c.name in tubes:
            offset, radius, fit = tubes[c.name]
            source = _mesh(name, fit, f"tube offset {offset:g} (ur_description {notes[c.name]})")
            c = replace(c, a=(0.0, 0.0, offset), b=(lengths[c.name], 0.0, offset), radius=radius, source=source)
        else:
            fit = (fits or {}).get(c.name)
            source = c.source.replace(base.name, name) if fit is None else _mesh(name, fit)
            c = replace(c, source=source)
        capsules.append(c)
    return replace(
        base,
        name=name,
        title=title,
        a=a,
        dh_source=_dh(title, dh_note),
        limits_source=_limits(title),
        mass=mass,
        mass_source=mass_source,
        capsules=tuple(capsules),
        reach_m=reach_m,
        payload_kg=payload_kg,
    )


_UR5E_ENVELOPE = "UR5e outer dimensions, rounded up"
UR5E = URModel(
    name="ur5e",
    title="UR5e",
    d=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
    a=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
    dh_source=_dh("UR5e"),
    velocity_deg=(180.0, 180.0, 180.0, 180.0, 180.0, 180.0),
    effort=(150.0, 150.0, 150.0, 28.0, 28.0, 28.0),
    limits_source=_limits("UR5e"),
    mass={
        "base_link": 4.0,
        "shoulder_link": 3.761,
        "upper_arm_link": 8.058,
        "forearm_link": 2.846,
        "wrist_1_link": 1.37,
        "wrist_2_link": 1.3,
        "wrist_3_link": 0.365,
    },
    mass_source="UR DH (UR5e table); the base's 4.0 from ur_description physical_parameters.yaml (uncertain)",
    capsules=(
        CapsuleSpec("base_link", "base", (0.0, 0.0, 0.035), (0.0, 0.0, 0.09), 0.076, "datasheet footprint 149 mm"),
        CapsuleSpec(
            "shoulder_link",
            "shoulder_column",
            (0.0, 0.0, -0.075),
            (0.0, 0.0, 0.0),
            0.065,
            "size-3 joint housing about 120 mm",
        ),
        CapsuleSpec(
            "shoulder_link",
            "shoulder_joint",
            (0.0, 0.0, 0.0),
            (0.0, -0.075, 0.0),
            0.065,
            "size-3 joint housing about 120 mm",
        ),
        CapsuleSpec(
            "upper_arm_link",
            "upper_arm_joint",
            (0.0, 0.0, 0.075),
            (0.0, 0.0, 0.2),
            0.063,
            "size-3 joint housing about 120 mm",
        ),
        CapsuleSpec(
            "upper_arm_link",
            "upper_arm_tube",
            (0.0, 0.0, 0.138),
            (-0.425, 0.0, 0.138),
            0.06,
            "tube offset 0.138 (ur_description shoulder_offset); " + _UR5E_ENVELOPE,
        ),
        CapsuleSpec("forearm_link", "elbow_joint", (0.0, 0.0, 0.0), (0.0, 0.0, 0.14), 0.058, _UR5E_ENVELOPE),
        CapsuleSpec(
            "forearm_link",
            "forearm_tube",
            (0.0, 0.0, 0.007),
            (-0.3922, 0.0, 0.007),
            0.05,
            "tube offset 0.007 (ur_description elbow_offset); " + _UR5E_ENVELOPE,
        ),
        CapsuleSpec("wrist_1_link", "wrist_1", (0.0, 0.0, -0.11), (0.0, 0.0, 0.0), 0.05, "wrist housing about 90 mm"),
        CapsuleSpec("wrist_2_link", "wrist_2", (0.0, 0.0, -0.075), (0.0, 0.0, 0.0), 0.05, "wrist housing about 90 mm"),
        CapsuleSpec(
            "wrist_3_link", "wrist_3", (0.0, 0.0, -0.075), (0.0, 0.0, -0.015), 0.05, "wrist housing about 90 mm"
        ),
    ),
    reach_m=0.85,
    payload_kg=5.0,
)

UR3E = URModel(
    name="ur3e",
    title="UR3e",
    d=(0.15185, 0.0, 0.0, 0.13105, 0.08535, 0.0921),
    a=(0.0, -0.24355, -0.2132, 0.0, 0.0, 0.0),
    dh_source=_dh("UR3e"),
    velocity_deg=(180.0, 180.0, 180.0, 360.0, 360.0, 360.0),
    effort=(54.0, 54.0, 28.0, 9.0, 9.0, 9.0),
    limits_source=_limits("UR3e"),
    mass={
        "base_link": 2.0,
        "shoulder_link": 1.98,
        "upper_arm_link": 3.4445,
        "forearm_link": 1.437,
        "wrist_1_link": 0.871,
        "wrist_2_link": 0.805,
        "wrist_3_link": 0.261,
    },
    mass_source="UR DH (UR3e table); the base's 2.0 from ur_description physical_parameters.yaml (uncertain)",
    capsules=(
        CapsuleSpec("base_link", "base", (0.0, 0.0, 0.0286), (0.0, 0.0, 0.0736), 0.075, _mesh("ur3e", 70.2)),
        CapsuleSpec(
            "shoulder_link", "shoulder_column", (0.0, 0.0, -0.0613), (0.0, 0.0, 0.0), 0.07, _mesh("ur3e", 66.0)
        ),
        CapsuleSpec("shoulder_link", "shoulder_joint", (0.0, 0.0, 0.0), (0.0, -0.0613, 0.0), 0.07, _mesh("ur3e", 66.8)),
        CapsuleSpec(
            "upper_arm_link", "upper_arm_joint", (0.0, 0.0, 0.0613), (0.0, 0.0, 0.1636), 0.05, _mesh("ur3e", 47.2)
        ),
        CapsuleSpec(
            "upper_arm_link",
            "upper_arm_tube",
            (0.0, 0.0, 0.12),
            (-0.2435, 0.0, 0.12),
            0.07,
            _mesh("ur3e", 65.6, "tube offset 0.12 (ur_description shoulder_offset)"),
        ),
        CapsuleSpec("forearm_link", "elbow_joint", (0.0, 0.0, 0.0), (0.0, 0.0, 0.1145), 0.04, _mesh("ur3e", 38.2)),
        CapsuleSpec(
            "forearm_link",
            "forearm_tube",
            (0.0, 0.0, 0.027),
            (-0.2132, 0.0, 0.027),
            0.06,
            _mesh("ur3e", 59.2, "tube offset 0.027 (ur_description elbow_offset)"),
        ),
        CapsuleSpec("wrist_1_link", "wrist_1", (0.0, 0.0, -0.0901), (0.0, 0.0, 0.0), 0.06, _mesh("ur3e", 58.8)),
        CapsuleSpec("wrist_2_link", "wrist_2", (0.0, 0.0, -0.0614), (0.0, 0.0, 0.0), 0.06, _mesh("ur3e", 59.3)),
        CapsuleSpec("wrist_3_link", "wrist_3", (0.0, 0.0, -0.0614), (0.0, 0.0, -0.0123), 0.04, _mesh("ur3e", 37.8)),
    ),
    reach_m=0.5,
    payload_kg=3.0,
)

UR10E = URModel(
    name="ur10e",
    title="UR10e",
    d=(0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655),
    a=(0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0),
    dh_source=_dh("UR10e"),
    velocity_deg=(120.0, 120.0, 180.0, 180.0, 180.0, 180.0),
    effort=(330.0, 330.0, 150.0, 54.0, 54.0, 54.0),
    limits_source=_limits("UR10e"),
    mass={
        "base_link": 4.0,
        "shoulder_link": 7.369,
        "upper_arm_link": 13.051,
        "forearm_link": 3.989,
        "wrist_1_link": 2.1,
        "wrist_2_link": 1.98,
        "wrist_3_link": 0.615,
    },
    mass_source="UR DH (UR10e table); the base's 4.0 from ur_description physical_parameters.yaml (uncertain)",
    capsules=(
        CapsuleSpec("base_link", "base", (0.0, 0.0, 0.0448), (0.0, 0.0, 0.1152), 0.11, _mesh("ur10e", 105.1)),
        CapsuleSpec(
            "shoulder_link", "shoulder_column", (0.0, 0.0, -0.096), (0.0, 0.0, 0.0), 0.11, _mesh("ur10e", 108.8)
        ),
        CapsuleSpec(
            "shoulder_link", "shoulder_joint", (0.0, 0.0, 0.0), (0.0, -0.096, 0.0), 0.115, _mesh("ur10e", 110.0)
        ),
        CapsuleSpec(
            "upper_arm_link", "upper_arm_joint", (0.0, 0.0, 0.096), (0.0, 0.0, 0.2559), 0.08, _mesh("ur10e", 76.7)
        ),
        CapsuleSpec(
            "upper_arm_link",
            "upper_arm_tube",
            (0.0, 0.0, 0.1762),
            (-0.6127, 0.0, 0.1762),
            0.1,
            _mesh("ur10e", 96.8, "tube offset 0.1762 (ur_description shoulder_offset)"),
        ),
        CapsuleSpec("forearm_link", "elbow_joint", (0.0, 0.0, 0.0), (0.0, 0.0, 0.1792), 0.06, _mesh("ur10e", 58.8)),
        CapsuleSpec(
            "forearm_link",
            "forearm_tube",
            (0.0, 0.0, 0.0393),
            (-0.5716, 0.0, 0.0393),
            0.085,
            _mesh("ur10e", 80.2, "tube offset 0.0393 (ur_description elbow_offset)"),
        ),
        CapsuleSpec("wrist_1_link", "wrist_1", (0.0, 0.0, -0.1314), (0.0, 0.0, 0.0), 0.085, _mesh("ur10e", 80.1)),
        CapsuleSpec("wrist_2_link", "wrist_2", (0.0, 0.0, -0.0896), (0.0, 0.0, 0.0), 0.085, _mesh("ur10e", 80.8)),
        CapsuleSpec("wrist_3_link", "wrist_3", (0.0, 0.0, -0.0896), (0.0, 0.0, -0.0179), 0.055, _mesh("ur10e", 51.6)),
    ),
    reach_m=1.3,
    payload_kg=12.5,
)

#: The UR16e: the UR10e's base, shoulder and wrists (ur_description uses the UR10e's meshes for them) on
#: shorter, stiffer arms.
UR16E = _sibling(
    UR10E,
    name="ur16e",
    title="UR16e",
    a=(0.0, -0.4784, -0.36, 0.0, 0.0, 0.0),
    mass={
        "base_link": 4.0,
        "shoulder_link": 7.369,
        "upper_arm_link": 10.45,
        "forearm_link": 4.321,
        "wrist_1_link": 2.18,
        "wrist_2_link": 2.033,
        "wrist_3_link": 0.907,
    },
    mass_source="ur_description config/ur16e/physical_parameters.yaml (the base's 4.0 uncertain)",
    tubes={"upper_arm_tube": (0.176, 0.1, 96.8), "forearm_tube": (0.04, 0.085, 80.2)},
    reach_m=0.9,
    payload_kg=16.0,
)

UR20 = URModel(
    name="ur20",
    title="UR20",
    d=(0.2363, 0.0, 0.0, 0.201, 0.1593, 0.1543),
    a=(0.0, -0.862, -0.7287, 0.0, 0.0, 0.0),
    dh_source=_dh("UR20"),
    velocity_deg=(120.0, 120.0, 150.0, 210.0, 210.0, 210.0),
    effort=(738.0, 738.0, 433.0, 107.0, 107.0, 107.0),
    limits_source=_limits("UR20"),
    mass={
        "base_link": 4.0,
        "shoulder_link": 16.343,
        "upper_arm_link": 29.632,
        "forearm_link": 7.879,
        "wrist_1_link": 3.054,
        "wrist_2_link": 3.126,
        "wrist_3_link": 0.846,
    },
    mass_source="UR DH (UR20 table; ur_description gives 0.926 for wrist 3); the base's 4.0 from ur_description "
    "(uncertain)",
    capsules=(
        CapsuleSpec("base_link", "base", (0.0, 0.0, 0.0599), (0.0, 0.0, 0.154), 0.14, _mesh("ur20", 136.3)),
        CapsuleSpec(
            "shoulder_link", "shoulder_column", (0.0, 0.0, -0.1283), (0.0, 0.0, 0.0), 0.11, _mesh("ur20", 107.6)
        ),
        CapsuleSpec(
            "shoulder_link", "shoulder_joint", (0.0, 0.0, 0.0), (0.0, -0.1283, 0.0), 0.115, _mesh("ur20", 110.0)
        ),
        CapsuleSpec(
            "upper_arm_link", "upper_arm_joint", (0.0, 0.0, 0.1283), (0.0, 0.0, 0.3422), 0.095, _mesh("ur20", 93.1)
        ),
        CapsuleSpec(
            "upper_arm_link",
            "upper_arm_tube",
            (0.0, 0.0, 0.26),
            (-0.862, 0.0, 0.26),
            0.14,
            _mesh("ur20", 139.3, "tube offset 0.26 (ur_description shoulder_offset)"),
        ),
        CapsuleSpec("forearm_link", "elbow_joint", (0.0, 0.0, 0.0), (0.0, 0.0, 0.2396), 0.08, _mesh("ur20", 77.8)),
        CapsuleSpec(
            "forearm_link",
            "forearm_tube",
            (0.0, 0.0, 0.043),
            (-0.7287, 0.0, 0.043),
            0.095,
            _mesh("ur20", 94.8, "tube offset 0.043 (ur_description elbow_offset)"),
        ),
        CapsuleSpec("wrist_1_link", "wrist_1", (0.0, 0.0, -0.1408), (0.0, 0.0, 0.0), 0.1, _mesh("ur20", 98.3)),
        CapsuleSpec("wrist_2_link", "wrist_2", (0.0, 0.0, -0.096), (0.0, 0.0, 0.0), 0.1, _mesh("ur20", 98.1)),
        CapsuleSpec("wrist_3_link", "wrist_3", (0.0, 0.0, -0.096), (0.0, 0.0, -0.0192), 0.06, _mesh("ur20", 55.7)),
    ),
    reach_m=1.75,
    payload_kg=20.0,
)

#: The UR30: the UR20's base, shoulder and wrists (ur_description uses the UR20's meshes for them) on shorter
#: arms.
UR30 = _sibling(
    UR20,
    name="ur30",
    title="UR30",
    a=(0.0, -0.637, -0.5037, 0.0, 0.0, 0.0),
    mass={
        "base_link": 4.0,
        "shoulder_link": 16.343,
        "upper_arm_link": 28.542,
        "forearm_link": 7.156,
        "wrist_1_link": 3.054,
        "wrist_2_link": 3.126,
        "wrist_3_link": 0.926,
    },
    mass_source="ur_description config/ur30/physical_parameters.yaml (the base's 4.0 uncertain)",
    tubes={"upper_arm_tube": (0.26, 0.14, 139.2), "forearm_tube": (0.043, 0.1, 97.0)},
    reach_m=1.3,
    payload_kg=30.0,
    dh_note="; the stored copy of UR's article cut off before the UR30 numbers: these are ur_description's",
    fits={"upper_arm_joint": 93.2},
)

#: The Robotiq 2F-140 (approximate outer envelope from Robotiq's 2F-85/2F-140 datasheet).
ROBOTIQ_2F140 = Gripper(
    name="2f140",
    title="Robotiq 2F-140",
    mass=1.0,
    capsules=(
        CapsuleSpec(
            "tool_link",
            "gripper",
            (0.0, 0.0, 0.045),
            (0.0, 0.0, 0.16),
            0.075,
            "Robotiq datasheet: 0.15 m wide with the fingers open, about 0.23 m from the flange to the open fingertips",
        ),
    ),
    tcp_offset_m=0.20,
    source="Robotiq 2F-85/2F-140 datasheet: about 1.0 kg, about 0.23 m from the flange to the open fingertips; "
    "the TCP sits between the fingertips, 0.20 m from the flange. Measure your own gripper before relying on these",
)

#: The shipped arms, by name.
MODELS: dict[str, URModel] = {m.name: m for m in (UR3E, UR5E, UR10E, UR16E, UR20, UR30)}
#: The shipped tools, by variant suffix.
GRIPPERS: dict[str, Gripper] = {g.name: g for g in (ROBOTIQ_2F140,)}
