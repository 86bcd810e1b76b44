"""Ship a trained policy: copy a run's policy/ into policies/NAME/, evaluate the shipped copy, write its card.

    python scripts/ship_policy.py runs/ippo_reach_s0 ur5e_reach [--episodes 500] [--eval-mode kinematic physics]

The policy folder is read and written by :mod:`ippo_ctrl.policy.folder` (a run's older folder gains its
observation and action spec on the way), and the evaluation runs on the written files (``ippo-ctrl eval
--policy NAME``), so the figures in the model card are what a user loading ``Controller.from_pretrained(NAME)``
gets. The card records the training command, seed,
steps, wall time and machine from the run's ``train_result.json``.

A student of ``experiments/distill_projection.py`` ships the same way: RUN is then a folder whose
``snapshots/<round>/`` hold the students (each with its ``distill_result.json``), and the card records both
the teacher's training run (found through ``distill_result.json``) and the distillation.

A run that fine-tuned an earlier policy (``--set init_policy=FOLDER``) keeps that policy's records (model card,
training and distillation records, learning curve) in ``policies/NAME/init/``; ``--init-source`` says in the
card where the folder came from (e.g. "policies/ur5e_reach as committed in 2411332").
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from ippo_ctrl.policy import folder as policy_folder

REPO = Path(__file__).resolve().parents[1]
#: The records of a fine-tuned policy's starting point that its folder keeps in ``init/`` (names or patterns).
INIT_RECORDS = (
    "MODEL_CARD.md",
    "train_result.json",
    "distill_result.json",
    "selection.json",
    "metrics.csv",
    "eval_*/eval.json",
    "eval_*/eval.png",
)


def _table(result: dict) -> str:
    rows = ["| threshold [mm] | success [%] | mean steps to reach |", "|---|---|---|"]
    for r in result["thresholds"]:
        steps = r["mean_steps_to_reach"]
        rows.append(f"| {r['threshold_mm']:.0f} | {100 * r['success_rate']:.1f} | {steps:.1f} |")
    return "\n".join(rows)


def _distillation(distill: dict, teacher_config: dict, record: dict, args: argparse.Namespace) -> list[str]:
    """The card's lines on the teacher snapshot and the distillation that made the shipped student."""
    last = distill["last"]
    teacher = Path(distill["teacher"])
    if teacher.is_relative_to(REPO):
        teacher = teacher.relative_to(REPO)
    if "teacher_commit" in distill:  # the teacher was a shipped policy, maybe the one this folder replaces
        teacher_text = f"`{teacher}` as committed in {distill['teacher_commit']}"
    else:
        teacher_text = f"`{teacher}`"
    lines = [
        f"- teacher: {teacher_text}, the run's policy at {teacher_config['steps']:,} of its {record['steps']:,} steps",
        "",
        "## Distillation",
        "",
        f"- command: `{distill['command']}`",
        f"- rounds: {distill['rounds']}; labelled states: {distill['labels']:,}; wall time: "
        f"{distill['wall_time_s'] / 60:.1f} min (one core)",
        f"- machine: {distill['machine']}; started {distill['started']}",
        f"- last round's own validation ({last['round']}): {100 * last['validation_success_50mm']:.1f} % within "
        f"50 mm without a collision, collisions {100 * last['validation_collisions']:.1f} %",
        "- record: `distill_result.json`",
    ]
    selection = args.run / "selection.json"
    if args.snapshot and selection.is_file():  # written by `ippo-ctrl select RUN`
        shutil.copy2(selection, REPO / "policies" / args.name / "selection.json")
        chosen = json.loads(selection.read_text())
        rank = [row["name"] for row in chosen["ranked"]].index(f"snapshots/{args.snapshot}") + 1
        lines.append(
            f"- shipped: round {args.snapshot}, chosen by `{chosen['command']}`: rank {rank} of "
            f"{len(chosen['ranked'])} on validation seeds {chosen['seeds'][0]}-{chosen['seeds'][1]} (`selection.json`)"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="training run folder (with policy/ and train_result.json)")
    parser.add_argument("name", help="shipped name, e.g. ur5e_reach")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--eval-mode", nargs="+", default=["kinematic", "physics"], help="env modes to evaluate in")
    parser.add_argument("--notes", default="", help="extra text for the card (reward, deviations from the paper)")
    parser.add_argument(
        "--snapshot",
        default=None,
        help="ship the run's snapshots/<STEPS>/ instead of its final policy/ (say in --notes how it was chosen)",
    )
    parser.add_argument("--init-source", default="", help="where a fine-tuned run's init_policy folder came from")
    args = parser.parse_args()

    source = args.run / "snapshots" / args.snapshot if args.snapshot else args.run / "policy"
    distill_file = source / "distill_result.json"
    distill = json.loads(distill_file.read_text()) if distill_file.is_file() else None
    training_run = Path(distill["teacher_run"]) if distill else args.run
    # Read everything first: the teacher may be the very policy this replaces.
    kept = {name: (training_run / name).read_bytes() for name in ("metrics.csv", "train_result.json")}
    arrays, meta = policy_folder.read(source)
    if distill:
        kept["distill_result.json"] = distill_file.read_bytes()
        teacher_config = policy_folder.read_meta(Path(distill["teacher"]))
    record = json.loads(kept["train_result.json"])
    init = Path(record["config"].get("init_policy") or "")
    if init.parts:
        records = [path for pattern in INIT_RECORDS for path in sorted(init.glob(pattern)) if path.is_file()]
        kept |= {f"init/{path.relative_to(init)}": path.read_bytes() for path in records}
    dest = REPO / "policies" / args.name
    if dest.exists():
        shutil.rmtree(dest)
    policy_folder.write(dest, arrays, meta)
    for name, content in kept.items():
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        (dest / name).write_bytes(content)

    layer = meta.get("clearance_layer")
    runs = [(f"{mode} mode", f"eval_{mode}", ["--mode", mode]) for mode in args.eval_mode]
    if layer:  # also the network without its layer, for comparison
        runs.append(("network alone, kinematic mode", "eval_network_alone", ["--mode", "kinematic", "--network-alone"]))
    results = {}
    for title, folder, extra in runs:
        out = dest / folder
        cmd = [sys.executable, "-m", "ippo_ctrl.cli", "eval", "--policy", args.name, "--episodes", str(args.episodes)]
        cmd += [*extra, "--out", str(out.relative_to(REPO)), "--plot"]
        subprocess.run(cmd, check=True, cwd=REPO)
        results[title] = (json.loads((out / "eval.json").read_text()), " ".join(["ippo-ctrl", *cmd[3:]]), folder)

    cfg = record["config"]
    if distill:
        made = (
            "trained by this repository's trainer (the teacher) and distilled through the env's step projection "
            "by `experiments/distill_projection.py` (see Distillation)"
        )
    elif init.parts:
        made = "fine-tuned by this repository's trainer from an earlier policy (see Fine-tuning run)"
    else:
        made = "trained by this repository's trainer"
    lines = [
        f"# {args.name}",
        "",
        f"IPPO policy for `{cfg['env_id']}` (env settings `{json.dumps(cfg['env_kwargs'])}`), {made}. Every "
        "figure below comes from evaluating the files in this folder.",
        "",
        "## " + ("Fine-tuning run" if init.parts else "Training run") + (" of the teacher" if distill else ""),
        "",
        f"- command: `{record['command']}`",
        f"- algorithm: `{cfg['algo']}` (AEP {cfg['aep']}, likelihood `{cfg['aep_likelihood']}`, policy feedback "
        f"{cfg['policy_feedback']}, eta {cfg['pf_eta']})",
        f"- seed: {cfg['seed']}; steps: {record['steps']:,}; wall time: {record['wall_time_s'] / 60:.1f} min "
        f"({record['steps_per_s']:.0f} steps/s)",
        f"- machine: {record['machine']}; started {record['started']}",
        f"- envs: {cfg['num_envs']} in {cfg['num_workers']} process(es); "
        f"batch {cfg['num_envs'] * cfg['rollout_steps']}, "
        f"{cfg['update_epochs']} epochs of {cfg['minibatch_size']}-sample minibatches; lr {cfg['lr_actor']} "
        f"(linear decay {cfg['anneal_lr']}); entropy {cfg['ent_coef']}; initial log-std {cfg['log_std_init']}",
        "- full config: `train_result.json`; learning curve: `metrics.csv`",
    ]
    if init.parts:
        source_text = f" ({args.init_source})" if args.init_source else ""
        lines.append(
            f"- started from: `{init}`{source_text}, whose model card and records are in `init/`: its actor "
            f"weights and observation statistics (kept fixed), a fresh critic that learned alone for the first "
            f"{cfg['critic_warmup_steps']:,} steps"
        )
    if distill:
        lines += _distillation(distill, teacher_config, record, args)
    elif args.snapshot:
        shipped_steps = meta["steps"]
        lines.append(f"- shipped: the run's snapshot at {shipped_steps:,} of its {record['steps']:,} steps")
        selection = args.run / "selection.json"
        if selection.is_file():  # written by `ippo-ctrl select RUN`
            shutil.copy2(selection, dest / "selection.json")
            chosen = json.loads(selection.read_text())
            rank = [row["name"] for row in chosen["ranked"]].index(f"snapshots/{args.snapshot}") + 1
            lines.append(
                f"- chosen by `{chosen['command']}`: rank {rank} of {len(chosen['ranked'])} on validation seeds "
                f"{chosen['seeds'][0]}-{chosen['seeds'][1]} (`selection.json`)"
            )
    if layer:  # the policy's last layer, which the env applied in training and Policy.act applies itself
        structure = f", the table and self pairs of `{layer['robot']}`" if layer.get("robot") else ""
        lines.append(
            f"- last layer: a clearance projection (`ClearanceLayer`, `clearance_layer` in `config.json`): each "
            f"joint increment is moved to the nearest one whose first-order distances keep "
            f"{100 * layer['clearance_m']:.0f} cm from the {layer['n_obstacles']} obstacles (rows from the "
            f"observation's distance gradients){structure}; applied to every training step and by `Policy.act`"
        )
    if args.notes:
        lines += ["", "## Notes", "", args.notes]
    for title, (result, cmd, folder) in results.items():
        fe = result["final_error_mm"]
        lines += [
            "",
            f"## Evaluation, {title}",
            "",
            f"`{cmd}`: {result['episodes']} episodes, seeds {result['seeds'][0]}-{result['seeds'][1]} (never used in "
            f"training), deterministic actions, 100 steps each. Final error mean {fe['mean']:.2f} mm, std "
            f"{fe['std']:.2f}, median {fe['median']:.2f}, 90th percentile {fe['p90']:.2f}; collisions "
            f"{100 * result['collision_rate']:.1f} %.",
            "",
            _table(result),
            "",
            f"![evaluation, {title}]({folder}/eval.png)",
        ]
    (dest / "MODEL_CARD.md").write_text("\n".join(lines) + "\n")
    print(f"shipped {dest}")


if __name__ == "__main__":
    main()
