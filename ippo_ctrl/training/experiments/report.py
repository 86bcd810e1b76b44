"""Summaries, figures and the comparison table of a sweep's results (``ippo-ctrl sweep GRID.toml --plot``).

Statistics are over seeds: each seed's run gives one success rate per threshold (from ``eval_episodes``
targets); the table reports the mean over seeds and a 95 % confidence interval from Student's t with
``n - 1`` degrees of freedom (n the number of seeds; with 3 seeds the half-width is 2.48 standard deviations),
never narrower than the binomial interval of all the episodes pooled (seeds that happen to score alike
would otherwise give a zero-width interval).
"IPPO beats X at tau" is claimed only where the two intervals do not overlap; otherwise the table says the
difference is within the seed-to-seed spread.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

#: Thresholds the comparison table reports [mm].
TABLE_THRESHOLDS_MM = (10.0, 20.0, 50.0)
#: Drawing order and labels.
LABELS = {
    "ippo": "IPPO",
    "ippo-exact": "IPPO (exact AEP likelihood)",
    "ppo-aep": "PPO-AEP",
    "ppo-pf": "PPO-PF",
    "ppo": "PPO",
    "a2c": "A2C",
    "ddpg": "DDPG",
    "sac": "SAC",
    "td3": "TD3",
}


def mean_ci(values: list[float], level: float = 0.95) -> tuple[float, float]:
    """Mean and the half-width of its Student-t confidence interval (NaN for one value; NaNs dropped)."""
    x = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    if x.size == 1:
        return float(x[0]), math.nan
    from scipy.stats import t

    half = float(t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return float(x.mean()), half


def binomial_half_width(rate: float, episodes: int, z: float = 1.96) -> float:
    """The 95 % normal-approximation half-width [percentage points] of a success rate from ``episodes`` trials:
    a floor under the seed-to-seed interval, which is 0 when a few seeds happen to score alike."""
    if episodes < 1 or math.isnan(rate):
        return math.nan
    return 100.0 * z * math.sqrt(max(rate * (1.0 - rate), 0.0) / episodes)


def _stat(values: list[float]) -> dict[str, float]:
    mean, ci = mean_ci(values)
    return {"mean": mean, "ci95": ci}


def summarize(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (task, method, budget): success per threshold, steps to reach, final error, collisions, train time."""
    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        groups[(run["task"], run["method"], int(run["budget"]))].append(run)
    out = []
    for (task, method, budget), members in sorted(groups.items()):
        members.sort(key=lambda r: r["seed"])
        thresholds = []
        for k, row in enumerate(members[0]["eval"]["thresholds"]):
            success = [100.0 * m["eval"]["thresholds"][k]["success_rate"] for m in members]
            steps = [m["eval"]["thresholds"][k]["mean_steps_to_reach"] for m in members]
            s_mean, s_ci = mean_ci(success)
            episodes = sum(m["eval"]["episodes"] for m in members)
            s_ci = max(s_ci, binomial_half_width(s_mean / 100.0, episodes)) if not math.isnan(s_ci) else s_ci
            st_mean, st_ci = mean_ci(steps)
            thresholds.append(
                {
                    "threshold_mm": row["threshold_mm"],
                    "success_percent": s_mean,
                    "success_ci95": s_ci,
                    "success_per_seed": success,
                    "steps_to_reach": st_mean,
                    "steps_to_reach_ci95": st_ci,
                }
            )
        final = [m["eval"]["final_error_mm"]["mean"] for m in members]
        median = [m["eval"]["final_error_mm"]["median"] for m in members]
        collisions = [100.0 * m["eval"]["collision_rate"] for m in members]
        wall = [m["train"]["wall_time_s"] for m in members]
        rate = [m["train"]["steps_per_s"] for m in members]
        out.append(
            {
                "task": task,
                "method": method,
                "budget": budget,
                "seeds": [m["seed"] for m in members],
                "eval_episodes": members[0]["eval"]["episodes"],
                "thresholds": thresholds,
                "final_error_mm": _stat(final),
                "final_error_median_mm": _stat(median),
                "collision_percent": _stat(collisions),
                "train_wall_time_s": _stat(wall),
                "train_steps_per_s": _stat(rate),
            }
        )
    return out


def success_at(entry: dict[str, Any], threshold_mm: float) -> tuple[float, float]:
    """(mean, ci95) success [%] of one summary entry at a threshold."""
    for row in entry["thresholds"]:
        if abs(row["threshold_mm"] - threshold_mm) < 1e-9:
            return row["success_percent"], row["success_ci95"]
    return math.nan, math.nan


