"""The shipped obstacle policy among boxes and capsules, alone and through the Controller (issue 21).

``ur5e_reach_obstacles`` was trained among three spheres (radius 0.025 m). This benchmark measures it on the
evaluation seeds' scenes with each sphere replaced by a box or a capsule of about its size.

**Scenes.** Seeds ``EVAL_SEED_BASE + k``, k = 0 .. ``--scenes`` - 1 (the evaluation protocol's, never used in
training); each is :func:`~ippo_ctrl.sim.closed_loop.scene_for_seed` (the scene the gym env draws: a target and
three spheres), from the start pose ``START_Q``. Three variants (``--variants``):

* ``spheres``: the scene as drawn.
* ``boxes``: each sphere replaced by a :class:`~ippo_ctrl.scene.shapes.Box` at the same centre, edges drawn
  uniformly and independently in 0.04-0.07 m (the sphere's 0.05 m diameter, give or take), in a uniformly
  random orientation.
* ``capsules``: each sphere replaced by a :class:`~ippo_ctrl.scene.shapes.Capsule` at the same centre, radius
  0.025 m (the sphere's), segment length uniform in 0.03-0.08 m, in a uniformly random orientation.

The draws come from ``numpy.random.default_rng([seed, 1])`` (boxes) and ``default_rng([seed, 2])`` (capsules),
so each variant is a fixed function of the seed; a random orientation is
``pinocchio.Quaternion(w, x, y, z).normalized().matrix()`` of four standard normal draws (uniform on SO(3)).
The scene sampler keeps every sphere 2 cm from the arm at the start pose; a box or capsule reaches further
from the centre, so a shape that comes within those 2 cm is drawn again (size and orientation, up to
``MAX_REDRAWS`` times; the JSON counts the redraws, and flags a shape that never passed). A shape may dip into
the table (its centre is where the sphere's was, at least 2.5 cm above it); that is no robot contact, and the
JSON counts those shapes.

**Alone** (``--parts alone``): the policy without our safety layer, in its own kinematic loop, as the env's
kinematic mode runs it (:mod:`ippo_ctrl.training.envs.reach`, scored as
:func:`ippo_ctrl.training.rl.evaluate.run_episodes` does): from ``START_Q``, at each 50 ms step the observation
is the Controller's for these shapes (``Controller.from_pretrained(POLICY)``, ``set_obstacles(shapes)``, then
``observation_spec.arrange(features(q, target), n)``, what ``Controller._observation`` computes: the obstacles
nearest first), rounded to float32 as the env hands it over; the action is ``Policy.act`` (the network and its
clearance layer, as the protocol scores it); the joints go to ``ActionSpec.joint_target`` within the joint
limits, set directly (kinematic). The episode ends as the env's does: error below the env's
``success_threshold_m`` (0.1 mm), a contact at a step's end, or 100 steps. Contacts: any pair (robot-obstacle,
robot-table, self) with signed distance <= 0 by :meth:`CollisionModel.all_distances`, at the step's end and at
``--substeps`` - 1 configurations evenly between successive joint positions (the env checks only the end).
Success at a threshold: the error falls below it at some step with no contact at or before that step (along
the step: ``success``; at step ends only, the env's rule: ``success_env_rule``).

The loop is checked on ``spheres`` (``validation`` in the JSON): the same loop with the env's obstacle order
(``alone_env_order``: ``features(q, target)`` without ``arrange``) against ``run_episodes`` of the policy in
its own env (kinematic mode) on the same seeds, step for step; and the Controller-order loop against the same
and against the model card's figures (``policies/ur5e_reach_obstacles/eval_kinematic``, 500 episodes).

**Through the Controller** (``--parts controller``): :class:`~ippo_ctrl.sim.closed_loop.ClosedLoop` in PyBullet
with ``Controller.from_pretrained(POLICY, config=ControllerConfig(mode="hybrid"))``, ``--duration`` (10 s)
episodes, as ``bench_closed_loop.py``'s hybrid mode: success within 2 and 50 mm in 5 and 10 s, PyBullet's
contacts (robot-obstacle, robot-table, self), statuses and stop reasons. Scenes run in order, each on every
variant, so a partial run has the same scenes in each.

Writes ``--out`` (default ``benchmarks/results/shapes.json``) after every scene (``complete`` says whether
everything finished), with the command line, the machine and its load (the machine is shared).

    python benchmarks/bench_shapes.py --scenes 5            # a check, about a minute
    python benchmarks/bench_shapes.py                       # the committed results: 100 scenes, 23 minutes here
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from _report import code_state, load_average, machine, write_json  # benchmarks/_report.py, on sys.path
from bench_closed_loop import controller_summary  # benchmarks/bench_closed_loop.py, the hybrid mode's summary
from tqdm import tqdm

from ippo_ctrl.control import Controller, ControllerConfig
from ippo_ctrl.policy.features import ERROR_INDEX
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.robot.collision import CollisionModel
from ippo_ctrl.robot.model import RobotModel
from ippo_ctrl.scene.sampling import START_Q, ObstacleRegion, Scene
from ippo_ctrl.scene.shapes import Box, Capsule, Obstacle, Sphere, shape_to_dict
from ippo_ctrl.sim.closed_loop import ClosedLoop, ClosedLoopConfig, EpisodeResult, first_success, scene_for_seed
from ippo_ctrl.training.envs.config import ReachConfig
from ippo_ctrl.training.envs.policy_env import env_settings
from ippo_ctrl.training.rl.evaluate import EVAL_SEED_BASE, EvalConfig, run_episodes

RESULTS = Path(__file__).resolve().parent / "results"
POLICY = "ur5e_reach_obstacles"
CARD_EVAL = Path(__file__).resolve().parents[1] / "policies" / POLICY / "eval_kinematic" / "eval.json"
VARIANTS = ("spheres", "boxes", "capsules")
PARTS = ("alone", "controller")
#: The second word of each variant's seed (``default_rng([seed, stream])``).
VARIANT_STREAM = {"boxes": 1, "capsules": 2}
BOX_EDGE_M = (0.04, 0.07)
CAPSULE_RADIUS_M = 0.025
CAPSULE_LENGTH_M = (0.03, 0.08)
#: The scene sampler's clearance from the arm at the start pose [m], kept for every shape.
START_CLEARANCE_M = ObstacleRegion().start_clearance
MAX_REDRAWS = 100
ALONE_THRESHOLDS_MM = (2.0, 10.0, 20.0, 50.0)
CONTROLLER_THRESHOLDS_MM = (2.0, 50.0)
CONTACT_KINDS = ("obstacle", "table", "self")

DRAWING = {
    "seeds": "EVAL_SEED_BASE + k: scene_for_seed(seed, robot), the gym env's scene (target + three spheres)",
    "spheres": "as drawn (radius 0.025 m)",
    "boxes": "each sphere replaced by a Box at the same centre; edges uniform and independent in 0.04-0.07 m; "
    "uniformly random orientation; numpy.random.default_rng([seed, 1])",
    "capsules": "each sphere replaced by a Capsule at the same centre; radius 0.025 m; segment length uniform in "
    "0.03-0.08 m; uniformly random orientation; numpy.random.default_rng([seed, 2])",
    "orientation": "pinocchio.Quaternion(w, x, y, z).normalized().matrix() of four standard normal draws "
    "(uniform on SO(3))",
    "start_clearance": f"a shape closer than {START_CLEARANCE_M} m to the arm at START_Q (the sampler's rule for "
    f"spheres) is drawn again, size and orientation, up to {MAX_REDRAWS} times",
}


# -- scenes ------------------------------------------------------------------------------------------------------


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix uniform on SO(3): the normalised quaternion of four standard normal draws."""
    w, x, y, z = rng.normal(size=4).tolist()
    return np.asarray(pin.Quaternion(w, x, y, z).normalized().matrix())


