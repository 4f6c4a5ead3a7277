"""Learning curves of evaluated checkpoints: per-run summaries, tables and plots.

The results hold `runs[arm][seed]` records of this shape (written by a driver that evaluates every
checkpoint of a lerobot-train run):

    {"meta": {"recipe": {"batch": ...}, "steps": final step, "train_wall_s": {step: s},
              "train_segments": [{"start", "end", "resume_step"}]},
     CURVE: {step: {"avg_max_reward", "pc_success", "max_rewards", "successes", "n", "eval_s"}},
     FINAL: {"step", ...the same record}, "sketch_error": {"wall_s", "checkpoints": {step: {...}}}}

CURVE is the evaluation of every checkpoint, FINAL the last checkpoint's under another sampler.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .report import fmt, markdown_table, pyplot, save_figure, signed
from .stats import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, bootstrap_ci, paired_difference

CURVE, FINAL = "ddim16", "ddpm100"
LAST_K = 5  # the curve's end: the mean of its last checkpoints is steadier than the last one


def per_episode(curve: dict, steps: list[int], key: str = "max_rewards") -> np.ndarray:
    """(len(steps), n_episodes) per-episode max rewards (or successes, as 0/1) at the given checkpoints."""
    return np.array([curve[str(s)][key] for s in steps], dtype=float)


def steady_seconds_per_step(walls: dict) -> float | None:
    """Training seconds per step between the first and the last checkpoint (start-up left out)."""
    steps = sorted(int(s) for s in walls)
    if len(steps) < 2:
        return None
    return (walls[str(steps[-1])] - walls[str(steps[0])]) / (steps[-1] - steps[0])


def summarize(run: dict) -> dict:
    """Best, last-K and last coverage of a run's curve, its training time and its final-sampler coverage."""
    curve = run[CURVE]
    steps = sorted(int(s) for s in curve)
    best = max(steps, key=lambda s: curve[str(s)]["avg_max_reward"])
    last = steps[-LAST_K:]
    walls = run["meta"]["train_wall_s"]
    final = str(run["meta"]["steps"])
    return {
        "max": curve[str(best)]["avg_max_reward"],
        "max_step": best,
        f"last{LAST_K}_mean": float(np.mean([curve[str(s)]["avg_max_reward"] for s in last])),
        f"last{LAST_K}_success": float(np.mean([curve[str(s)]["pc_success"] for s in last])),
        "last": curve[str(steps[-1])]["avg_max_reward"],
        "last_step": steps[-1],
        "checkpoints": len(steps),
        "complete": steps[-1] == run["meta"]["steps"],
        "train_wall_s": walls.get(final),
        "s_per_step": steady_seconds_per_step(walls),
        FINAL: (run.get(FINAL) or {}).get("avg_max_reward"),
    }


def print_run_table(title: str, runs: dict) -> dict:
    """Print one row per evaluated run (summarize); returns the summaries, runs[arm][seed]."""
    print(f"\n### {title}\n")
    header = [
        "arm",
        "seed",
        "ckpts",
        "max (step)",
        f"mean last {LAST_K}",
        f"success last {LAST_K}",
        "last",
        "DDPM-100 last",
        "train h",
        "s/step",
    ]
    summary, rows = {}, []
    for arm, seeds in runs.items():
        for seed, run in sorted(seeds.items()):
            if not run.get(CURVE):
                continue
            s = summary.setdefault(arm, {})[seed] = summarize(run)
            hours = None if s["train_wall_s"] is None else s["train_wall_s"] / 3600
            rows.append(
                [
                    arm,
                    seed,
                    f"{s['checkpoints']}{'' if s['complete'] else ' (running)'}",
                    f"{s['max']:.3f} ({s['max_step']})",
                    f"{s[f'last{LAST_K}_mean']:.3f}",
                    f"{s[f'last{LAST_K}_success']:.0f}%",
                    f"{s['last']:.3f}",
                    fmt(s[FINAL]),
                    fmt(hours, ".2f"),
                    fmt(s["s_per_step"], ".2f"),
                ]
            )
    print("\n".join(markdown_table(header, "llrrrrrrrr", rows)))
    return summary


