"""The records of :class:`~ippo_ctrl.robot.collision.CollisionModel`'s queries: what a pair is (:class:`PairInfo`),
one pair near the arm (:class:`NearPair`), the near pairs as arrays (:class:`NearSet`, what the safety filter's
rows take) and every pair's distance (:class:`Distances`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class PairInfo:
    """What a row of :class:`Distances` refers to.

    Attributes:
        kind: ``"obstacle"``, ``"table"`` or ``"self"``.
        link: Link of the robot capsule (the pair's first shape).
        capsule: Name of that capsule.
        other: ``"obstacle_<i>"``, ``"table"``, or the name of the other robot capsule.
        other_link: Link of the other capsule for ``"self"`` pairs, else ``None``.
        obstacle: Obstacle index for ``"obstacle"`` pairs, else -1.
        end: For ``"table"`` pairs, which end of the capsule's segment (``"a"`` or ``"b"``) the pair's sphere
            sits on (see :class:`CollisionModel`); else ``""``.
    """

    kind: str
    link: str
    capsule: str
    other: str
    other_link: str | None = None
    obstacle: int = -1
    end: str = ""


class NearPair(NamedTuple):
    """One pair inside the influence distance, from :meth:`CollisionModel.near_pairs`.

    Attributes:
        index: Row of the pair in :attr:`CollisionModel.pairs`.
        distance: Signed surface distance [m].
        point_robot: Witness point on the robot capsule [m], shape (3,).
        point_other: Witness point on the other shape [m], shape (3,).
        normal: Unit vector from the robot capsule toward the other shape, shape (3,).
        info: What the pair is.
    """

    index: int
    distance: float
    point_robot: np.ndarray
    point_other: np.ndarray
    normal: np.ndarray
    info: PairInfo


#: Pair kinds, in the order :class:`NearSet` keeps them.
KINDS = ("obstacle", "table", "self")


class NearSet(NamedTuple):
    """The pairs inside the influence distance as arrays (k pairs), from :meth:`CollisionModel.near_set`.

    Rows are ordered by kind (obstacle pairs, then table, then self-collision); :meth:`of` selects one kind.

    Attributes:
        index: Row of each pair in :attr:`CollisionModel.pairs`, shape (k,).
        distance: Signed surface distance [m], shape (k,).
        point_robot: Witness point on the robot capsule [m], shape (k, 3).
        point_other: Witness point on the other shape [m], shape (k, 3); read from Coal for self pairs, and
            ``point_robot + distance * normal`` (the same point, as Coal places it) for obstacle and table pairs.
        normal: Coal's normal from the robot capsule toward the other shape, shape (k, 3).
        frame: Frame id of the robot capsule's link, shape (k,).
        other_frame: Frame id of the other capsule's link for self pairs, else -1, shape (k,).
        obstacle: Obstacle index for obstacle pairs, else -1, shape (k,).
        bounds: ``{kind: (start, stop)}``: the rows of each kind.
    """

    index: np.ndarray
    distance: np.ndarray
    point_robot: np.ndarray
    point_other: np.ndarray
    normal: np.ndarray
    frame: np.ndarray
    other_frame: np.ndarray
    obstacle: np.ndarray
    bounds: dict[str, tuple[int, int]]

    @property
    def size(self) -> int:
        """Number of pairs."""
        return int(self.index.shape[0])

    def of(self, kind: str) -> NearSet:
        """The pairs of one kind (views, no copies)."""
        start, stop = self.bounds.get(kind, (0, 0))
        cut = slice(start, stop)
        return NearSet(
            self.index[cut],
            self.distance[cut],
            self.point_robot[cut],
            self.point_other[cut],
            self.normal[cut],
            self.frame[cut],
            self.other_frame[cut],
            self.obstacle[cut],
            {kind: (0, stop - start)},
        )

    @classmethod
    def from_pairs(cls, pairs: Sequence[NearPair], frame_ids: dict[str, int]) -> NearSet:
        """A NearSet of ``pairs`` (sorted by kind), with frame ids from ``frame_ids`` (link name -> id)."""
        ordered = sorted(pairs, key=lambda p: KINDS.index(p.info.kind))
        bounds: dict[str, tuple[int, int]] = {}
        for row, p in enumerate(ordered):
            start, _ = bounds.get(p.info.kind, (row, row))
            bounds[p.info.kind] = (start, row + 1)
        k = len(ordered)
        return cls(
            np.array([p.index for p in ordered], dtype=int),
            np.array([p.distance for p in ordered], dtype=float),
            np.array([p.point_robot for p in ordered], dtype=float).reshape(k, 3),
            np.array([p.point_other for p in ordered], dtype=float).reshape(k, 3),
            np.array([p.normal for p in ordered], dtype=float).reshape(k, 3),
            np.array([frame_ids[p.info.link] for p in ordered], dtype=int),
            np.array([frame_ids[p.info.other_link] if p.info.other_link else -1 for p in ordered], dtype=int),
            np.array([p.info.obstacle for p in ordered], dtype=int),
            bounds,
        )


class Distances(NamedTuple):
    """Result of :meth:`CollisionModel.all_distances`, one row per pair (P pairs).

    Attributes:
        distance: Signed surface distance [m], shape (P,); negative when overlapping.
        point_robot: Witness point on the robot capsule [m], shape (P, 3).
        point_other: Witness point on the other shape [m], shape (P, 3).
        normal: Unit vector from the robot capsule toward the other shape, shape (P, 3): moving the other
            shape by ``delta * normal`` increases the distance by ``delta``.
        pairs: What each row is.
    """

    distance: np.ndarray
    point_robot: np.ndarray
    point_other: np.ndarray
    normal: np.ndarray
    pairs: tuple[PairInfo, ...]