def draw_shape(variant: str, sphere: Sphere, rng: np.random.Generator) -> Obstacle:
    """One box or capsule at ``sphere``'s centre (see the module docstring for the distributions)."""
    if variant == "boxes":
        size = rng.uniform(*BOX_EDGE_M, size=3)
        return Box(sphere.center, size, random_rotation(rng))
    if variant == "capsules":
        length = float(rng.uniform(*CAPSULE_LENGTH_M))
        return Capsule(sphere.center, CAPSULE_RADIUS_M, length, random_rotation(rng))
    raise ValueError(f"no shape to draw for variant {variant!r}")


def lowest_point_m(shape: Obstacle) -> float:
    """The shape's lowest height [m] (z of its lowest point in the base frame)."""
    if isinstance(shape, Box):
        return float(shape.center[2] - 0.5 * np.abs(shape.rotation[2]) @ shape.size)
    if isinstance(shape, Capsule):
        return float(shape.center[2] - 0.5 * shape.length * abs(shape.rotation[2, 2]) - shape.radius)
    if isinstance(shape, Sphere):
        return float(shape.center[2] - shape.radius)
    raise ValueError(f"no lowest point for {type(shape).__name__}")


class SceneMaker:
    """Builds the three variants of an evaluation seed's scene.

    Args:
        robot: The robot the scenes are drawn for (the policy's, ``ur5e_2f140``).
    """

    def __init__(self, robot: RobotModel) -> None:
        self.robot = robot
        self.q_start = np.array(START_Q, dtype=float)
        # One obstacle against every robot capsule, no table, no self pairs: the scene sampler's check.
        self._checker = CollisionModel(robot, [Sphere(np.zeros(3), 0.025)], table=None, self_collision=False)

    def start_clearance_m(self, shape: Obstacle) -> float:
        """Surface distance [m] between ``shape`` and the arm at the start pose."""
        self._checker.set_obstacles([shape])
        return self._checker.min_distance(self.q_start)

    def _draw_clear(self, variant: str, sphere: Sphere, rng: np.random.Generator) -> tuple[Obstacle, int, bool]:
        """A shape for ``sphere`` that keeps the start clearance: the shape, the redraws it took, whether it
        passed (the last of ``MAX_REDRAWS`` + 1 draws is kept when none did)."""
        for tries in range(MAX_REDRAWS + 1):
            shape = draw_shape(variant, sphere, rng)
            if self.start_clearance_m(shape) >= START_CLEARANCE_M:
                return shape, tries, True
        return shape, MAX_REDRAWS, False

    def variant(self, seed: int, variant: str) -> tuple[Scene, dict[str, Any]]:
        """The scene of ``seed`` in ``variant``, and what was drawn: the shapes, redraws, start clearances."""
        base = scene_for_seed(seed, self.robot)
        if variant == "spheres":
            shapes: list[Obstacle] = list(base.obstacles)
            redraws = [0] * len(shapes)
            passed = [True] * len(shapes)
        else:
            rng = np.random.default_rng([seed, VARIANT_STREAM[variant]])
            shapes, redraws, passed = [], [], []
            for sphere in base.obstacles:
                shape, tries, ok = self._draw_clear(variant, sphere, rng)
                shapes.append(shape)
                redraws.append(tries)
                passed.append(ok)
        scene = dataclasses.replace(base, obstacles=tuple(shapes))
        info = {
            "seed": seed,
            "variant": variant,
            "target": base.target.tolist(),
            "obstacles": [shape_to_dict(s) for s in shapes],
            "redraws": redraws,
            "start_clearance_ok": passed,
            "start_clearance_mm": [1e3 * self.start_clearance_m(s) for s in shapes],
            "below_table_top": [lowest_point_m(s) < 0.0 for s in shapes],
        }
        return scene, info