def equal_time_rows(runs: dict, first: str, second: str) -> dict:
    """Per seed, `first`'s coverage at the last checkpoint it reached within `second`'s total training time."""
    rows = {}
    for seed in sorted(set(runs.get(first, {})) & set(runs.get(second, {}))):
        ours, theirs = runs[first][seed], runs[second][seed]
        budget = theirs["meta"]["train_wall_s"].get(str(theirs["meta"]["steps"]))
        within = [
            int(s)
            for s, w in ours["meta"]["train_wall_s"].items()
            if budget and w <= budget and s in ours[CURVE]
        ]
        if budget and within:
            step = max(within)
            rows[seed] = {
                "wall_s": budget,
                f"{first}_step": step,
                first: ours[CURVE][str(step)]["avg_max_reward"],
                second: theirs[CURVE][str(theirs["meta"]["steps"])]["avg_max_reward"]
                if str(theirs["meta"]["steps"]) in theirs[CURVE]
                else None,
            }
    return rows


def paired_rows(runs: dict, first: str = "pam", second: str = "action_only") -> dict:
    """`first` - `second` over the initial conditions at their last K and last common checkpoints (coverage,
    success), per seed and pooled over seeds (pooled_difference)."""
    rows, pooled = {}, {"last5": [], "last": [], "success_last5": []}
    for seed in sorted(set(runs.get(first, {})) & set(runs.get(second, {}))):
        ours, theirs = runs[first][seed][CURVE], runs[second][seed][CURVE]
        common = sorted(set(map(int, ours)) & set(map(int, theirs)))
        if not common:
            continue
        last5 = common[-LAST_K:]
        per_arm = {
            "last5": (per_episode(ours, last5).mean(0), per_episode(theirs, last5).mean(0)),
            "last": (per_episode(ours, common[-1:])[0], per_episode(theirs, common[-1:])[0]),
            "success_last5": (
                per_episode(ours, last5, "successes").mean(0),
                per_episode(theirs, last5, "successes").mean(0),
            ),
        }
        rows[seed] = {
            kind: {**paired_difference(*values), "steps": common[-1:] if kind == "last" else last5}
            for kind, values in per_arm.items()
        }
        for kind, (mine, other) in per_arm.items():
            pooled[kind].append(mine - other)
    if len(pooled["last5"]) > 1:
        rows["pooled"] = {kind: pooled_difference(diffs) for kind, diffs in pooled.items()}
    return rows


def pooled_difference(diffs: list[np.ndarray]) -> dict:
    """The per-episode differences averaged over the seeds, with the bootstrap 95% interval of their mean."""
    mean = np.mean(diffs, axis=0)
    low, high = bootstrap_ci(mean)
    return {"mean": float(mean.mean()), "ci95": [low, high], "n": int(mean.size), "seeds": len(diffs)}


def print_paired(rows: dict, title: str) -> None:
    """paired_rows as a table; `title` names the difference (e.g. "PAM - action-only")."""
    print(
        f"\n### Paired difference {title} over the initial conditions (bootstrap 95%, "
        f"{BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED})\n"
    )
    header = [
        "seed",
        f"coverage: mean of last {LAST_K} checkpoints",
        "coverage: last checkpoint",
        f"success rate: mean of last {LAST_K}",
    ]
    cells = [
        [seed] + [signed(row[k]) for k in ("last5", "last", "success_last5")] for seed, row in rows.items()
    ]
    print("\n".join(markdown_table(header, "lrrr", cells)))
    print(
        "\nThe interval resamples the initial conditions only (checkpoints and training seeds held fixed); "
        "'pooled' averages each episode's difference over the seeds first."
    )


def plot_by_epoch(ax, run: dict, anchors: int, style: str, **kwargs) -> None:
    """The run's coverage curve against epochs of `anchors` training anchors."""
    curve, batch = run.get(CURVE, {}), run["meta"]["recipe"]["batch"]
    steps = sorted(int(s) for s in curve)
    ax.plot(
        [s * batch / anchors for s in steps],
        [curve[str(s)]["avg_max_reward"] for s in steps],
        style,
        **kwargs,
    )


