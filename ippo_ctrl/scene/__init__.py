"""The scene: obstacle shapes (:mod:`~ippo_ctrl.scene.shapes`, point clouds among them) and the paper's scene
distribution (:mod:`~ippo_ctrl.scene.sampling`: workspace, obstacle region, start pose)."""

from ippo_ctrl.scene.cell import Cell
from ippo_ctrl.scene.shapes import (
    OBSTACLE_TYPES,
    Box,
    Capsule,
    ConvexMesh,
    Cylinder,
    HalfSpace,
    Obstacle,
    PointCloud,
    Sphere,
)

__all__ = [
    "OBSTACLE_TYPES",
    "Box",
    "Capsule",
    "Cell",
    "ConvexMesh",
    "Cylinder",
    "HalfSpace",
    "Obstacle",
    "PointCloud",
    "Sphere",
]
