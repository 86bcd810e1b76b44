"""What a closed-loop episode writes into a telemetry record besides a loop's channels: the episode's settings
(the ``info`` of its ``/run`` start) and each cycle's simulator row (the ``/sim`` channel), so that
:mod:`ippo_ctrl.view.replay` rebuilds its :class:`~ippo_ctrl.sim.closed_loop.Trace` and
:class:`~ippo_ctrl.sim.closed_loop.EpisodeResult`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ippo_ctrl.control import Controller
from ippo_ctrl.scene.sampling import Scene
from ippo_ctrl.scene.shapes import shape_to_dict

#: The :class:`~ippo_ctrl.sim.closed_loop.Trace` columns of ``/sim`` besides the measured ``q`` and ``qd``.
SIM_ROW = ("tcp_m", "error_m", "sim_obstacle_clearance_m", "sim_table_clearance_m", "contact", "tracking_gap_rad")


def episode_info(
    controller: Controller,
    scene: Scene,
    cycles: int,
    thresholds_mm: Sequence[float],
    seed: int | None,
    moving: bool,
    start_contact: bool,
) -> dict[str, Any]:
    """The settings of an episode of ``cycles`` cycles of ``controller`` on ``scene`` (JSON-ready; each
    obstacle as :func:`~ippo_ctrl.scene.shapes.shape_to_dict` writes it)."""
    robot = controller.robot
    return {
        "seed": seed,
        "mode": controller.config.mode,
        "moving": moving,
        "dt_s": controller.dt_s,
        "cycles": cycles,
        "target": scene.target.tolist(),
        "obstacles": [shape_to_dict(o) for o in scene.obstacles],
        "start_contact": bool(start_contact),
        "thresholds_mm": list(thresholds_mm),
        "tracking_tolerance_rad": controller.config.tracking_tolerance_rad,
        "speed_limit_rad_s": robot.limits.velocity.tolist(),
        "robot": robot.urdf_path.stem,
        "joint_names": list(robot.joint_names),
    }


def sim_row(log: object, k: int, q: np.ndarray, qd: np.ndarray) -> dict[str, Any]:
    """Row ``k`` of ``log`` (a :class:`~ippo_ctrl.sim.closed_loop.TraceRecorder`) as ``/sim`` carries it, with
    the measured ``q`` [rad] and ``qd`` [rad/s]."""
    return {"q": q, "qd": qd, **{name: getattr(log, name)[k] for name in SIM_ROW}}