def plot_curves(
    runs: dict, anchors: int, path: Path, title: str, colors: dict[str, str], xlabel: str
) -> None:
    """Coverage by training step (epochs on top) and by training wall time (`xlabel`), arms in `colors` only."""
    plt = pyplot()
    fig, (by_step, by_time) = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for arm, seeds in runs.items():
        color = colors.get(arm)
        if color is None:
            continue
        for (seed, run), style in zip(sorted(seeds.items()), ["-", "--", ":", "-."]):
            curve, walls = run.get(CURVE, {}), run["meta"]["train_wall_s"]
            steps = sorted(int(s) for s in curve)
            cover = [curve[str(s)]["avg_max_reward"] for s in steps]
            label = f"{arm} seed {seed}"
            by_step.plot(steps, cover, style, color=color, marker=".", label=label)
            timed = [(walls[str(s)] / 3600, c) for s, c in zip(steps, cover) if str(s) in walls]
            if timed:
                by_time.plot(*zip(*timed), style, color=color, marker=".", label=label)
    batch = next((r["meta"]["recipe"]["batch"] for seeds in runs.values() for r in seeds.values()), None)
    if batch:
        top = by_step.secondary_xaxis(
            "top", functions=(lambda s: s * batch / anchors, lambda e: e * anchors / batch)
        )
        top.set_xlabel("epoch")
    by_step.set_xlabel("training step")
    by_time.set_xlabel(xlabel)
    episodes = next(
        (c["n"] for seeds in runs.values() for r in seeds.values() for c in r.get(CURVE, {}).values()), 0
    )
    by_step.set_ylabel(f"coverage (avg max reward)\n{episodes} episodes, DDIM-16, lead 1/8")
    for ax in (by_step, by_time):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    save_figure(fig, path)


def print_sketch_errors(runs: dict, heading: str) -> None:
    """Median sketch error per checkpoint (harness.sketch_error): one sample and the best of several."""
    rows = [
        (arm, seed, run["sketch_error"])
        for arm, seeds in runs.items()
        for seed, run in sorted(seeds.items())
        if run.get("sketch_error")
    ]
    if not rows:
        return
    print(f"\n### {heading}\n")
    cells = []
    for arm, seed, errors in rows:
        for step, e in sorted(errors["checkpoints"].items(), key=lambda kv: int(kv[0])):
            k = e["samples"]
            cells.append(
                [
                    arm,
                    seed,
                    step,
                    e["anchors"],
                    f"{e['single_median']:.1f}",
                    f"{e[f'best_of_{k}_median']:.1f} (K={k})",
                ]
            )
    print(
        "\n".join(
            markdown_table(["arm", "seed", "step", "anchors", "one sample", "best of K"], "llrrrr", cells)
        )
    )


def segment_walls(meta: dict) -> list[float]:
    """Each training segment's seconds: a finished one from start to end; an interrupted one (no end) up to
    the checkpoint the next segment resumed from, the work after it being lost (as train_wall_s counts)."""
    walls = {int(step): wall for step, wall in meta.get("train_wall_s", {}).items()} | {0: 0.0}
    segments = meta["train_segments"]
    seconds = []
    for segment, following in zip(segments, segments[1:] + [None]):
        if segment.get("end"):
            seconds.append(segment["end"] - segment["start"])
        elif following and {segment["resume_step"], following["resume_step"]} <= walls.keys():
            seconds.append(walls[following["resume_step"]] - walls[segment["resume_step"]])
    return seconds


def print_stage_times(results: dict, eval_only: set[str]) -> None:
    """Port, training segments, evaluations and sketch error per run; `eval_only` arms train nothing."""
    print("\n### Stage wall times\n")
    print(f"port: {fmt(results.get('stages', {}).get('port_s'), '.0f')} s")
    header = [
        "group",
        "arm",
        "seed",
        "train segments (s)",
        "train total h",
        "evals",
        "eval total h",
        "sketch error h",
    ]
    rows = []
    groups = [("main", results.get("runs", {}))] + [
        (f"pilot {k}", v) for k, v in results.get("pilot", {}).items()
    ]
    for group, runs in groups:
        for arm, seeds in runs.items():
            for seed, run in sorted(seeds.items()):
                segs = segment_walls(run["meta"])
                if arm in eval_only:  # trains nothing: its checkpoints are the source arm's
                    segs = []
                evals = [r["eval_s"] for r in run.get(CURVE, {}).values() if r.get("eval_s")]
                evals += [run[FINAL]["eval_s"]] if run.get(FINAL, {}).get("eval_s") else []
                rows.append(
                    [
                        group,
                        arm,
                        seed,
                        ", ".join(f"{s:.0f}" for s in segs),
                        f"{sum(segs) / 3600:.2f}",
                        len(evals),
                        f"{sum(evals) / 3600:.2f}",
                        fmt((run.get("sketch_error") or {}).get("wall_s", 0) / 3600, ".2f"),
                    ]
                )
    print("\n" + "\n".join(markdown_table(header, "llllrrrr", rows)))