# -- alone: the policy's own kinematic loop ----------------------------------------------------------------------


class AloneLoop:
    """The policy without the safety layer, stepped kinematically as its env's kinematic mode steps it.

    Args:
        controller: ``Controller.from_pretrained(POLICY)``: its policy, observation spec, features and
            collision model are used (never its :meth:`~ippo_ctrl.control.Controller.step`).
        substeps: Contact checks per step: at the end and ``substeps - 1`` configurations evenly between.
    """

    def __init__(self, controller: Controller, substeps: int) -> None:
        assert controller.policy is not None and controller.observation_spec is not None
        assert controller.features is not None
        self.controller = controller
        self.policy = controller.policy
        self.substeps = substeps
        self.env_config = ReachConfig.from_settings(env_settings(self.policy))
        limits = controller.robot.limits
        self._lower, self._upper, self._velocity = limits.lower.copy(), limits.upper.copy(), limits.velocity.copy()
        self._pairs: tuple[Any, ...] = ()
        self._kind = np.array([], dtype=str)

    def _observe(self, q: np.ndarray, target: np.ndarray, order: str) -> np.ndarray:
        ctrl = self.controller
        assert ctrl.features is not None and ctrl.observation_spec is not None
        obs = ctrl.features(q, target)
        if order == "controller":
            obs = ctrl.observation_spec.arrange(obs, len(ctrl.collision.obstacles))
        return obs

    def _contacts(self, q: np.ndarray) -> tuple[set[str], dict[str, float]]:
        """The pair kinds in contact at ``q`` and the smallest signed distance per kind [m]."""
        result = self.controller.collision.all_distances(q)
        d = result.distance
        if result.pairs is not self._pairs:  # the obstacles changed: their pairs too
            self._pairs = result.pairs
            self._kind = np.array([pair.kind for pair in result.pairs])
        kinds = {str(k) for k in np.unique(self._kind[d <= 0.0])}
        return kinds, {k: float(d[self._kind == k].min()) for k in CONTACT_KINDS if np.any(self._kind == k)}

    def run(self, scene: Scene, seed: int, order: str = "controller") -> tuple[dict[str, Any], np.ndarray]:
        """One episode on ``scene``; ``order`` is ``"controller"`` (nearest obstacle first) or ``"env"``
        (the scene's order, as the env observes). Returns the episode's row (see :func:`alone_row`) and its
        error after each step [m]."""
        ctrl, cfg, spec = self.controller, self.env_config, self.policy.spec.action
        ctrl.set_obstacles(scene.obstacles)
        target = scene.target
        q = np.array(START_Q, dtype=float)
        start_kinds, _ = self._contacts(q)
        obs = self._observe(q, target, order)
        errors: list[float] = []
        contact_end: list[bool] = []
        contact_swept: list[bool] = []
        kinds_seen: Counter[str] = Counter()
        nearest = dict.fromkeys(CONTACT_KINDS, np.inf)
        fractions = np.arange(1, self.substeps + 1) / self.substeps
        started = time.perf_counter()
        for _ in range(cfg.episode_steps):
            action = self.policy.act(obs.astype(np.float32).astype(np.float64))  # as the env hands it over
            q_new = spec.joint_target(q, action, self._lower, self._upper, self._velocity)
            swept = False
            for f in fractions:
                kinds, least = self._contacts(q + f * (q_new - q))
                for k, v in least.items():
                    nearest[k] = min(nearest[k], v)
                if kinds:
                    swept = True
                    kinds_seen.update(kinds)
            end_contact = bool(kinds)  # the last fraction is 1: the step's end
            q = q_new
            obs = self._observe(q, target, order)
            errors.append(float(obs[ERROR_INDEX]))  # the error norm e (arrange leaves it in place)
            contact_end.append(end_contact)
            contact_swept.append(swept)
            if errors[-1] < cfg.success_threshold_m or (end_contact and cfg.terminate_on_collision):
                break
        row = alone_row(
            seed,
            np.array(errors),
            np.array(contact_end),
            np.array(contact_swept),
            dict(kinds_seen),
            nearest,
            sorted(start_kinds),
            time.perf_counter() - started,
        )
        return row, np.array(errors)


