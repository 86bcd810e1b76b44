"""The ``ippo-ctrl`` command line. Each subcommand has ``--help``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ippo_ctrl import __version__
from ippo_ctrl.exceptions import ConfigurationError, IppoCtrlError
from ippo_ctrl.training.rl.evaluate import EVAL_SEED_BASE, VALIDATION_SEED_BASE


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


ENV_ALIASES = {"reach": "ippo_ctrl/UR5eReach-v0", "obstacles": "ippo_ctrl/UR5eReachObstacles-v0"}


def _key_values(pairs: list[str], what: str) -> dict[str, Any]:
    """``["a=1", "b=physics"]`` -> ``{"a": 1, "b": "physics"}`` (values parsed as JSON where they parse)."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise argparse.ArgumentTypeError(f"{what} must look like KEY=VALUE. Got: {pair!r}")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out


def _env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The env settings of ``--env-set KEY=VALUE`` and ``--mode``."""
    env_kwargs = _key_values(args.env_set, "--env-set")
    if args.mode is not None:
        env_kwargs["mode"] = args.mode
    return env_kwargs


def _steps(text: str) -> int:
    value = float(text)
    if value < 1 or value != int(value):
        raise argparse.ArgumentTypeError(f"must be a whole number of steps >= 1, got {text}")
    return int(value)


def _cmd_train(args: argparse.Namespace) -> int:
    from ippo_ctrl.training.rl.config import TrainConfig
    from ippo_ctrl.training.rl.trainer import Trainer

    env_kwargs = _env_kwargs(args)
    overrides = _key_values(args.set, "--set")
    for name in ("num_envs", "num_workers", "seed"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    config = TrainConfig.preset(
        args.algo,
        env_id=ENV_ALIASES.get(args.env, args.env),
        env_kwargs=env_kwargs,
        total_steps=args.steps,
        **overrides,
    )
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    result = Trainer(config, args.out, resume=args.resume).train(progress=not args.no_progress)
    record = {
        "command": args.command_line,
        "started": started,
        "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}",
        "config": config.to_dict(),
        **{k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(result).items()},
    }
    (args.out / "train_result.json").write_text(json.dumps(record, indent=2) + "\n")
    print(
        f"trained {result.steps} steps in {result.wall_time_s:.0f} s ({result.steps_per_s:.0f} steps/s); "
        f"last 100 episodes: return {result.final_mean_return:.1f}, success {100 * result.final_success_rate:.0f} %, "
        f"final error {1000 * result.final_mean_error_m:.1f} mm. Policy: {args.out / 'policy'}"
    )
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from ippo_ctrl.policy import folder
    from ippo_ctrl.policy.policy import Policy
    from ippo_ctrl.training.rl.evaluate import EvalConfig, evaluate, success_at

    path = Path(args.policy)
    policy = Policy.load(path) if folder.is_policy_folder(path) else Policy.from_pretrained(args.policy)
    config = EvalConfig(episodes=args.episodes, env_kwargs=_env_kwargs(args), seed=args.seed)
    out = args.out or (path if path.is_dir() else Path("runs/eval") / args.policy)
    name = args.policy
    if args.network_alone:
        if policy.clearance_layer is None:
            raise ConfigurationError(f"--network-alone: {args.policy} has no clearance layer to leave out")
        policy.clearance_layer = None  # Policy.act is now Policy.act_network
        out = args.out or out / "network_alone"
        name += " (network alone)"
    result = evaluate(policy, config, out=out, plot_name=name if args.plot else None)
    fe = result["final_error_mm"]
    print(f"{name}: {result['episodes']} episodes on {result['env_id']} {result['env_kwargs']}")
    print("threshold [mm]  success [%]  steps to reach")
    for row in result["thresholds"]:
        print(f"{row['threshold_mm']:>14.0f}  {100 * row['success_rate']:>11.1f}  {row['mean_steps_to_reach']:>14.1f}")
    print(
        f"final error: mean {fe['mean']:.2f} mm, std {fe['std']:.2f}, median {fe['median']:.2f}; "
        f"collisions {100 * result['collision_rate']:.1f} %; success at 10 / 20 / 50 mm: "
        f"{100 * success_at(result, 10.0):.0f} / {100 * success_at(result, 20.0):.0f} / "
        f"{100 * success_at(result, 50.0):.0f} %"
    )
    print(f"wrote {out / 'eval.json'}" + (f" and {out / 'eval.png'}" if args.plot else ""))
    return 0


def _cmd_select(args: argparse.Namespace) -> int:
    from ippo_ctrl.training.rl.evaluate import EvalConfig, rank_snapshots

    config = EvalConfig(episodes=args.episodes, seed=args.seed, env_kwargs=_env_kwargs(args))
    at = f"{args.threshold:g} mm"
    print(f"{'policy':>20}  {'success at ' + at:>18}  {'at 10 mm':>8}  {'collisions':>10}  {'mean error':>10}")

    def report(row: dict[str, Any]) -> None:
        print(
            f"{row['name']:>20}  {100 * row['success_at_threshold']:>17.1f}%  {100 * row['success_at_10mm']:>7.1f}%  "
            f"{100 * row['collision_rate']:>9.1f}%  {row['final_error_mean_mm']:>7.1f} mm",
            flush=True,
        )

    rows = rank_snapshots(args.run, config, args.threshold, on_result=report, min_steps=args.min_steps)
    out = args.run / "selection.json"
    record = {
        "command": args.command_line,
        "seeds": [config.seed, config.seed + config.episodes - 1],
        "env_kwargs": config.env_kwargs,
        "threshold_mm": args.threshold,
        "min_steps": args.min_steps,
        "ranked": rows,
    }
    out.write_text(json.dumps(record, indent=2) + "\n")
    best = rows[0]
    print(f"best: {best['name']} ({100 * best['success_at_threshold']:.1f} % within {at}); wrote {out}")
    if best["name"].startswith("snapshots/"):
        print(f"ship it: python scripts/ship_policy.py {args.run} NAME --snapshot {Path(best['name']).name}")
    return 0


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _cmd_demo(args: argparse.Namespace) -> int:
    from ippo_ctrl import demo

    view = _view(args)
    try:
        _run_demo(demo, args, view)
    finally:
        if view is not None:
            view.close()
    return 0


def _run_demo(demo: Any, args: argparse.Namespace, view: Any) -> None:
    demo.run(
        scenes=args.scenes,
        seed=args.seed,
        mode=args.mode,
        moving=not args.no_moving,
        speed_m_s=args.speed,
        duration_s=args.duration,
        out=args.out,
        gif=args.gif,
        progress=not args.no_progress,
        record=args.record,
        view=view,
    )


def _view(args: argparse.Namespace) -> Any:
    """The live view ``--view`` asks for (its address printed), else ``None``."""
    if not args.view:
        return None
    from ippo_ctrl.view.live import LiveView

    view = LiveView(host=args.view_host, port=args.view_port)
    print(f"live view: {view.url}", flush=True)
    return view


def _cmd_replay(args: argparse.Namespace) -> int:
    from ippo_ctrl.view import replay

    if not args.record.is_file():
        raise ConfigurationError(f"no such record: {args.record}")
    runs = replay.read_record(args.record)
    for line in replay.summary(runs):
        print(line)
    if args.plot:
        print(f"wrote {replay.plot_record(args.record, args.out / 'demo.png')}")
    view = _view(args)
    if view is not None:
        from ippo_ctrl.view.replay import replay_into

        with view:
            frames = replay_into(view, runs, speed=args.speed)
            print(f"replayed {frames} frames into the live view")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from ippo_ctrl.training.experiments import report
    from ippo_ctrl.training.experiments.grid import load_grid
    from ippo_ctrl.training.experiments.sweep import aggregate, pending_runs, run_sweep

    grid = load_grid(args.grid)
    todo = pending_runs(grid)
    total = len(grid.runs())
    print(f"{args.grid}: {total} runs, {total - len(todo)} finished, {len(todo)} to run; results in {grid.out}")
    if args.dry_run:
        for spec in todo:
            print(f"  {spec.run_id}")
        return 0
    if args.report_only:
        data = aggregate(grid)
    else:
        try:
            data = run_sweep(
                grid,
                address=args.address,
                num_cpus=args.num_cpus,
                progress=not args.no_progress,
                retries=args.retries,
            )
        except KeyboardInterrupt:
            left = len(pending_runs(grid))
            print(f"interrupted: {total - left} of {total} runs finished; run the same command again to resume")
            return 130
    failed = len(data["failures"])
    print(f"finished {data['finished']} of {data['cells']}; {failed} failed; wrote {grid.out / 'results.json'}")
    for run_id, reason in data["failures"].items():
        print(f"  FAILED {run_id}: {reason}")
    if args.plot:
        for path in report.write_report(data, grid.figures):
            print(f"wrote {path}")
    return 1 if data["failures"] else 0


def _env_overrides(parser: argparse.ArgumentParser) -> None:
    """``--mode`` and ``--env-set``, for the commands that run a trained policy in its env."""
    parser.add_argument("--mode", choices=["physics", "kinematic"], default=None, help="env mode (default: as trained)")
    parser.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE", help="override an env setting")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ippo-ctrl", description="Safe learned reaching for the UR5e.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser(
        "demo",
        help="run the pretrained controller in closed loop in PyBullet among obstacles: table, JSON, PNG",
        description="Run the shipped policy ur5e_reach_obstacles behind the Controller (policy + safety "
        "filter + Ruckig) at 500 Hz against a simulated UR5e on seeded scenes of the paper's task (target + "
        "three spheres), plus one scene where a sphere comes at the target; print per scene success within "
        "2 / 50 mm, final error, clearance, step latency and contacts, and write demo.json, demo.png (and "
        "demo.gif with --gif) to --out. About 3 s per scene on 2 cores.",
    )
    demo.add_argument("--scenes", type=_positive_int, default=5, help="static scenes (default 5)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the first scene (default 0)")
    demo.add_argument(
        "--mode", choices=["hybrid", "policy"], default="hybrid",
        help="hybrid (policy, then differential IK near the target; default) or policy (the policy alone)",
    )  # fmt: skip
    demo.add_argument("--no-moving", action="store_true", help="leave out the moving-obstacle scene")
    demo.add_argument(
        "--speed", type=_positive_float, default=0.3, help="speed of the moving obstacle [m/s] (default 0.3)"
    )
    demo.add_argument("--duration", type=_positive_float, default=5.0, help="episode length [s] (default 5)")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    demo.add_argument("--gif", action="store_true", help="also write demo.gif of the last scene (TinyRenderer)")
    demo.add_argument("--no-progress", action="store_true", help="no progress bar")
    demo.add_argument(
        "--record", type=Path, default=None, metavar="FILE.mcap", help="also record every cycle to an MCAP file"
    )
    _view_arguments(demo, "show it live in the browser (real time; drag the target and the obstacles)")
    demo.set_defaults(func=_cmd_demo)

    replay = sub.add_parser(
        "replay",
        help="read a telemetry record (MCAP): a summary per run; --plot draws the demo's figure from it",
        description="Read an MCAP record of ControlLoop(..., record=...) or ippo-ctrl demo --record: one line per "
        "run (cycles, statuses, smallest clearance, step time, outcome, dropped cycles); with --plot write the "
        "demo's figure (demo.png) from it to --out.",
    )
    replay.add_argument("record", type=Path, help="the .mcap file")
    replay.add_argument("--plot", action="store_true", help="write demo.png from the record")
    replay.add_argument("--out", type=Path, default=Path("runs/replay"), help="output folder (default runs/replay)")
    _view_arguments(replay, "play the record into the live view at its recorded rate")
    replay.add_argument(
        "--speed", type=_positive_float, default=1.0, help="with --view: times the recorded rate (default 1)"
    )
    replay.set_defaults(func=_cmd_replay)

    train = sub.add_parser(
        "train",
        help="train a policy (IPPO or an ablation) with a progress bar; resumable",
        description="Train on a reaching env. Writes metrics.jsonl/csv, checkpoint.pt (every --set "
        "checkpoint_every steps), train_result.json and the deployable policy/ folder to --out.",
    )
    train.add_argument("--env", default="reach", help="env id, or 'reach' / 'obstacles' (default reach)")
    train.add_argument("--algo", default="ippo", choices=["ippo", "ppo-aep", "ppo-pf", "ppo"])
    train.add_argument("--steps", type=_steps, default=1_000_000, help="env steps, e.g. 1e6 (default)")
    train.add_argument("--seed", type=int, default=None, help="run seed (default 0)")
    train.add_argument("--out", type=Path, required=True, help="output folder, e.g. runs/ippo_reach_s0")
    train.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    train.add_argument("--mode", choices=["physics", "kinematic"], default=None, help="env mode (default: env's)")
    train.add_argument("--num-envs", dest="num_envs", type=_positive_int, default=None, help="parallel envs (32)")
    train.add_argument("--workers", dest="num_workers", type=_positive_int, default=None, help="env processes (2)")
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any TrainConfig field")
    train.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE", help="any env setting")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(func=_cmd_train)

    ev = sub.add_parser(
        "eval",
        help="evaluate a policy with the paper's protocol (20 thresholds, seeded targets), JSON and PNG",
        description="Score a policy (a shipped name or a folder with config.json) at 20 thresholds from 5 to "
        "100 mm on seeded episodes never used in training.",
    )
    ev.add_argument("--policy", required=True, help="shipped name (ur5e_reach, ...) or a policy folder")
    ev.add_argument("--episodes", type=_positive_int, default=500, help="episodes, each scored at all thresholds")
    _env_overrides(ev)
    ev.add_argument("--out", type=Path, default=None, help="output folder (default: the policy folder)")
    ev.add_argument(
        "--seed",
        type=int,
        default=EVAL_SEED_BASE,
        help=f"first episode's seed (default {EVAL_SEED_BASE}, the protocol's); >= 2**31. To choose among a "
        "run's snapshots, validate on another range (e.g. 2147600000) and keep the protocol's for the final score",
    )
    ev.add_argument("--plot", action="store_true", help="also write eval.png")
    ev.add_argument(
        "--network-alone",
        action="store_true",
        help="score a policy trained with a clearance layer without it, the network's own actions "
        "(default out: <default>/network_alone)",
    )
    ev.set_defaults(func=_cmd_eval)

    select = sub.add_parser(
        "select",
        help="score every snapshot of a training run on validation seeds, best first (writes RUN/selection.json)",
        description="Choose among a run's checkpoints: each snapshots/<steps>/ policy (and policy/) is scored on "
        "seeded episodes that are neither training nor protocol seeds, ranked by success at --threshold "
        "(a collision is a failure), then collisions, then mean final error. Score the chosen one on the "
        "protocol's seeds afterwards (ippo-ctrl eval, or scripts/ship_policy.py --snapshot).",
    )
    select.add_argument("run", type=Path, help="training run folder (the --out of ippo-ctrl train)")
    select.add_argument("--episodes", type=_positive_int, default=500, help="episodes per policy (default 500)")
    select.add_argument("--threshold", type=_positive_float, default=50.0, help="ranking threshold [mm] (50)")
    select.add_argument(
        "--min-steps",
        dest="min_steps",
        type=_steps,
        default=0,
        help="leave out snapshots trained for fewer env steps, e.g. 1e6 (the paper's budget; default 0)",
    )
    select.add_argument(
        "--seed",
        type=int,
        default=VALIDATION_SEED_BASE,
        help=f"first episode's seed (default {VALIDATION_SEED_BASE}); must not overlap the protocol's seeds",
    )
    _env_overrides(select)
    select.set_defaults(func=_cmd_select)

    sweep = sub.add_parser(
        "sweep",
        help="run a grid of (method, task, seed, budget) on Ray; resumable; one results JSON, figures",
        description="Run every unfinished run of the grid file (see ippo_ctrl/training/experiments/grid.py for its "
        "keys) "
        "as Ray tasks of one CPU each, on a local Ray instance or a cluster (--address). Finished runs (their "
        "result.json exists) are never redone, so a killed sweep is resumed by running it again. Writes "
        "results.json to the grid's out folder after every run; --plot adds the figures and the table.",
    )
    sweep.add_argument("grid", type=Path, help="grid file, e.g. experiments/paper_grid.toml")
    sweep.add_argument("--address", default=None, help="Ray cluster ('auto', 'ray://host:10001'); default: local")
    sweep.add_argument("--num-cpus", dest="num_cpus", type=_positive_int, default=None, help="local CPUs (all)")
    sweep.add_argument(
        "--retries", type=int, default=2, help="restarts of a run that raises or dies, from its checkpoint (2)"
    )
    sweep.add_argument("--plot", action="store_true", help="write the figures and the comparison table")
    sweep.add_argument("--report-only", action="store_true", help="aggregate (and plot) what finished; run nothing")
    sweep.add_argument("--dry-run", action="store_true", help="list the runs still to do and exit")
    sweep.add_argument("--no-progress", action="store_true", help="no progress bar")
    sweep.set_defaults(func=_cmd_sweep)
    return parser


def _view_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--view", action="store_true", help=f"{what} (the view extra); prints the address")
    parser.add_argument("--view-port", type=int, default=8080, help="the live view's port (default 8080)")
    parser.add_argument(
        "--view-host", default="127.0.0.1", help="where the live view listens (default 127.0.0.1; 0.0.0.0: all)"
    )


#: The extra each command needs beyond the core install.
EXTRA_OF = {"train": "train", "eval": "train", "select": "train", "demo": "sim", "sweep": "sweep", "replay": "sim"}
#: The modules of the ``record`` extra (telemetry in MCAP), whatever the command.
RECORD_MODULES = ("mcap", "rosbags")


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(words)
    args.command_line = "ippo-ctrl " + " ".join(shlex.quote(w) for w in words)
    try:
        return int(args.func(args))
    except IppoCtrlError as exc:
        print(f"ippo-ctrl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:  # a command of an upper layer on an install without its extra
        extra = "record" if exc.name in RECORD_MODULES else EXTRA_OF.get(args.command, "all")
        print(
            f"ippo-ctrl {args.command}: error: {exc.name} is not installed; this command needs the {extra!r} extra: "
            f"pip install 'ippo-ctrl[{extra}]'",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
