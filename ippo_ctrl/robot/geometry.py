"""What a robot's collision model is made of: its capsules (:class:`CapsuleGeometry`) and which of their pairs
are checked (:class:`CollisionLayout`)."""

from __future__ import annotations

import functools
from dataclasses import dataclass


@dataclass(frozen=True)
class CapsuleGeometry:
    """A collision capsule fixed to a link: segment ``a``-``b`` in the link frame [m] and ``radius`` [m]."""

    link: str
    name: str
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class CollisionLayout:
    """Which capsule pairs of an arm the collision model checks, and how the policy's features group them.

    Attributes:
        table_exempt: Links that stand on the table by design (their height never changes with the joints)
            and are not checked against it.
        self_pairs: Pairs of links whose capsules are checked against each other (self-collision).
        feature_links: The moving links of the policy's ``d_obs`` feature, each with the link frames whose
            capsules belong to it (a tool's link joins the link it is bolted to).
    """

    table_exempt: tuple[str, ...]
    self_pairs: tuple[tuple[str, str], ...]
    feature_links: dict[str, tuple[str, ...]]

    @classmethod
    def from_json(cls, data: dict[str, object]) -> CollisionLayout:
        """From a ``limits.json``'s ``"collision"`` entry (``table_exempt``, ``self_pairs``, ``feature_links``)."""
        exempt = tuple(str(x) for x in data["table_exempt"])  # type: ignore[union-attr]
        pairs = tuple((str(a), str(b)) for a, b in data["self_pairs"])  # type: ignore[union-attr, misc]
        features = {str(k): tuple(str(x) for x in v) for k, v in data["feature_links"].items()}  # type: ignore[union-attr]
        return cls(exempt, pairs, features)

    def checks_self(self, link_a: str, link_b: str) -> bool:
        """Whether the capsules of ``link_a`` and ``link_b`` are a self-collision pair (either order)."""
        return (link_a, link_b) in self._pair_set

    @functools.cached_property
    def _pair_set(self) -> frozenset[tuple[str, str]]:
        return frozenset(self.self_pairs) | frozenset((b, a) for a, b in self.self_pairs)