def _ordered(summary: list[dict[str, Any]], task: str, budget: int) -> list[dict[str, Any]]:
    order = list(LABELS)
    entries = [e for e in summary if e["task"] == task and e["budget"] == budget]
    return sorted(entries, key=lambda e: order.index(e["method"]) if e["method"] in order else len(order))


def verdict(ippo: tuple[float, float], other: tuple[float, float]) -> str:
    """'better' / 'worse' where the 95 % intervals do not overlap, else 'within spread'."""
    (a, da), (b, db) = ippo, other
    if any(math.isnan(v) for v in (a, da, b, db)):
        return "n/a"
    if a - da > b + db:
        return "IPPO better"
    if a + da < b - db:
        return "IPPO worse"
    return "within spread"


def _curve(entry_runs: list[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steps, mean, min and max over seeds of one curve column, interpolated onto the first seed's steps."""
    curves = [[(r["step"], r[key]) for r in run["curve"] if r[key] is not None] for run in entry_runs]
    curves = [np.asarray(c, dtype=np.float64) for c in curves if c]
    if not curves:
        return (np.empty(0),) * 4
    steps = curves[0][:, 0]
    ys = np.stack([np.interp(steps, c[:, 0], c[:, 1]) for c in curves])
    return steps, ys.mean(axis=0), ys.min(axis=0), ys.max(axis=0)


def write_report(data: dict[str, Any], folder: Path) -> list[Path]:
    """Figures (PNG) and the comparison table (Markdown) for a sweep's ``results.json`` data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    summary, runs = data["summary"], data["runs"]
    tasks = [t for t in ("reach", "obstacles") if any(e["task"] == t for e in summary)]
    budgets = sorted({e["budget"] for e in summary})
    written: list[Path] = []
    colors = {m: plt.get_cmap("tab10")(i) for i, m in enumerate(LABELS)}
    titles = {"reach": "without obstacles", "obstacles": "with obstacles"}
    for budget in budgets:
        tag = f"budget {budget:,} steps, {_seed_text(summary, budget)}, {_episodes_text(summary, budget)}"
        suffix = f"_{budget}" if len(budgets) > 1 else ""
        # learning curves (Fig. 6 a/d)
        fig, axes = plt.subplots(1, len(tasks), figsize=(6.5 * len(tasks), 4.5), squeeze=False)
        for ax, task in zip(axes[0], tasks, strict=True):
            for entry in _ordered(summary, task, budget):
                members = [r for r in runs if (r["task"], r["method"], r["budget"]) == (task, entry["method"], budget)]
                steps, mean, lo, hi = _curve(members, "mean_return")
                if steps.size:
                    c = colors.get(entry["method"])
                    ax.plot(steps, mean, label=LABELS.get(entry["method"], entry["method"]), color=c)
                    ax.fill_between(steps, lo, hi, color=c, alpha=0.15)
            ax.set(xlabel="environment steps", ylabel="episode return (last 100 episodes)", title=titles[task])
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.suptitle(f"Learning curves, mean over seeds, band: min-max ({tag})", fontsize=10)
        written.append(_save(fig, folder / f"learning_curves{suffix}.png"))
        # success vs threshold (Fig. 6 b/e) and steps to reach (Fig. 11)
        # The bars are clipped to what the quantity can take (a t-interval over 3 seeds can pass 0 or 100 %).
        for name, key, ci, ylabel, fig_title, (low, high) in (
            ("success_vs_threshold", "success_percent", "success_ci95", "success rate [%]", "Success vs threshold",
             (0.0, 100.0)),
            ("steps_to_reach", "steps_to_reach", "steps_to_reach_ci95", "mean steps to reach", "Steps to reach",
             (0.0, math.inf)),
        ):  # fmt: skip
            fig, axes = plt.subplots(1, len(tasks), figsize=(6.5 * len(tasks), 4.5), squeeze=False)
            for ax, task in zip(axes[0], tasks, strict=True):
                for entry in _ordered(summary, task, budget):
                    th = [r["threshold_mm"] for r in entry["thresholds"]]
                    y = [r[key] for r in entry["thresholds"]]
                    err = np.array([r[ci] for r in entry["thresholds"]], dtype=float)
                    mean = np.array(y, dtype=float)
                    below, above = mean - np.maximum(mean - err, low), np.minimum(mean + err, high) - mean
                    ax.errorbar(th, y, yerr=np.vstack([below, above]), marker="o", ms=3, capsize=2,
                                color=colors.get(entry["method"]),
                                label=LABELS.get(entry["method"], entry["method"]))  # fmt: skip
                ax.set(xlabel="threshold [mm]", ylabel=ylabel, title=titles[task])
                ax.grid(alpha=0.3)
                ax.legend(fontsize=8)
            fig.suptitle(f"{fig_title}, mean over seeds, bars: 95 % CI ({tag})", fontsize=10)
            written.append(_save(fig, folder / f"{name}{suffix}.png"))
        # training time per method (Table I)
        fig, ax = plt.subplots(figsize=(10, 4.5))
        methods = [m for m in LABELS if any(e["method"] == m and e["budget"] == budget for e in summary)]
        width = 0.8 / max(len(tasks), 1)
        for k, task in enumerate(tasks):
            entries = [e for e in summary if e["task"] == task and e["budget"] == budget]
            values = {e["method"]: e["train_wall_time_s"] for e in entries}
            xs = [i + k * width for i, m in enumerate(methods) if m in values]
            ys = [values[m]["mean"] / 60 for m in methods if m in values]
            es = [values[m]["ci95"] / 60 for m in methods if m in values]
            ax.bar(xs, ys, width, yerr=es, capsize=2, label=titles[task])
        ax.set_xticks([i + width * (len(tasks) - 1) / 2 for i in range(len(methods))])
        ax.set_xticklabels([LABELS[m] for m in methods], rotation=20, fontsize=8)
        ax.set(ylabel="training wall time [min]", title=f"Training time per run ({tag})")
        ax.grid(alpha=0.3, axis="y")
        ax.legend()
        written.append(_save(fig, folder / f"training_time{suffix}.png"))
    table = folder / "results.md"
    table.write_text(comparison_markdown(data))
    written.append(table)
    return written


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _seed_text(summary: list[dict[str, Any]], budget: int) -> str:
    counts = sorted({len(e["seeds"]) for e in summary if e["budget"] == budget})
    return f"{'/'.join(map(str, counts))} seed{'s' if counts != [1] else ''}"


def _episodes_text(summary: list[dict[str, Any]], budget: int) -> str:
    counts = sorted({e["eval_episodes"] for e in summary if e["budget"] == budget})
    return f"{'/'.join(map(str, counts))} targets per seed"


def _pm(mean: float, ci: float, digits: int = 0) -> str:
    if math.isnan(mean):
        return "n/a"
    if math.isnan(ci):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {ci:.{digits}f}"


#: What the paper reports (REFERENCE §1), beside ours.
PAPER = {
    "reach": "paper (IPPO, 1e6 steps, 5 seeds): 100 % within 50 mm, over 65 % within 10 mm, mean error 6 ± 2 mm; "
    "IPPO highest reward and success, above all below 50 mm; training 2 h 40 min per 1e6 steps (i7 + RTX 2080 Ti)",
    "obstacles": "paper (1e6 steps, 3 seeds): IPPO best above 20 mm, SAC best below 20 mm (numbers only in a "
    "figure); training 11 h 28 min per 1e6 steps",
}


def comparison_markdown(data: dict[str, Any]) -> str:
    """The results table: success at 10/20/50 mm with 95 % CIs, final error, collisions, time, verdicts."""
    summary = data["summary"]
    missing = f"; the {len(data['missing'])} missing are listed there" if data["missing"] else ""
    lines = [
        "# The paper's comparison, reproduced with this library",
        "",
        f"Generated by `ippo-ctrl sweep {Path(data['grid']).name} --plot` from `results.json` "
        f"({data['finished']} of {data['cells']} runs finished{missing}).",
        "Success: the paper's protocol (deterministic actions, 100 steps, a collision before reaching is a failure) "
        "on seeded targets never used in training; mean over seeds ± the 95 % Student-t half-width. "
        "Verdicts compare IPPO with each method at 10 / 20 / 50 mm: 'better' or 'worse' only where the two "
        "95 % intervals do not overlap, else 'within spread'.",
        "",
        *_setup_lines(data),
    ]
    for budget in sorted({e["budget"] for e in summary}):
        for task in ("reach", "obstacles"):
            entries = _ordered(summary, task, budget)
            if not entries:
                continue
            ippo = next((e for e in entries if e["method"] == "ippo"), None)
            lines += [
                f"## {'Without' if task == 'reach' else 'With'} obstacles, {budget:,} steps per run "
                f"({_seed_text(summary, budget)}, {_episodes_text(summary, budget)})",
                "",
                f"{PAPER[task]}.",
                "",
                "| method | seeds | success 10 mm [%] | 20 mm | 50 mm | final error [mm] | collisions [%] "
                "| train time [min] | IPPO vs this at 10 / 20 / 50 mm |",
                "|---|---|---|---|---|---|---|---|---|",
            ]
            for e in entries:
                cells = [_pm(*success_at(e, t)) for t in TABLE_THRESHOLDS_MM]
                if ippo is None or e is ippo:
                    verdicts = "-"
                else:
                    verdicts = " / ".join(verdict(success_at(ippo, t), success_at(e, t)) for t in TABLE_THRESHOLDS_MM)
                fe, col, wall = e["final_error_mm"], e["collision_percent"], e["train_wall_time_s"]
                lines.append(
                    f"| {LABELS.get(e['method'], e['method'])} | {len(e['seeds'])} | {' | '.join(cells)} "
                    f"| {_pm(fe['mean'], fe['ci95'], 1)} | {_pm(col['mean'], col['ci95'], 1)} "
                    f"| {_pm(wall['mean'] / 60, wall['ci95'] / 60, 1)} | {verdicts} |"
                )
            lines.append("")
            if ippo is not None:
                lines += [*standing_lines(entries, ippo), ""]
    figures = ("learning_curves", "success_vs_threshold", "steps_to_reach", "training_time")
    lines += ["## Figures", ""] + [f"![{name}]({name}.png)" for name in figures] + [""]
    return "\n".join(lines) + "\n"


def standing_lines(entries: list[dict[str, Any]], ippo: dict[str, Any]) -> list[str]:
    """Where IPPO stands at each table threshold, in words: the methods it beats, those within the spread of
    the seeds, and those that beat it (the verdicts of :func:`verdict`)."""
    lines = []
    for t in TABLE_THRESHOLDS_MM:
        groups: dict[str, list[str]] = {"IPPO better": [], "within spread": [], "IPPO worse": [], "n/a": []}
        for e in entries:
            if e is not ippo:
                groups[verdict(success_at(ippo, t), success_at(e, t))].append(LABELS.get(e["method"], e["method"]))
        parts = [
            f"beats {', '.join(groups['IPPO better']) or 'none'}",
            f"is within the spread of {', '.join(groups['within spread']) or 'none'}",
            f"is beaten by {', '.join(groups['IPPO worse']) or 'none'}",
        ]
        if groups["n/a"]:
            parts.append(f"cannot be compared with {', '.join(groups['n/a'])} (one seed)")
        lines.append(f"- at {t:g} mm IPPO " + "; ".join(parts) + ".")
    return lines


def _span_h(runs: list[dict[str, Any]]) -> float | None:
    """Hours from the first run's start to the last run's finish (sessions and pauses included)."""
    import datetime as dt

    try:
        starts = [dt.datetime.strptime(r["started"], "%Y-%m-%dT%H:%M:%S%z") for r in runs]
        ends = [dt.datetime.strptime(r["finished"], "%Y-%m-%dT%H:%M:%S%z") for r in runs]
    except (KeyError, ValueError):
        return None
    return (max(ends) - min(starts)).total_seconds() / 3600


def _setup_lines(data: dict[str, Any]) -> list[str]:
    """What every run shared: env, our trainer's settings, the baselines' settings, machine, CPU time."""
    runs = data.get("runs", [])
    if not runs:
        return []
    first = runs[0]
    envs = sorted({f"`{r['env_id']}` with `{json.dumps(r['env_kwargs'], sort_keys=True)}`" for r in runs})
    machines = sorted({r.get("machine", "?") for r in runs})
    train_h = sum(r["train"]["wall_time_s"] for r in runs) / 3600
    cpu = [r["train"]["cpu_time_s"] for r in runs if "cpu_time_s" in r["train"]]
    cpu_text = (
        f"; CPU time of training summed over the {len(cpu)} runs that record it {sum(cpu) / 3600:.1f} h" if cpu else ""
    )
    span = _span_h(runs)
    span_text = f"; first start to last finish {span:.1f} h" if span is not None else ""
    return [
        "## Setup",
        "",
        "- environments (every method the same observation, action, reward and 100-step episodes): " + "; ".join(envs),
        f"- our PPO family (IPPO, PPO-AEP, PPO-PF, PPO, IPPO with the exact AEP likelihood): the shipped "
        f"policies' trainer settings plus `{json.dumps(first.get('ppo', {}), sort_keys=True)}`; the presets differ "
        "only in their switches",
        f"- stable-baselines3 A2C, DDPG, SAC, TD3: `{json.dumps(first.get('sb3', {}), sort_keys=True)}`, otherwise "
        "the library's defaults (DDPG/TD3 with Gaussian exploration noise 0.1 of the action bound)",
        f"- machine: {', '.join(machines)}; one CPU per run; training wall time summed over the runs "
        f"{train_h:.1f} h{cpu_text}{span_text}",
        "",
    ]
