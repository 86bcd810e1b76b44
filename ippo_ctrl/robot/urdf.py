"""Any arm from its URDF: joint limits, collision capsules and the collision layout (:func:`read`, behind
:meth:`ippo_ctrl.robot.RobotModel.from_urdf`).

What the library needs of an arm, and where each comes from:

* **Kinematics and limits**: position, velocity and effort limits from the URDF's ``<limit>`` elements; the
  acceleration and jerk limits, which a URDF cannot hold, from the caller (or a conservative default, below).
  Joints other than revolute ones (a gripper's prismatic fingers, a mimic joint) are locked, each at the value
  ``locked_joints`` gives or else at the middle of its range, so the model keeps the arm's revolute chain.
* **Capsules**: every ``<collision>`` shape becomes a capsule that contains it, in its link's frame: a sphere is
  a capsule of zero length; a cylinder the capsule of the same radius over its axis (its end caps poke out by a
  radius); a capsule itself; a box the capsule along its longest edge with the radius of its cross-section's
  half-diagonal; a mesh the capsule along its vertices' principal axis that holds every vertex. A sphere inside
  another capsule of the same link merges into it: the common way URDFs spell a capsule (a cylinder with a sphere on
  each end, as the Panda's ``panda_collision.urdf`` does) becomes one capsule.
* **Layout** (:class:`~ippo_ctrl.robot.geometry.CollisionLayout`), by sampling ``samples`` configurations uniformly
  in the joint range (seeded):

  - *table exempt*: the links whose lowest capsule point has the same height in every sample (the base, and
    a link that only turns about the vertical axis above it);
  - *self pairs*: every pair of capsule links, except links on one rigid body or on neighbouring joints of the
    chain (they touch at the joint by design), the pairs the SRDF disables (``<disable_collisions>``), and the
    pairs whose capsules overlap in at least ``ALWAYS_OVERLAP`` of the samples (an overlap of the model, not a
    motion that can be avoided: MoveIt's "always in collision");
  - *feature links*: one per moving rigid body (the links on one joint form one), the exempt ones excluded.

Acceleration and jerk default to ``DEFAULT_ACCEL_PER_S`` times the velocity limit and ``DEFAULT_JERK_PER_S``
times that acceleration: the ratios of the UR e-Series defaults (pi rad/s, 8 rad/s^2, 100 rad/s^3). Give the
manufacturer's values where they exist.
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ElementTree
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import coal
import numpy as np
import pinocchio as pin

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import DataFileError, InvalidInputError
from ippo_ctrl.robot.geometry import CapsuleGeometry, CollisionLayout

LOG = logging.getLogger("ippo_ctrl")

#: Default acceleration limit per unit of velocity limit [1/s] (UR e-Series: 8 / pi).
DEFAULT_ACCEL_PER_S = 2.5
#: Default jerk limit per unit of acceleration limit [1/s] (UR e-Series: 100 / 8).
DEFAULT_JERK_PER_S = 12.5
#: A pair of capsules that overlaps in at least this share of the samples is not checked.
ALWAYS_OVERLAP = 0.95
#: A sphere that another shape of its link holds to within this [m] merges into it (rounding in URDF angles
#: such as rpy="1.57 0 0" moves the spheres a URDF puts on a cylinder's ends by a few micrometres).
MERGE_TOL_M = 1e-3
#: Height changes below this [m] count as none (table exemption).
HEIGHT_TOL_M = 1e-9


class UrdfArm(NamedTuple):
    """What :func:`read` found: the Pinocchio model (non-revolute joints locked), the URDF's path, the TCP frame,
    the acceleration and jerk limits, the capsules and the collision layout."""

    model: pin.Model
    path: Path
    tcp_frame: str
    acceleration: np.ndarray
    jerk: np.ndarray
    capsules: list[CapsuleGeometry]
    layout: CollisionLayout


def read(
    path: str | Path,
    srdf: str | Path | None = None,
    tcp_frame: str | None = None,
    *,
    collision: Sequence[CapsuleGeometry] | None = None,
    acceleration: object = None,
    jerk: object = None,
    locked_joints: Mapping[str, float] | None = None,
    package_dirs: Sequence[str | Path] = (),
    samples: int = 2000,
    seed: int = 0,
) -> UrdfArm:
    """Read an arm from a URDF (module docstring).

    Args:
        path: The URDF.
        srdf: An SRDF whose ``<disable_collisions>`` pairs are not checked; ``None``: sampling alone.
        tcp_frame: The frame whose origin is the tool centre point; ``None``: the last frame of the URDF.
        collision: The capsules to use instead of those made from the URDF's ``<collision>`` shapes.
        acceleration, jerk: Per-joint limits [rad/s^2], [rad/s^3] (shape (nq,) or one number); ``None``: the
            defaults of the module docstring (logged as a warning).
        locked_joints: Values [rad or m] of non-revolute joints to lock (others: the middle of their range).
        package_dirs: Folders that ``package://`` mesh paths resolve against (default: the URDF's parents).
        samples, seed: The layout's sampling.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"URDF not found: {path}")
    dirs = [str(d) for d in package_dirs] or [str(p) for p in path.resolve().parents]
    try:
        full = pin.buildModelFromUrdf(str(path))
        geometry = pin.buildGeomFromUrdf(full, str(path), pin.GeometryType.COLLISION, package_dirs=dirs)
    except (RuntimeError, ValueError) as exc:
        raise DataFileError(f"cannot load {path}: {exc}") from exc
    model, geometry = _lock_joints(full, geometry, dict(locked_joints or {}))
    if model.nq != model.nv or model.nq == 0:
        raise DataFileError(f"{path}: the arm must have revolute joints (nq = nv > 0). Got nq={model.nq}")
    frames = [f.name for f in model.frames]
    tcp = frames[-1] if tcp_frame is None else _validate.known_name(tcp_frame, frames, "TCP frame")
    nq = model.nq
    velocity = model.velocityLimit.copy()
    if np.any(velocity <= 0) or not np.all(np.isfinite(model.lowerPositionLimit)):
        raise DataFileError(f"{path}: every joint needs a position range and a velocity limit > 0 in <limit>")
    if acceleration is None or jerk is None:
        LOG.warning(
            "%s: no %s limits given; using %g x velocity [1/s] and %g x acceleration [1/s]",
            path.name,
            " and ".join(n for n, v in (("acceleration", acceleration), ("jerk", jerk)) if v is None),
            DEFAULT_ACCEL_PER_S,
            DEFAULT_JERK_PER_S,
        )
    accel = DEFAULT_ACCEL_PER_S * velocity if acceleration is None else _per_joint(acceleration, nq, "acceleration")
    jerks = DEFAULT_JERK_PER_S * accel if jerk is None else _per_joint(jerk, nq, "jerk")
    capsules = list(collision) if collision is not None else capsules_of(model, geometry)
    if not capsules:
        raise DataFileError(f"{path}: no collision shapes; give collision=[CapsuleGeometry(...), ...]")
    frame_names = set(frames)
    capsules = [c for c in capsules if c.link in frame_names]
    disabled = _srdf_pairs(Path(srdf)) if srdf is not None else set()
    layout = layout_by_sampling(model, capsules, disabled, samples, seed)
    return UrdfArm(model, path, tcp, accel, jerks, capsules, layout)


