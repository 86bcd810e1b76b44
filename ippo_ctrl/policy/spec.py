"""What a policy's input and output mean: :class:`PolicySpec`, stored in its folder's ``config.json``.

A policy reads one observation layout (:class:`ObservationSpec`: the robot and TCP whose positions it holds,
how many obstacle slots, which values per obstacle, what an empty slot holds) and maps its action one way
(:class:`~ippo_ctrl.policy.action.ActionSpec`). Both are written into ``config.json`` as ``"observation"``
and ``"action"``; an older folder that lacks them gets them derived from its ``env_kwargs`` and
``observation_size`` (:meth:`PolicySpec.from_settings`, the env's own defaults for the settings it omits).
The values themselves come from :class:`~ippo_ctrl.policy.features.Features`; this module says where they
sit. The ``"observation"`` entry of ``policies/ur5e_reach_obstacles/config.json`` (``names`` shortened)::

    {"size": 37, "names": ["q1", ..., "d_obs_3", "d_obs_1_dq1", ..., "d_obs_3_dq6"],
     "slots": {"q": [0, 6], "tcp": [6, 9], "target": [9, 12], "error": [12, 13], "error_xyz": [13, 16],
               "d_obs": [16, 19], "d_obs_gradient": [19, 37]},
     "robot": "ur5e_2f140", "tcp_frame": "tcp", "n_obstacles": 3, "obstacle_features": "gradient",
     "far_distance_m": 1.0, "padding": [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}

A policy run with an env, robot or observation other than its own raises :class:`PolicyMismatchError`
(:func:`check_match`), unless the caller allows the mismatch, which then warns.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import ConfigurationError, InvalidInputError, UnknownNameError
from ippo_ctrl.policy.action import ActionSpec
from ippo_ctrl.policy.features import (
    BASE_NAMES,
    OBSTACLE_FEATURES,
    observation_names,
    values_per_obstacle,
)
from ippo_ctrl.robot.model import ROBOTS, RobotModel

#: The ``d_obs`` value of an empty obstacle slot [m] (and, with ``"geometry"``, the height of the obstacle
#: such a slot describes above the nearest link and the TCP): far beyond the 0.2-0.3 m at which obstacles
#: affect a reach.
FAR_DISTANCE_M = 1.0
#: The slots every observation starts with, in order, and their sizes: joint positions [rad], TCP position
#: [m], target position [m], error norm [m], error per axis [m] (see :mod:`ippo_ctrl.policy.features`).
BASE_SLOTS = (("q", 6), ("tcp", 3), ("target", 3), ("error", 1), ("error_xyz", 3))
#: The slot that follows ``d_obs`` for each ``obstacle_features`` with values beyond the distance.
EXTRA_SLOT = {"geometry": "obstacle_geometry", "gradient": "d_obs_gradient"}
#: Largest gap between an observation's TCP position and forward kinematics of its joints that counts as the
#: same TCP [m]: float32 observations round positions by about 1e-7 m, another TCP is centimetres away.
TCP_TOLERANCE_M = 1e-4


class PolicyMismatchError(ConfigurationError, InvalidInputError):
    """A policy run with an env, a robot or an observation other than the ones it was trained with."""


def _slots(n_obstacles: int, obstacle_features: str) -> dict[str, tuple[int, int]]:
    """``{slot: (start, stop)}`` of the layout, in order."""
    slots: dict[str, tuple[int, int]] = {}
    start = 0
    for name, size in BASE_SLOTS:
        slots[name] = (start, start + size)
        start += size
    if n_obstacles:
        slots["d_obs"] = (start, start + n_obstacles)
        start += n_obstacles
        extra = (values_per_obstacle(obstacle_features) - 1) * n_obstacles
        if extra:
            slots[EXTRA_SLOT[obstacle_features]] = (start, start + extra)
    return slots


@dataclass(frozen=True)
class ObservationSpec:
    """The observation layout a policy reads (see the module docstring).

    Attributes:
        robot: Shipped robot description whose joints and TCP the observation describes
            (:meth:`~ippo_ctrl.robot.model.RobotModel.from_name`).
        tcp_frame: The frame whose origin is the observation's TCP position (``"tcp"`` for ``ur5e_2f140``,
            ``"tool0"`` for ``ur5e``); positions are in the robot's base frame [m].
        n_obstacles: Obstacle slots, each ``values_per_obstacle(obstacle_features)`` values.
        obstacle_features: ``"distance"``, ``"geometry"`` or ``"gradient"`` (:mod:`ippo_ctrl.policy.features`).
        far_distance_m: What an empty obstacle slot holds as its distance [m] (:attr:`padding`).
    """

    robot: str = "ur5e"
    tcp_frame: str = "tool0"
    n_obstacles: int = 0
    obstacle_features: str = "distance"
    far_distance_m: float = FAR_DISTANCE_M

    def __post_init__(self) -> None:
        _validate.known_name(self.obstacle_features, OBSTACLE_FEATURES, "obstacle_features")
        if not (isinstance(self.n_obstacles, int) and not isinstance(self.n_obstacles, bool) and self.n_obstacles >= 0):
            raise ConfigurationError(f"ObservationSpec.n_obstacles must be an int >= 0. Got: {self.n_obstacles!r}")
        far = self.far_distance_m
        if not (isinstance(far, int | float) and not isinstance(far, bool) and math.isfinite(far) and far > 0.0):
            raise ConfigurationError(f"ObservationSpec.far_distance_m must be a finite number > 0. Got: {far!r}")
        for name in ("robot", "tcp_frame"):
            if not (isinstance(getattr(self, name), str) and getattr(self, name)):
                raise ConfigurationError(
                    f"ObservationSpec.{name} must be a non-empty name. Got: {getattr(self, name)!r}"
                )

    @property
    def size(self) -> int:
        """Number of values."""
        return len(BASE_NAMES) + self.n_obstacles * values_per_obstacle(self.obstacle_features)

    @property
    def names(self) -> tuple[str, ...]:
        """Name of every value, in order (:func:`~ippo_ctrl.policy.features.observation_names`)."""
        return observation_names(self.n_obstacles, self.obstacle_features)

    @functools.cached_property
    def _slot_table(self) -> dict[str, tuple[int, int]]:
        return _slots(self.n_obstacles, self.obstacle_features)

    @functools.cached_property
    def _padding(self) -> np.ndarray:
        padding = np.zeros(values_per_obstacle(self.obstacle_features))
        padding[0] = self.far_distance_m
        if self.obstacle_features == "geometry":  # an obstacle far above the nearest link (wz) and the TCP (cz)
            padding[1 + 2] = padding[1 + 5] = self.far_distance_m
        return padding

    @property
    def slots(self) -> dict[str, tuple[int, int]]:
        """``{slot: (start, stop)}``: :data:`BASE_SLOTS`, then ``"d_obs"`` and the values per obstacle beyond
        it (:data:`EXTRA_SLOT`), which hold each obstacle's block in obstacle order."""
        return dict(self._slot_table)

    def slot(self, name: str) -> slice:
        """The indices of one slot (:attr:`slots`)."""
        return slice(*self._slot_table[_validate.known_name(name, self._slot_table, "observation slot")])

    @property
    def padding(self) -> tuple[float, ...]:
        """What an empty obstacle slot holds: its distance, then its values beyond the distance (``"geometry"``:
        an obstacle ``far_distance_m`` above the nearest link and the TCP; ``"gradient"``: zeros, a distance
        that no joint changes)."""
        return tuple(self._padding.tolist())

    def arrange(self, obs: np.ndarray, n_present: int) -> np.ndarray:
        """This layout from a :class:`~ippo_ctrl.policy.features.Features` observation of ``n_present``
        obstacles (shape (16 + n_present * values_per_obstacle,)): the obstacles nearest first, the
        ``n_obstacles`` nearest of them where there are more, empty slots with :attr:`padding` where there are
        fewer. Without obstacle slots ``obs`` itself."""
        n = self.n_obstacles
        if n == 0:
            return obs
        start = self._slot_table["d_obs"][0]
        if n_present == n:  # the common case, in a few Python steps: the slots reordered nearest first
            d_list = obs[start : start + n].tolist()
            nearest_first = sorted(range(n), key=d_list.__getitem__)  # stable, as argsort's "stable"
            if nearest_first == list(range(n)):
                return obs
            return obs[self._permutation(tuple(nearest_first))]
        d_obs = obs[start : start + n_present]
        order = np.argsort(d_obs, kind="stable")[:n]
        k = order.shape[0]
        padding = self._padding
        d = np.full(n, padding[0])
        d[:k] = d_obs[order]
        if padding.shape[0] == 1:
            return np.concatenate([obs[:start], d])
        extra = np.tile(padding[1:], (n, 1))
        extra[:k] = obs[start + n_present :].reshape(n_present, padding.shape[0] - 1)[order]
        return np.concatenate([obs[:start], d, extra.ravel()])

    @functools.cached_property
    def _permutations(self) -> dict[tuple[int, ...], np.ndarray]:
        """:meth:`_permutation`'s results, per ordering."""
        return {}

    def _permutation(self, order: tuple[int, ...]) -> np.ndarray:
        """The indices that lay a full observation's obstacle values out in ``order`` (one per ordering, kept)."""
        cache = self._permutations
        if order not in cache:
            start, n = self._slot_table["d_obs"][0], self.n_obstacles
            width = self._padding.shape[0] - 1
            index = [*range(start), *(start + k for k in order)]
            index += [start + n + k * width + j for k in order for j in range(width)]
            cache[order] = np.array(index)
        return cache[order]

    def tcp_error_m(self, obs: np.ndarray, robot: RobotModel) -> float:
        """Distance [m] between ``obs``'s TCP position and ``robot``'s TCP at ``obs``'s joint positions (0 when
        the observation comes from that robot; runs forward kinematics, a few microseconds)."""
        q, tcp = self.slot("q"), self.slot("tcp")
        return float(np.linalg.norm(robot.tcp_position(obs[q]) - obs[tcp]))

    def differences(self, other: ObservationSpec, mine: str = "the policy's") -> list[str]:
        """What ``other`` has that this spec does not (``far_distance_m`` aside: empty slots never occur in
        an env), each as ``"robot 'ur5e' (the policy's: 'ur5e_2f140')"``, ``mine`` naming this spec's value."""
        out = []
        for name, label in (
            ("robot", "robot"),
            ("tcp_frame", "TCP frame"),
            ("n_obstacles", "obstacle slots"),
            ("obstacle_features", "obstacle_features"),
        ):
            ours, theirs = getattr(self, name), getattr(other, name)
            if ours != theirs:
                out.append(f"{label} {theirs!r} ({mine}: {ours!r})")
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the fields, with the layout they imply (``size``, ``names``, ``slots``, ``padding``)
        for a reader of ``config.json``."""
        return {
            "size": self.size,
            "names": list(self.names),
            "slots": {name: list(bounds) for name, bounds in self.slots.items()},
            "robot": self.robot,
            "tcp_frame": self.tcp_frame,
            "n_obstacles": self.n_obstacles,
            "obstacle_features": self.obstacle_features,
            "far_distance_m": self.far_distance_m,
            "padding": list(self.padding),
        }

    @classmethod
    def from_dict(cls, fields: Mapping[str, Any]) -> ObservationSpec:
        """The spec :meth:`to_dict` wrote; the layout values it holds must be the ones its fields imply.

        Raises:
            ConfigurationError: A missing or bad field, or a layout that contradicts the fields.
        """
        try:
            spec = cls(
                robot=str(fields["robot"]),
                tcp_frame=str(fields["tcp_frame"]),
                n_obstacles=int(fields["n_obstacles"]),
                obstacle_features=str(fields["obstacle_features"]),
                far_distance_m=float(fields.get("far_distance_m", FAR_DISTANCE_M)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigurationError(f"observation spec is incomplete or malformed: {exc!r}") from exc
        written = spec.to_dict()
        for key in ("size", "names", "slots", "padding"):
            if key in fields and fields[key] != written[key]:
                raise ConfigurationError(
                    f"observation spec's {key} must be the one its fields imply: {written[key]!r}. Got: {fields[key]!r}"
                )
        return spec

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any], observation_size: int | None = None) -> ObservationSpec:
        """The spec of a reaching env's settings (``robot``, ``n_obstacles``, ``obstacle_features``; the envs'
        defaults for the ones missing). Without ``n_obstacles`` the count follows from ``observation_size``.

        Raises:
            ConfigurationError: ``observation_size`` is not ``16 + values_per_obstacle`` per obstacle, or
                disagrees with ``n_obstacles``; neither is given.
        """
        robot = str(settings.get("robot", "ur5e"))
        _validate.known_name(robot, ROBOTS, "robot")
        features = str(settings.get("obstacle_features", "distance"))
        _validate.known_name(features, OBSTACLE_FEATURES, "obstacle_features")
        per = values_per_obstacle(features)
        base = len(BASE_NAMES)
        if "n_obstacles" in settings:
            n = settings["n_obstacles"]
        elif observation_size is None:
            raise ConfigurationError("an observation spec needs n_obstacles or observation_size")
        else:
            extra = int(observation_size) - base
            if extra < 0 or extra % per:
                raise ConfigurationError(
                    f"policy observation_size must be {base} + {per} per obstacle "
                    f"(obstacle_features {features!r}). Got: {observation_size}"
                )
            n = extra // per
        spec = cls(robot=robot, tcp_frame=ROBOTS[robot][2], n_obstacles=n, obstacle_features=features)
        if observation_size is not None and spec.size != observation_size:
            raise ConfigurationError(
                f"policy observation_size must be {spec.size} ({n} obstacles, obstacle_features {features!r}). "
                f"Got: {observation_size}"
            )
        return spec

    def describe(self) -> str:
        """One line for messages: ``"16 values of robot 'ur5e_2f140' (TCP 'tcp'), no obstacles"``."""
        obstacles = (
            f"{self.n_obstacles} obstacle slots ({self.obstacle_features!r})" if self.n_obstacles else "no obstacles"
        )
        return f"{self.size} values of robot {self.robot!r} (TCP {self.tcp_frame!r}), {obstacles}"


@dataclass(frozen=True)
class PolicySpec:
    """A policy's observation layout and action mapping: ``config.json``'s ``"observation"`` and ``"action"``.

    Attributes:
        observation: What the policy reads (:class:`ObservationSpec`).
        action: What its action means (:class:`~ippo_ctrl.policy.action.ActionSpec`).
    """

    observation: ObservationSpec
    action: ActionSpec

    def to_dict(self) -> dict[str, Any]:
        """``{"observation": ..., "action": ...}``, JSON-ready."""
        return {"observation": self.observation.to_dict(), "action": dataclasses.asdict(self.action)}

    @classmethod
    def from_dict(cls, fields: Mapping[str, Any]) -> PolicySpec:
        """The spec :meth:`to_dict` wrote (:class:`ConfigurationError` on a bad or contradictory field)."""
        try:
            action = ActionSpec(**fields["action"])
        except (KeyError, TypeError) as exc:
            raise ConfigurationError(f"action spec is incomplete or malformed: {exc!r}") from exc
        return cls(ObservationSpec.from_dict(fields["observation"]), action)

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any], observation_size: int | None = None) -> PolicySpec:
        """The spec of a reaching env's settings (:meth:`ObservationSpec.from_settings`,
        :meth:`ActionSpec.from_settings`)."""
        return cls(ObservationSpec.from_settings(settings, observation_size), ActionSpec.from_settings(settings))

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> PolicySpec:
        """The spec of a policy's ``config.json``: the stored one, or, in a folder without it, the one its
        ``env_kwargs`` and ``observation_size`` imply. Raises :class:`ConfigurationError`."""
        size = int(meta["observation_size"])
        settings = meta.get("env_kwargs", {})
        if "observation" not in meta and "action" not in meta:
            return cls.from_settings(settings, size)
        spec = cls.from_dict(meta)
        if spec.observation.size != size:
            raise ConfigurationError(
                f"the observation spec's size must be observation_size {size}. Got: {spec.observation.size}"
            )
        try:
            implied = cls.from_settings(settings, size)
        except (ConfigurationError, UnknownNameError):  # settings of an env other than the reaching envs
            return spec
        contradictions = implied.differences(spec, mine="env_kwargs give")
        if contradictions:  # e.g. a spec copied from another policy's config.json
            raise ConfigurationError(
                f"the stored observation and action spec contradicts env_kwargs: {'; '.join(contradictions)}"
            )
        return spec

    def differences(self, other: PolicySpec, mine: str = "the policy's") -> list[str]:
        """What ``other`` has that this spec does not (:meth:`ObservationSpec.differences`, and each action
        setting)."""
        out = self.observation.differences(other.observation, mine)
        for f in dataclasses.fields(ActionSpec):
            ours, theirs = getattr(self.action, f.name), getattr(other.action, f.name)
            if ours != theirs:
                out.append(f"action {f.name} {theirs!r} ({mine}: {ours!r})")
        return out


def check_match(differences: list[str], what: str, remedy: str, allow_mismatch: bool = False) -> None:
    """Raise :class:`PolicyMismatchError` when ``differences`` (from :meth:`PolicySpec.differences`) is not
    empty; with ``allow_mismatch`` warn instead.

    Args:
        differences: What differs, each as the policy's value against the other one.
        what: What the policy is run with, e.g. ``"env ippo_ctrl/UR5eReach-v0"``.
        remedy: How to get the right one, e.g. ``"use policy.make_env()"``.
        allow_mismatch: Warn (``UserWarning``) and go on.
    """
    if not differences:
        return
    message = f"{what} differs from what the policy was trained with: {'; '.join(differences)}"
    if allow_mismatch:
        warnings.warn(f"{message} (allowed: allow_mismatch=True)", stacklevel=3)
        return
    raise PolicyMismatchError(f"{message}. {remedy}, or pass allow_mismatch=True to run it anyway")


#: The remedy the mismatch messages name.
REMEDY = (
    "Use policy.make_env() for the env the policy was trained in, and Controller(policy) or "
    "Controller.from_pretrained(name) (robot=None) for its robot"
)
