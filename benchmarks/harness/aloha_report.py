"""The ALOHA drivers' reports: per arm, success (with its 95% Wilson interval), episodes per furthest reward
stage, wall times and learning curves, as markdown tables and figures beside the results file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .aloha import GYM_TASKS, PAPER, STAGES
from .report import ARM_COLORS, markdown_table, pyplot, stage_counts
from .results import load_results
from .runs import REPO
from .stats import mcnemar_exact, paired_difference


def shown(path: Path) -> Path:
    """`path` relative to the repository when it is inside it."""
    return path.relative_to(REPO) if path.is_relative_to(REPO) else path


def wall_minutes(result: dict, stage: str) -> str:
    """A table cell: the arm's summed wall time of `stage` in minutes."""
    return f"{result.get('wall_s', {}).get(stage, 0) / 60:.0f} min"


def stages_legend(task: str) -> str:
    """The task's reward stages by number, and the paper's result."""
    return f"stages: {', '.join(f'{i} = {s}' for i, s in enumerate(STAGES[task]))}; paper: {PAPER}"


def plot_stages(arms: dict[str, dict], stages: tuple[str, ...], title: str, path: Path) -> Path:
    """Grouped bars at `path`: per arm, how many evaluation episodes got furthest to each stage."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.4))
    width = 0.8 / max(1, len(arms))
    for i, (arm, result) in enumerate(arms.items()):
        xs = [stage + (i - (len(arms) - 1) / 2) * width for stage in range(len(stages))]
        ax.bar(
            xs,
            stage_counts(result["max_rewards"]),
            width,
            color=ARM_COLORS.get(arm),
            label=f"{arm} ({result['pc_success']:.0f}% success)",
        )
    ax.set_xticks(range(len(stages)), [label.replace(" (", "\n(") for label in stages])
    ax.yaxis.get_major_locator().set_params(integer=True)
    ax.set_ylabel("episodes")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_learning_curves(arms: dict[str, dict], path: Path) -> Path:
    """Success per checkpoint of each arm at `path`, with its 95% Wilson band, against the training step and,
    where every checkpoint has its training time (``train_s``), against training minutes beside it."""
    plt = pyplot()
    timed = all("train_s" in point for result in arms.values() for point in result["curve"].values())
    fig, axes = plt.subplots(1, 2 if timed else 1, figsize=(12 if timed else 7, 3.6), squeeze=False)
    for ax, x_of, label in zip(
        axes[0],
        (lambda step, point: step, lambda step, point: point.get("train_s", 0) / 60),
        ("training step", "training wall time (min)"),
    ):
        for arm, result in arms.items():
            steps = sorted(int(s) for s in result["curve"])
            points = [result["curve"][str(s)] for s in steps]
            xs = [x_of(step, point) for step, point in zip(steps, points)]
            rates = [point["pc_success"] for point in points]
            low = [100 * point["wilson95"][0] for point in points]
            high = [100 * point["wilson95"][1] for point in points]
            (line,) = ax.plot(xs, rates, marker="o", color=ARM_COLORS.get(arm), label=arm)
            ax.fill_between(xs, low, high, color=line.get_color(), alpha=0.15)
        ax.set_xlabel(label)
        ax.set_ylabel("success (%)")
        ax.set_ylim(0, 100)
        ax.legend()
    fig.suptitle("Learning curves (band: 95% Wilson; earlier points on fewer episodes)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def success_table(arms: dict[str, dict], walls: bool = True) -> list[str]:
    """Per arm: success with its Wilson interval, mean max reward, episodes per stage, wall times (`walls`)."""
    header = [
        "arm",
        "success",
        "95% CI (Wilson)",
        "episodes",
        "avg max reward (0-4)",
        "episodes per furthest stage 0/1/2/3/4",
    ]
    rows = [
        [
            arm,
            f"{r['pc_success']:.1f}% ({sum(r['successes'])}/{r['n_episodes']})",
            f"{100 * r['wilson95'][0]:.1f}-{100 * r['wilson95'][1]:.1f}%",
            r["n_episodes"],
            f"{r['avg_max_reward']:.2f}",
            "/".join(map(str, stage_counts(r["max_rewards"]))),
            *([wall_minutes(r, "train"), wall_minutes(r, "eval")] if walls else []),
        ]
        for arm, r in arms.items()
    ]
    header += ["train wall", "eval wall"] if walls else []
    return markdown_table(header, "lrrrrl" + ("rr" if walls else ""), rows)


def paired_success(arms: dict[str, dict], first: str = "pam", second: str = "action_only") -> str | None:
    """`first` - `second` success over the same initial conditions (paired bootstrap 95%) and the exact
    McNemar test, as one line; None unless both arms were evaluated on the same episodes."""
    if first not in arms or second not in arms:
        return None
    a, b = arms[first], arms[second]
    if (a["first_seed"], a["n_episodes"]) != (b["first_seed"], b["n_episodes"]):
        return None
    diff = paired_difference(100.0 * np.asarray(a["successes"]), 100.0 * np.asarray(b["successes"]))
    test = mcnemar_exact(np.asarray(a["successes"]), np.asarray(b["successes"]))
    return (
        f"paired {first} - {second}: {diff['mean']:+.1f} points [{diff['ci95'][0]:+.1f}, {diff['ci95'][1]:+.1f}] "
        f"(bootstrap 95%, {diff['n']} initial conditions); McNemar p = {test['p']:.2g} "
        f"({test['first_only']} solved by {first} only, {test['second_only']} by {second} only)"
    )


def curve_table(arms: dict[str, dict]) -> list[str]:
    """Per arm, success at every checkpoint step any arm was evaluated at ("-" where it was not)."""
    steps = sorted({int(s) for r in arms.values() for s in r["curve"]})

    def cell(curve: dict, step: int) -> str:
        point = curve.get(str(step))
        return "-" if point is None else f"{point['pc_success']:.0f}% of {point['n_episodes']}"

    rows = [[arm, *(cell(r["curve"], s) for s in steps)] for arm, r in arms.items()]
    return markdown_table(["arm", *(f"step {s}" for s in steps)], "l" + "r" * len(steps), rows)


def report_state(path: Path) -> None:
    """Print bench_aloha_state's results at `path` (protocol, pilot, the arms' tables) and write its stage
    histogram and learning curves beside it."""
    results = load_results(path)
    if not results:
        raise SystemExit(f"No results at {path} yet.")
    print(json.dumps(results.get("protocol", {}), indent=2))
    if "pilot" in results:
        print("\npilot:", json.dumps(results["pilot"].get("chosen", {})))
        for name, run in results["pilot"].get("runs", {}).items():
            print(f"  {name}: {run['pc_success']:.0f}% of {run['n_episodes']}")
    arms = results.get("arms", {})
    if not arms:
        return
    task = results["protocol"]["task_key"]
    print()
    print("\n".join(success_table(arms)))
    print(f"\n{stages_legend(task)}")
    extra = {arm: r["extra_eval"] for arm, r in arms.items() if "extra_eval" in r}
    if extra:
        first = next(iter(extra.values()))
        print(
            f"\nthe final checkpoints on {first['n_episodes']} further episodes (env seeds {first['first_seed']}..):"
        )
        print("\n".join(success_table(extra, walls=False)))
        paired = paired_success(extra)
        if paired is not None:
            print(paired)
    print("\nlearning curves (success %):")
    print("\n".join(curve_table(arms)))
    stem = path.with_suffix("")
    observed = "top camera" if results["protocol"].get("obs_type") == "camera" else "object state"
    shown_arms, on = (extra, f", {first['n_episodes']} paired") if len(extra) == len(arms) else (arms, "")
    title = f"{GYM_TASKS[task]} ({observed}): furthest stage per episode{on}"
    for figure in (
        plot_stages(shown_arms, STAGES[task], title, stem.with_name(stem.name + "_stages.png")),
        plot_learning_curves(arms, stem.with_name(stem.name + "_curve.png")),
    ):
        print(f"figure: {shown(figure)}")