def _per_joint(value: object, nq: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(nq, float(arr))
    return _validate.vector(arr, nq, name)


def _lock_joints(
    model: pin.Model, geometry: pin.GeometryModel, values: dict[str, float]
) -> tuple[pin.Model, pin.GeometryModel]:
    """The model with every non-revolute joint locked (at ``values[name]``, else mid-range)."""
    unknown = set(values) - set(model.names)
    if unknown:
        raise InvalidInputError(f"locked_joints names no joint of the model: {sorted(unknown)}")
    locked, q_ref = [], pin.neutral(model)
    for jid in range(1, model.njoints):
        joint = model.joints[jid]
        name = model.names[jid]
        revolute = joint.shortname().startswith(("JointModelR", "JointModelRevoluteUnaligned")) and joint.nq == 1
        if revolute and name not in values:
            continue
        locked.append(jid)
        i = joint.idx_q
        low, high = model.lowerPositionLimit[i : i + joint.nq], model.upperPositionLimit[i : i + joint.nq]
        if name in values:
            q_ref[i : i + joint.nq] = values[name]
        elif np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
            q_ref[i : i + joint.nq] = (low + high) / 2
    if not locked:
        return model, geometry
    reduced, reduced_geometry = pin.buildReducedModel(model, geometry, locked, q_ref)
    return reduced, reduced_geometry


def capsules_of(model: pin.Model, geometry: pin.GeometryModel) -> list[CapsuleGeometry]:
    """A capsule holding each collision shape, in its link frame; spheres inside a capsule of the same link
    merged into it (module docstring)."""
    by_link: dict[str, list[tuple[np.ndarray, np.ndarray, float]]] = {}
    for obj in geometry.geometryObjects:
        frame = model.frames[obj.parentFrame]
        link = frame.name if frame.type == pin.FrameType.BODY else model.frames[frame.parentFrame].name
        # obj.placement is relative to the parent joint; the capsule lives in the link frame.
        in_link = frame.placement.inverse() * obj.placement
        a, b, radius = _enclosing_capsule(obj.geometry)
        by_link.setdefault(link, []).append((in_link.act(a), in_link.act(b), radius))
    out = []
    for link, shapes in by_link.items():
        kept = _merge_spheres(shapes)
        for k, (a, b, radius) in enumerate(kept):
            out.append(CapsuleGeometry(link, f"{link}_{k}", tuple(a.tolist()), tuple(b.tolist()), float(radius)))
    return out


def _merge_spheres(shapes: list[tuple[np.ndarray, np.ndarray, float]]) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """``shapes`` without the spheres that another shape holds to within ``MERGE_TOL_M``; the holder's radius
    grows by what the sphere stuck out (so the result still holds it). Of two equal spheres, the first stays."""
    out = list(shapes)
    i = 0
    while i < len(out):
        a, b, radius = out[i]
        if np.allclose(a, b):
            for j, (ja, jb, jr) in enumerate(out):
                if j == i or (np.allclose(ja, jb) and j > i):
                    continue
                excess = _excess((ja, jb, jr), a, radius)
                if excess <= MERGE_TOL_M:
                    out[j] = (ja, jb, jr + max(excess, 0.0))
                    del out[i]
                    break
            else:
                i += 1
        else:
            i += 1
    return out


def _excess(capsule: tuple[np.ndarray, np.ndarray, float], center: np.ndarray, radius: float) -> float:
    """How far [m] the sphere (``center``, ``radius``) reaches out of ``capsule`` (a, b, r); <= 0 inside."""
    a, b, r = capsule
    ab = b - a
    length = float(ab @ ab)
    t = 0.0 if length == 0.0 else float(np.clip((center - a) @ ab / length, 0.0, 1.0))
    return float(np.linalg.norm(center - (a + t * ab))) + radius - r


def _enclosing_capsule(shape: coal.CollisionGeometry) -> tuple[np.ndarray, np.ndarray, float]:
    """A capsule (a, b, radius) in the shape's own frame that holds the shape."""
    if isinstance(shape, coal.Sphere):
        return np.zeros(3), np.zeros(3), float(shape.radius)
    if isinstance(shape, coal.Capsule | coal.Cylinder):
        h = float(shape.halfLength)
        return np.array([0.0, 0.0, -h]), np.array([0.0, 0.0, h]), float(shape.radius)
    if isinstance(shape, coal.Box):
        half = np.asarray(shape.halfSide, dtype=float)
        axis = int(np.argmax(half))
        a, b = np.zeros(3), np.zeros(3)
        a[axis], b[axis] = -half[axis], half[axis]
        return a, b, float(np.linalg.norm(np.delete(half, axis)))
    vertices = _vertices(shape)
    if vertices is None or len(vertices) == 0:
        raise DataFileError(f"collision shape {type(shape).__name__} is not supported; give collision= capsules")
    center = vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(vertices - center, full_matrices=False)
    axis = vt[0]
    along = (vertices - center) @ axis
    across = np.linalg.norm((vertices - center) - np.outer(along, axis), axis=1)
    radius = float(across.max())
    # Shorten the segment where the round ends still hold every vertex: for each vertex the segment must reach
    # along - sqrt(r^2 - across^2) (top) and along + sqrt(...) (bottom).
    reach = np.sqrt(np.maximum(radius**2 - across**2, 0.0))
    top, bottom = float(np.max(along - reach)), float(np.min(along + reach))
    if bottom > top:
        bottom = top = float((bottom + top) / 2)
    return center + bottom * axis, center + top * axis, radius


def _vertices(shape: coal.CollisionGeometry) -> np.ndarray | None:
    for name in ("vertices", "points"):
        getter = getattr(shape, name, None)
        if getter is None:
            continue
        try:
            values = getter() if callable(getter) else getter
            return np.array([np.asarray(v, dtype=float) for v in values]).reshape(-1, 3)
        except (TypeError, ValueError, RuntimeError):
            continue
    return None


def _srdf_pairs(path: Path) -> set[frozenset[str]]:
    """The link pairs an SRDF's ``<disable_collisions>`` elements name."""
    try:
        root = ElementTree.parse(path).getroot()
    except (OSError, ElementTree.ParseError) as exc:
        raise DataFileError(f"cannot read the SRDF {path}: {exc}") from exc
    return {frozenset((e.get("link1", ""), e.get("link2", ""))) for e in root.iter("disable_collisions")}


def layout_by_sampling(
    model: pin.Model, caps: Sequence[CapsuleGeometry], disabled: set[frozenset[str]], samples: int, seed: int
) -> CollisionLayout:
    """The collision layout of the capsules ``caps`` on ``model`` (module docstring)."""
    links = sorted({c.link for c in caps}, key=lambda n: model.getFrameId(n))
    joint_of = {n: model.frames[model.getFrameId(n)].parentJoint for n in links}
    rng = np.random.default_rng(seed)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    qs = lo + (hi - lo) * rng.random((samples, model.nq))
    data = model.createData()
    shapes = [coal.Capsule(c.radius, float(np.linalg.norm(np.subtract(c.b, c.a)))) for c in caps]
    lowest = np.empty((samples, len(links)))
    candidates = [
        (i, j)
        for i in range(len(caps))
        for j in range(i + 1, len(caps))
        if _may_collide(caps[i].link, caps[j].link, joint_of, model, disabled)
    ]
    overlaps = np.zeros(len(candidates))
    request, result = coal.DistanceRequest(), coal.DistanceResult()
    for s, q in enumerate(qs):
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        poses = [_capsule_pose(data.oMf[model.getFrameId(c.link)], c) for c in caps]
        ends: dict[str, float] = {}
        for c, pose in zip(caps, poses, strict=True):
            z = min(pose.act(np.array([0.0, 0.0, h]))[2] for h in (-_half(c), _half(c))) - c.radius
            ends[c.link] = min(ends.get(c.link, np.inf), z)
        lowest[s] = [ends[n] for n in links]
        for k, (i, j) in enumerate(candidates):
            result.clear()
            d = coal.distance(shapes[i], _transform(poses[i]), shapes[j], _transform(poses[j]), request, result)
            overlaps[k] += d < 0.0
    exempt = tuple(n for k, n in enumerate(links) if np.ptp(lowest[:, k]) <= HEIGHT_TOL_M)
    pairs: list[tuple[str, str]] = []
    for (i, j), count in zip(candidates, overlaps, strict=True):
        pair = (caps[i].link, caps[j].link)
        if count < ALWAYS_OVERLAP * samples and pair not in pairs and pair[::-1] not in pairs:
            pairs.append(pair)
    features: dict[str, tuple[str, ...]] = {}
    by_joint: dict[int, list[str]] = {}
    for n in links:
        if n not in exempt:
            by_joint.setdefault(joint_of[n], []).append(n)
    for members in by_joint.values():
        features[members[0]] = tuple(members)
    return CollisionLayout(exempt, tuple(pairs), features)


def _may_collide(a: str, b: str, joint_of: dict[str, int], model: pin.Model, disabled: set[frozenset[str]]) -> bool:
    """Not one rigid body, not neighbouring joints of the chain, not disabled by the SRDF."""
    ja, jb = joint_of[a], joint_of[b]
    if a == b or ja == jb or frozenset((a, b)) in disabled:
        return False
    return model.parents[ja] != jb and model.parents[jb] != ja


def _half(c: CapsuleGeometry) -> float:
    return float(np.linalg.norm(np.subtract(c.b, c.a))) / 2


def _capsule_pose(link_pose: pin.SE3, c: CapsuleGeometry) -> pin.SE3:
    """World pose of the capsule's own frame (its axis along z, centred)."""
    a, b = np.asarray(c.a, dtype=float), np.asarray(c.b, dtype=float)
    axis = b - a
    length = float(np.linalg.norm(axis))
    rotation = (
        np.eye(3) if length == 0.0 else pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), axis / length).matrix()
    )
    return link_pose * pin.SE3(rotation, (a + b) / 2)


def _transform(pose: pin.SE3) -> coal.Transform3s:
    return coal.Transform3s(pose.rotation, pose.translation)