def _first(flags: np.ndarray) -> int | None:
    hits = np.flatnonzero(flags)
    return int(hits[0]) if hits.size else None


def alone_row(
    seed: int,
    errors: np.ndarray,
    contact_end: np.ndarray,
    contact_swept: np.ndarray,
    kinds: dict[str, int],
    nearest: dict[str, float],
    start_contact: list[str],
    wall_s: float,
) -> dict[str, Any]:
    """One alone episode as a JSON row: success per threshold (along the steps and by the env's rule), the
    first contact steps, the contact kinds (checks in contact, per kind), the smallest clearance per kind."""
    return {
        "seed": seed,
        "success": {f"{t:g}mm": first_success(errors, contact_swept, t / 1e3) is not None for t in ALONE_THRESHOLDS_MM},
        "success_env_rule": {
            f"{t:g}mm": first_success(errors, contact_end, t / 1e3) is not None for t in ALONE_THRESHOLDS_MM
        },
        "contact": bool(contact_swept.any()),
        "contact_at_step_end": bool(contact_end.any()),
        "first_contact_step": _first(contact_swept),
        "first_contact_step_end": _first(contact_end),
        "contact_kinds": kinds,
        "start_contact": start_contact,
        "min_clearance_mm": {k: 1e3 * v if np.isfinite(v) else None for k, v in nearest.items()},
        "steps": int(errors.size),
        "final_error_mm": 1e3 * float(errors[-1]),
        "min_error_mm": 1e3 * float(errors.min()),
        "wall_s": wall_s,
    }


