"""``ippo-ctrl demo``: the pretrained controller reaching among obstacles in PyBullet, in closed loop.

The shipped policy ``ur5e_reach_obstacles`` behind the Controller (``"hybrid"`` by default: the policy leads,
differential IK finishes the reach; ``"policy"``: the policy alone, still smoothed and filtered) runs at the
2 ms control cycle against a simulated UR5e (:class:`ippo_ctrl.sim.closed_loop.ClosedLoop`) on ``scenes`` seeded
scenes of the paper's task (a target and three spheres, drawn as the gym env draws them for seeds ``seed``,
``seed + 1``, ...) and, unless ``moving=False``, one more scene (the next seed) where a fourth sphere comes at
the target from the side at ``speed_m_s`` and stops beside it (:func:`ippo_ctrl.scene.motion.approaching_obstacle`).

It prints one row per scene (success within 2 mm / 50 mm, final error, smallest clearance from the controller
and from PyBullet, step latency median / p99, contacts, statuses) and a summary line; writes ``demo.json``
(the rows and settings) and ``demo.png`` (TCP paths seen from above and from the side with targets and
obstacles, TCP error, clearance and joint speeds over time) into ``out``; with ``gif=True`` also ``demo.gif``
of the last scene, from PyBullet's TinyRenderer (headless, ~25 ms a frame); with ``record`` a telemetry record of
every scene (:mod:`ippo_ctrl.view.record`), from which ``ippo-ctrl replay --plot`` draws ``demo.png`` again; with
``view`` (a :class:`~ippo_ctrl.view.live.LiveView`, ``ippo-ctrl demo --view``) every scene runs in real time in the
browser, where the target and the obstacles can be dragged.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from ippo_ctrl.control import Controller, ControllerConfig
from ippo_ctrl.exceptions import InvalidInputError
from ippo_ctrl.scene.motion import ObstacleMotion, approaching_obstacle
from ippo_ctrl.scene.sampling import Scene
from ippo_ctrl.scene.shapes import (
    Box,
    Capsule,
    ConvexMesh,
    Cylinder,
    HalfSpace,
    Obstacle,
    PointCloud,
    Sphere,
    shape_to_dict,
)
from ippo_ctrl.sim.closed_loop import ClosedLoop, ClosedLoopConfig, EpisodeResult, scene_for_seed

POLICY = "ur5e_reach_obstacles"
#: One GIF frame every this many control cycles (50 ms: 20 frames/s, real time).
GIF_EVERY = 25
#: Points per curve in demo.png (traces are thinned to about this many; the paths stay smooth).
PLOT_POINTS = 500


def _table(results: list[EpisodeResult]) -> list[str]:
    header = (
        f"{'seed':>4}  {'scene':<7}  {'2 mm':>4}  {'50 mm':>5}  {'final err [mm]':>14}  {'min clear [mm]':>14}  "
        f"{'sim clear [mm]':>14}  {'step med/p99 [us]':>17}  {'contacts':>8}  status"
    )
    lines = [header, "-" * len(header)]
    for r in results:
        sim_clear = min(r.sim_min_obstacle_clearance_m, r.sim_min_table_clearance_m)
        sim_text = f"{1e3 * sim_clear:14.1f}" if np.isfinite(sim_clear) else f"{'> range':>14}"
        latency = f"{r.latency_us['median']:.0f}/{r.latency_us['p99']:.0f}"
        stops = "stopped" if r.stop_reason else ("limited" if r.statuses.get("limited") else "ok")
        lines.append(
            f"{r.seed:>4}  {'moving' if r.moving else 'static':<7}  {'yes' if r.success[2.0] else 'no':>4}  "
            f"{'yes' if r.success[50.0] else 'no':>5}  {1e3 * r.final_error_m:14.2f}  "
            f"{1e3 * r.min_clearance_m:14.1f}  {sim_text}  {latency:>17}  {r.contact_cycles:>8}  {stops}"
        )
    return lines


def _summary(results: list[EpisodeResult], mode: str) -> str:
    n = len(results)
    latency = np.concatenate([r.trace.latency_s for r in results]) * 1e6
    within2 = sum(r.success[2.0] for r in results)
    within50 = sum(r.success[50.0] for r in results)
    contacts = sum(r.contact for r in results)
    gap = max(r.max_tracking_gap_rad for r in results)
    stopped = sum(bool(r.stop_reason) for r in results)
    return (
        f"{n} scenes ({mode} mode): {within2}/{n} within 2 mm, {within50}/{n} within 50 mm, "
        f"{contacts} with contact, {stopped} stopped by the controller; Controller.step median "
        f"{np.median(latency):.0f} us, p99 {np.percentile(latency, 99):.0f} us; largest tracking gap {gap:.1e} rad"
    )


#: Points per rim of a cylinder (and per cap outline of a capsule) in the figure's outlines.
OUTLINE_POINTS = 48


def hull_2d(points: np.ndarray) -> np.ndarray:
    """The convex hull of 2-D ``points`` (n, 2), its corners counter-clockwise (k, 2) (Andrew's monotone
    chain)."""
    pts = np.unique(np.asarray(points, dtype=float), axis=0)  # sorted by x, then y
    if len(pts) < 3:
        return pts

    def turn(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        """The z component of ``(a - o) x (b - o)``: positive for a counter-clockwise turn."""
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    def half(rows: np.ndarray) -> list[np.ndarray]:
        chain: list[np.ndarray] = []
        for r in rows:
            while len(chain) >= 2 and turn(chain[-2], chain[-1], r) <= 0:
                chain.pop()
            chain.append(r)
        return chain

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def projected_outline(obstacle: Obstacle, i: int, j: int) -> np.ndarray:
    """The outline of a bounded obstacle seen along the third base axis: the convex hull (k, 2) [m] of its
    projection on base coordinates ``i`` and ``j`` (a box's or a mesh's corners, a cylinder's rims, a
    capsule's, a sphere's or a point cloud's voxel spheres' discs, sampled at :data:`OUTLINE_POINTS` per
    circle)."""
    if isinstance(obstacle, HalfSpace):
        raise InvalidInputError("a half-space has no outline (it is unbounded)")
    angles = np.linspace(0.0, 2 * np.pi, OUTLINE_POINTS, endpoint=False)
    circle = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    rotation, center = np.asarray(obstacle.rotation), np.asarray(obstacle.center)
    if isinstance(obstacle, Sphere | Capsule):
        # A sphere projects to a disc of its radius, so a capsule to the hull of its caps' discs.
        half = obstacle.length / 2 if isinstance(obstacle, Capsule) else 0.0
        ends = center + np.outer([-half, half], rotation[:, 2])
        points = np.concatenate([end[[i, j]] + obstacle.radius * circle for end in ends])
        return hull_2d(points)
    if isinstance(obstacle, PointCloud):
        flat = obstacle.sphere_centers[:, [i, j]]
        return hull_2d((flat[:, None, :] + obstacle.sphere_radius * circle[None]).reshape(-1, 2))
    if isinstance(obstacle, Box):
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        local = signs * (obstacle.size / 2)
    elif isinstance(obstacle, Cylinder):
        rim = obstacle.radius * np.concatenate([circle, np.zeros((OUTLINE_POINTS, 1))], axis=1)
        axis = np.array([0.0, 0.0, obstacle.length / 2])
        local = np.concatenate([rim - axis, rim + axis])
    elif isinstance(obstacle, ConvexMesh):
        local = obstacle.vertices
    else:
        raise InvalidInputError(f"not an obstacle shape: {type(obstacle).__name__}")
    return hull_2d((center + local @ rotation.T)[:, [i, j]])


def _draw_obstacle(ax: Any, obstacle: Obstacle, i: int, j: int, depth: float, **style: Any) -> None:
    """An obstacle in the view of base coordinates ``i``, ``j``: a bounded one as its projected outline, a
    half-space as its boundary's line in the plane where the third coordinate is ``depth`` [m] (nothing when
    its boundary is parallel to the view)."""
    import matplotlib.patches as patches

    if isinstance(obstacle, HalfSpace):
        k = 3 - i - j
        n = obstacle.normal[[i, j]]
        if float(n @ n) < 1e-12:
            return
        foot = n * (obstacle.offset - obstacle.normal[k] * depth) / float(n @ n)
        ax.axline(tuple(foot), tuple(foot + np.array([-n[1], n[0]])), color=style.get("fc"), ls="--", lw=1.2)
        return
    if isinstance(obstacle, Sphere):
        ax.add_patch(patches.Circle(tuple(obstacle.center[[i, j]]), obstacle.radius, **style))
        return
    if isinstance(obstacle, PointCloud):  # its voxel centres (its outline would fill a shelf's hollows)
        flat = obstacle.sphere_centers[:, [i, j]]
        ax.scatter(flat[:, 0], flat[:, 1], s=2, color=style.get("fc"), alpha=style.get("alpha"), linewidths=0)
        return
    ax.add_patch(patches.Polygon(projected_outline(obstacle, i, j), closed=True, **style))


def plot(results: list[EpisodeResult], scenes: list[Scene], path: Path, speed_limit: np.ndarray) -> None:
    """Top and side views of the TCP paths with targets and obstacles; error, clearance, joint speeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(16, 9))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    views = ((axes[0, 0], (0, 1), "top view", "x [m]", "y [m]"), (axes[0, 1], (1, 2), "side view", "y [m]", "z [m]"))
    for k, (r, scene) in enumerate(zip(results, scenes, strict=True)):
        color = colors[k % len(colors)]
        tr = r.trace
        every = max(1, tr.t_s.size // PLOT_POINTS)
        label = f"{r.seed}{' (moving)' if r.moving else ''}"
        for ax, (i, j), _, _, _ in views:
            ax.plot(tr.tcp_m[::every, i], tr.tcp_m[::every, j], color=color, lw=1.5, label=label)
            ax.plot(*scene.target[[i, j]], marker="*", ms=14, color=color, mec="k")
            ax.plot(tr.tcp_m[0, i], tr.tcp_m[0, j], marker="o", ms=4, color=color)
            depth = float(scene.target[3 - i - j])
            for m, obs in enumerate(scene.obstacles):
                moving = r.moving and m == len(scene.obstacles) - 1
                if moving:
                    path_ij = tr.obstacle_centers[:, m][:, [i, j]]
                    ax.plot(path_ij[:, 0], path_ij[:, 1], ls=":", color=color)
                    shown = obs.moved_to(tr.obstacle_centers[-1, m])  # where it ended
                else:
                    shown = obs
                _draw_obstacle(ax, shown, i, j, depth, fc=color, alpha=0.35, ec="k", lw=0.8)
        t = tr.t_s[::every]
        axes[1, 0].semilogy(t, np.maximum(1e3 * tr.error_m[::every], 1e-4), color=color, label=label)
        axes[1, 1].plot(t, 1e3 * np.minimum(tr.clearance_m[::every], 200.0), color=color, label=label)
        sim = np.minimum(tr.sim_obstacle_clearance_m, tr.sim_table_clearance_m)[::every]
        axes[1, 1].plot(t, 1e3 * np.where(np.isfinite(sim), sim, np.nan), color=color, ls="--", lw=0.8)
        axes[1, 2].plot(t, np.abs(tr.qd[::every]).max(axis=1), color=color, label=label)
    for ax, _, title, xlabel, ylabel in views:
        ax.set(title=f"TCP paths, {title} (stars: targets, shaded: obstacles)", xlabel=xlabel, ylabel=ylabel)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="best")
    moving = [r for r in results if r.moving]
    focus = moving[0] if moving else results[0]
    ax = axes[0, 2]
    every = max(1, focus.trace.t_s.size // PLOT_POINTS)
    for j in range(focus.trace.qd.shape[1]):
        ax.plot(focus.trace.t_s[::every], focus.trace.qd[::every, j], label=f"joint {j + 1}")
    ax.axhline(float(speed_limit.min()), color="k", ls=":", lw=0.8)
    ax.axhline(-float(speed_limit.min()), color="k", ls=":", lw=0.8)
    ax.set(title=f"joint speeds, scene {focus.seed} [rad/s] (dotted: limit)", xlabel="t [s]", ylabel="qd [rad/s]")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    axes[1, 0].axhline(2.0, color="k", ls=":", lw=0.8)
    axes[1, 0].axhline(50.0, color="k", ls=":", lw=0.8)
    axes[1, 0].set(title="TCP error (dotted: 2 and 50 mm)", xlabel="t [s]", ylabel="error [mm]")
    axes[1, 1].axhline(20.0, color="k", ls=":", lw=0.8)
    axes[1, 1].set(
        title="min clearance: controller (solid), PyBullet obstacle/table (dashed, < 100 mm)",
        xlabel="t [s]",
        ylabel="clearance [mm] (capped at 200)",
    )
    axes[1, 2].set(title="largest joint speed per scene", xlabel="t [s]", ylabel="max |qd| [rad/s]")
    for ax in axes[1]:
        ax.grid(alpha=0.3)
    fig.suptitle(f"ippo-ctrl demo: {POLICY}, {results[0].mode} mode, closed loop in PyBullet at 500 Hz")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_gif(frames: tuple[np.ndarray, ...], path: Path, frame_s: float) -> None:
    """An animated GIF of ``frames`` (RGB uint8), ``frame_s`` [s] each, looping."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 * frame_s), loop=0)


def _recorder(path: Path | None) -> contextlib.AbstractContextManager[Any]:
    """A recorder of ``path`` that waits for room rather than drop a cycle (a simulation has no deadlines)."""
    if path is None:
        return contextlib.nullcontext()
    from ippo_ctrl.view.record import Recorder

    return Recorder(path, drop_when_full=False)


def run(
    scenes: int = 5,
    seed: int = 0,
    mode: str = "hybrid",
    moving: bool = True,
    speed_m_s: float = 0.3,
    duration_s: float = 5.0,
    out: Path = Path("runs/demo"),
    gif: bool = False,
    progress: bool = True,
    record: Path | None = None,
    view: Any = None,
) -> dict[str, Any]:
    """Run the demo (see the module docstring); returns what ``demo.json`` holds."""
    from tqdm import tqdm

    controller = Controller.from_pretrained(POLICY, config=ControllerConfig(mode=mode))
    robot = controller.robot
    jobs: list[tuple[int, Scene, ObstacleMotion | None]] = [
        (seed + k, scene_for_seed(seed + k, robot), None) for k in range(scenes)
    ]
    if moving:
        scene, motion = approaching_obstacle(scene_for_seed(seed + scenes, robot), robot, speed_m_s=speed_m_s)
        jobs.append((seed + scenes, scene, motion))
    results: list[EpisodeResult] = []
    started = time.perf_counter()
    with ClosedLoop(controller, ClosedLoopConfig(duration_s=duration_s)) as loop, _recorder(record) as recorder:
        for k, (s, scene, motion) in enumerate(tqdm(jobs, desc=f"demo ({mode})", unit="scene", disable=not progress)):
            frames_every = GIF_EVERY if gif and k == len(jobs) - 1 else 0
            episode = loop.run(scene, motion, seed=s, frames_every=frames_every, record=recorder, view=view)
            results.append(episode)
    wall_s = time.perf_counter() - started

    for line in _table(results):
        print(line)
    summary = _summary(results, mode)
    print(f"\n{summary}")
    report = {
        "policy": POLICY,
        "mode": mode,
        "duration_s": duration_s,
        "moving_obstacle_speed_m_s": speed_m_s if moving else None,
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_average_1_5_15": [round(v, 2) for v in os.getloadavg()],
        },
        "wall_s": wall_s,
        "first_step_ms_before_warm_up": 1e3 * loop.first_step_s,
        "summary": summary,
        "scenes": [
            {
                **r.to_dict(),
                "target": scene.target.tolist(),
                "obstacles": [shape_to_dict(o) for o in scene.obstacles],
            }
            for r, (_, scene, _) in zip(results, jobs, strict=True)
        ],
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "demo.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(results, [scene for _, scene, _ in jobs], out / "demo.png", robot.limits.velocity)
    written = [out / "demo.json", out / "demo.png", *(() if record is None else (record,))]
    if gif and results[-1].frames:
        write_gif(results[-1].frames, out / "demo.gif", GIF_EVERY * controller.dt_s)
        written.append(out / "demo.gif")
    print("wrote " + ", ".join(str(p) for p in written))
    return report
