"""Obstacle shapes in the robot's base frame: spheres (the paper's obstacles) and half-spaces (the table)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ippo_ctrl import _validate
from ippo_ctrl.exceptions import InvalidInputError


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Sphere:
    """A spherical obstacle.

    Attributes:
        center: Centre in the base frame [m], shape (3,).
        radius: Radius [m], > 0. The paper's obstacles have a 0.05 m diameter, so 0.025.
        velocity: Linear velocity of the centre [m/s], shape (3,); zero for a static obstacle. The safety
            filter uses it to brake ahead of an obstacle that moves toward the arm.
    """

    center: np.ndarray
    radius: float = 0.025
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _frozen(_validate.vector(self.center, 3, "Sphere.center")))
        object.__setattr__(self, "radius", _validate.positive(self.radius, "Sphere.radius"))
        object.__setattr__(self, "velocity", _frozen(_validate.vector(self.velocity, 3, "Sphere.velocity")))

    def moved_to(self, center: np.ndarray) -> Sphere:
        """The same sphere (radius, velocity) at a new centre [m]."""
        return Sphere(center, self.radius, self.velocity)

    def __repr__(self) -> str:
        c = ", ".join(f"{v:.3f}" for v in self.center)
        return f"Sphere(center=({c}), radius={self.radius:.3f})"


@dataclass(frozen=True, eq=False)
class HalfSpace:
    """The solid ``{x : normal . x <= offset}`` [m], e.g. a table whose top is the plane ``z = height``.

    Attributes:
        normal: Outward unit normal of the boundary plane, shape (3,); normalised on construction.
        offset: Signed distance of the plane from the origin along ``normal`` [m].
    """

    normal: np.ndarray
    offset: float = 0.0

    def __post_init__(self) -> None:
        n = _validate.vector(self.normal, 3, "HalfSpace.normal")
        norm = float(np.linalg.norm(n))
        if norm < 1e-9:
            raise InvalidInputError(f"HalfSpace.normal must be non-zero. Got: {n.tolist()}")
        object.__setattr__(self, "normal", _frozen(n / norm))
        object.__setattr__(self, "offset", float(_validate.vector([self.offset], 1, "HalfSpace.offset")[0]))

    @classmethod
    def table_top(cls, height: float = 0.0) -> HalfSpace:
        """A table occupying ``z <= height`` [m]; the robot base stands on it at ``height = 0``."""
        return cls(np.array([0.0, 0.0, 1.0]), height)

    def signed_distance(self, point: np.ndarray) -> float:
        """Distance of ``point`` [m] above the boundary (negative inside the solid)."""
        return float(self.normal @ np.asarray(point, dtype=float) - self.offset)