def alone_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Success shares, contact shares (along the steps, at step ends, per kind) and final errors."""
    n = len(rows)
    if n == 0:
        return {"scenes": 0}
    keys = rows[0]["success"].keys()
    return {
        "scenes": n,
        "success_rate": {k: sum(r["success"][k] for r in rows) / n for k in keys},
        "success_rate_env_rule": {k: sum(r["success_env_rule"][k] for r in rows) / n for k in keys},
        "contact_rate": sum(r["contact"] for r in rows) / n,
        "contact_rate_at_step_ends": sum(r["contact_at_step_end"] for r in rows) / n,
        "contact_rate_by_kind": {k: sum(k in r["contact_kinds"] for r in rows) / n for k in CONTACT_KINDS},
        "scenes_with_contact": [r["seed"] for r in rows if r["contact"]],
        "scenes_with_contact_between_step_ends_only": [
            r["seed"] for r in rows if r["contact"] and not r["contact_at_step_end"]
        ],
        "scenes_with_start_contact": [r["seed"] for r in rows if r["start_contact"]],
        "final_error_mm": {
            "median": float(np.median([r["final_error_mm"] for r in rows])),
            "p90": float(np.quantile([r["final_error_mm"] for r in rows], 0.9)),
        },
    }


# -- validation --------------------------------------------------------------------------------------------------


def env_episodes(controller: Controller, scenes: int) -> list[dict[str, Any]]:
    """``run_episodes`` of the policy in its own env, kinematic mode, on the first ``scenes`` seeds."""
    assert controller.policy is not None
    config = EvalConfig(episodes=scenes, seed=EVAL_SEED_BASE, env_kwargs={"mode": "kinematic"})
    return run_episodes(controller.policy, config)


def _env_success(episode: dict[str, Any], threshold_mm: float) -> bool:
    errors = np.asarray(episode["errors"])
    contact = np.zeros(errors.size, dtype=bool)
    if episode["collision_step"] is not None:
        contact[episode["collision_step"] :] = True
    return first_success(errors, contact, threshold_mm / 1e3) is not None


def _same_outcome(episode: dict[str, Any], row: dict[str, Any]) -> bool:
    """Whether an env episode and an alone row agree on success at 10, 20 and 50 mm (the env's rule) and on
    contact."""
    success = all(_env_success(episode, t) == row["success_env_rule"][f"{t:g}mm"] for t in (10.0, 20.0, 50.0))
    return success and (episode["collision_step"] is not None) == row["contact_at_step_end"]


def compare_to_env(env: list[dict[str, Any]], rows: list[dict[str, Any]], traces: list[np.ndarray]) -> dict[str, Any]:
    """An alone run on ``spheres`` against the env's episodes on the same seeds: figures by the env's rule,
    episodes of the same length and their largest error difference, seeds whose outcome differs."""
    n = len(rows)
    diffs = [
        float(np.max(np.abs(np.asarray(ep["errors"]) - e)))
        for ep, e in zip(env, traces, strict=True)
        if len(ep["errors"]) == e.size
    ]
    return {
        "success_rate_env_rule": {k: sum(r["success_env_rule"][k] for r in rows) / n for k in ("10mm", "20mm", "50mm")},
        "contact_rate_at_step_ends": sum(r["contact_at_step_end"] for r in rows) / n,
        "episodes_with_the_env_length": len(diffs),
        "max_error_difference_mm_where_same_length": 1e3 * max(diffs) if diffs else None,
        "episodes_with_the_env_outcome": sum(_same_outcome(ep, r) for ep, r in zip(env, rows, strict=True)),
        "seeds_with_another_outcome": [r["seed"] for ep, r in zip(env, rows, strict=True) if not _same_outcome(ep, r)],
    }


def validation(
    env: list[dict[str, Any]],
    runs: dict[str, tuple[list[dict[str, Any]], list[np.ndarray]]],
) -> dict[str, Any]:
    """The alone loop on ``spheres`` (``runs``: name -> rows and error traces) against the env on the same seeds,
    step for step, and against the model card's 500 episodes."""
    n = len(env)
    card = json.loads(CARD_EVAL.read_text())
    card_rate = {f"{r['threshold_mm']:g}mm": r["success_rate"] for r in card["thresholds"]}
    out: dict[str, Any] = {
        "scenes": n,
        "env_kinematic_same_seeds": {
            "command": "run_episodes(Policy.from_pretrained(POLICY), EvalConfig(episodes=scenes, "
            "seed=EVAL_SEED_BASE, env_kwargs={'mode': 'kinematic'}))",
            "success_rate": {f"{t:g}mm": sum(_env_success(ep, t) for ep in env) / n for t in (10.0, 20.0, 50.0)},
            "collision_rate": sum(ep["collision_step"] is not None for ep in env) / n,
        },
        "model_card_kinematic_500": {
            "file": str(CARD_EVAL.relative_to(CARD_EVAL.parents[3])),
            "seeds": card["seeds"],
            "success_rate": {k: card_rate[k] for k in ("10mm", "20mm", "50mm")},
            "collision_rate": card["collision_rate"],
        },
    }
    for name, (rows, traces) in runs.items():
        out[name] = compare_to_env(env, rows, traces)
    return out


# -- report ------------------------------------------------------------------------------------------------------


class Report:
    """The JSON report, rewritten after every scene."""

    def __init__(self, path: Path, args: argparse.Namespace, command: str) -> None:
        self.path = path
        self.data: dict[str, Any] = {
            "benchmark": "the shipped obstacle policy among spheres, boxes and capsules: alone (its own kinematic "
            "loop) and through the Controller (hybrid, PyBullet)",
            "command": command,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "machine": machine(cpu_model=True),
            "code": code_state(),
            "policy": POLICY,
            "seeds": [EVAL_SEED_BASE, EVAL_SEED_BASE + args.scenes - 1],
            "scenes_drawn": DRAWING,
            "config": {
                "scenes": args.scenes,
                "variants": list(args.variants),
                "parts": list(args.parts),
                "alone": {
                    "thresholds_mm": list(ALONE_THRESHOLDS_MM),
                    "contact_checks_per_step": args.substeps,
                    "observation": "Controller.observation_spec.arrange(Controller.features(q, target), n), "
                    "rounded to float32 as the env hands it over",
                    "action": "Policy.act (network + clearance layer), ActionSpec.joint_target within the joint "
                    "limits, joints set directly (kinematic), 50 ms steps",
                    "episode_end": "error < the env's success_threshold_m, a contact at a step's end, or 100 steps",
                    "contact": "any robot-obstacle, robot-table or self pair with CollisionModel.all_distances <= 0 "
                    "at a step's end or between (contact_checks_per_step evenly spaced configurations)",
                },
                "controller": {
                    "mode": "hybrid",
                    "duration_s": args.duration,
                    "thresholds_mm": list(CONTROLLER_THRESHOLDS_MM),
                    "control_cycle_s": 0.002,
                    "physics": "PyBullet POSITION_CONTROL on the commanded q, gains 1, effort limits as forces, "
                    "one 2 ms physics step per control cycle (ClosedLoop)",
                },
            },
            "scenes": {},
            "alone": {},
            "controller": {},
            "complete": False,
        }

    def write(self) -> None:
        """Write the report now (with the load average at this moment)."""
        self.data["machine"]["load_average_1_5_15_now"] = load_average()
        write_json(self.path, self.data)


def _within(result: EpisodeResult, threshold_mm: float, budget_s: float) -> bool:
    reach = result.reach_time_s[threshold_mm]
    return reach is not None and reach <= budget_s + 1e-9


def run_alone(args: argparse.Namespace, report: Report, maker: SceneMaker) -> None:
    """Every variant alone, then the validation on ``spheres``."""
    controller = Controller.from_pretrained(POLICY)
    loop = AloneLoop(controller, args.substeps)
    runs = [(v, "controller") for v in args.variants]
    if "spheres" in args.variants:
        runs.append(("spheres", "env"))
    traces: dict[str, list[np.ndarray]] = {}  # the error traces, for the validation (not in the JSON)
    started = time.perf_counter()
    for variant, order in runs:
        name = variant if order == "controller" else "spheres_env_order"
        rows: list[dict[str, Any]] = []
        traces[name] = []
        bar = tqdm(range(args.scenes), desc=f"alone {name}", unit="scene", disable=args.no_progress)
        for k in bar:
            seed = EVAL_SEED_BASE + k
            scene, info = maker.variant(seed, variant)
            report.data["scenes"].setdefault(variant, {})[str(seed)] = info
            row, errors = loop.run(scene, seed, order)
            rows.append(row)
            traces[name].append(errors)
            summary = alone_summary(rows)
            bar.set_postfix_str(
                f"10mm {100 * summary['success_rate']['10mm']:.0f} %, "
                f"50mm {100 * summary['success_rate']['50mm']:.0f} %, contacts {100 * summary['contact_rate']:.0f} %"
            )
            report.data["alone"][name] = {
                "summary": summary,
                "wall_s": time.perf_counter() - started,
                "episodes": rows,
            }
            report.write()
    if "spheres" in args.variants:
        env = env_episodes(controller, args.scenes)
        alone = report.data["alone"]
        compared = {
            "alone_env_order": (alone["spheres_env_order"]["episodes"], traces["spheres_env_order"]),
            "alone_controller_order": (alone["spheres"]["episodes"], traces["spheres"]),
        }
        report.data["validation"] = validation(env, compared)
        report.write()


def run_controller(args: argparse.Namespace, report: Report, maker: SceneMaker) -> None:
    """Every scene through the Controller (hybrid) in PyBullet, on each variant in turn."""
    controller = Controller.from_pretrained(POLICY, config=ControllerConfig(mode="hybrid"))
    budgets = tuple(sorted({5.0, args.duration} | {b for b in (10.0,) if b <= args.duration}))
    config = ClosedLoopConfig(duration_s=args.duration, thresholds_mm=CONTROLLER_THRESHOLDS_MM)
    results: dict[str, list[EpisodeResult]] = {v: [] for v in args.variants}
    rows: dict[str, list[dict[str, Any]]] = {v: [] for v in args.variants}
    started = time.perf_counter()
    with ClosedLoop(controller, config) as loop:
        bar = tqdm(range(args.scenes), desc=f"controller ({args.duration:g} s)", unit="scene", disable=args.no_progress)
        for k in bar:
            seed = EVAL_SEED_BASE + k
            for variant in args.variants:
                scene, info = maker.variant(seed, variant)
                report.data["scenes"].setdefault(variant, {})[str(seed)] = info
                result = loop.run(scene, seed=seed)
                results[variant].append(result)
                row = result.to_dict()
                row["success_within"] = {
                    f"{t:g}mm_{b:g}s": _within(result, t, b) for t in result.success for b in budgets
                }
                rows[variant].append(row)
                summary = controller_summary(results[variant], budgets)
                report.data["controller"][variant] = {
                    "summary": summary,
                    "wall_s": time.perf_counter() - started,
                    "episodes": rows[variant],
                }
            report.data["controller_scenes_done"] = k + 1
            report.write()
            bar.set_postfix_str(
                ", ".join(
                    f"{v[:3]} {100 * report.data['controller'][v]['summary']['success_rate']['2mm_within_10s']:.0f}"
                    f"/{sum(r.contact for r in results[v])}"
                    for v in args.variants
                )
                + " (% 2 mm in 10 s / contacts)"
            )


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, run the parts asked for, print the summaries."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=100, help="scenes per variant (default 100)")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"from {', '.join(VARIANTS)} (default all)")
    parser.add_argument("--parts", default=",".join(PARTS), help=f"from {', '.join(PARTS)} (default both)")
    parser.add_argument("--duration", type=float, default=10.0, help="Controller episode length [s] (default 10)")
    parser.add_argument("--substeps", type=int, default=8, help="alone: contact checks per 50 ms step (default 8)")
    parser.add_argument("--out", type=Path, default=RESULTS / "shapes.json", help="JSON report")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    args.variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
    args.parts = tuple(p.strip() for p in args.parts.split(",") if p.strip())
    if not args.variants or any(v not in VARIANTS for v in args.variants):
        parser.error(f"--variants must name some of {', '.join(VARIANTS)}. Got: {args.variants}")
    if not args.parts or any(p not in PARTS for p in args.parts):
        parser.error(f"--parts must name some of {', '.join(PARTS)}. Got: {args.parts}")
    if args.scenes < 1 or args.substeps < 1:
        parser.error(f"--scenes and --substeps must be >= 1. Got: {args.scenes}, {args.substeps}")
    if args.duration < 5.0:
        parser.error(f"--duration must be >= 5 (the 5 s budget). Got: {args.duration}")
    words = sys.argv[1:] if argv is None else argv
    command = "python benchmarks/bench_shapes.py " + " ".join(shlex.quote(w) for w in words)
    report = Report(args.out, args, command.strip())
    report.write()
    maker = SceneMaker(RobotModel.from_name(Policy.from_pretrained(POLICY).spec.observation.robot))
    if "alone" in args.parts:
        run_alone(args, report, maker)
    if "controller" in args.parts:
        run_controller(args, report, maker)
    report.data["complete"] = True
    report.data["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    report.write()
    for part in ("alone", "controller"):
        for name, entry in report.data[part].items():
            s = entry["summary"]
            print(part, name, json.dumps({k: s.get(k) for k in ("scenes", "success_rate", "contact_rate")}))
    if "validation" in report.data:
        print("validation", json.dumps(report.data["validation"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
