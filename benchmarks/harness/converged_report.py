"""The converged Push-T report: pilot and main-run tables, paired and equal-time rows, the ablations
(the paper's Table 5), sketch errors and stage times, printed; plots beside the results file; the summary
written back into it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .curves import (
    LAST_K,
    equal_time_rows,
    paired_rows,
    per_episode,
    plot_by_epoch,
    plot_curves,
    print_paired,
    print_run_table,
    print_sketch_errors,
    print_stage_times,
)
from .report import fmt, markdown_table, pyplot, save_epoch_plot, signed
from .results import read_json, set_result
from .stats import paired_difference

PAPER_TABLE5 = {
    "zero_lead": "0.79 ± 0.02",
    "action_only": "0.69 ± 0.07",
    "auxiliary_only": "0.75 ± 0.04",
    "bidirectional": "0.72 ± 0.06",
}  # image Push-T, DDPM-100 at zero lead, last ten checkpoints
VARIANT_NAMES = {
    "pam": "PAM, lead 1/8",
    "pam_rerun": "PAM, lead 1/8, evaluated again",
    "zero_lead": "PAM, zero lead",
    "action_only": "action-only backbone",
    "auxiliary_only": "auxiliary sketch only",
    "bidirectional": "bidirectional attention",
    "sketch_weight_1": "sketch-loss weight 1.0",
}


def ablation_rows(runs: dict, seed: int = 0) -> dict:
    """Table 5 at one training seed: each variant's last-5 coverage (mean ± std over those checkpoints, the
    paper's convention) and its paired difference from PAM over the initial conditions (same checkpoints' steps).
    zero_lead pairs with pam_rerun where there is one: the same checkpoints evaluated on zero_lead's machine."""

    def curve_of(arm: str) -> dict | None:
        return (runs.get(arm, {}).get(str(seed)) or {}).get("ddim16")

    rows = {}
    for arm in VARIANT_NAMES:
        curve = curve_of(arm)
        if not curve:
            continue
        reference = "pam_rerun" if arm == "zero_lead" and curve_of("pam_rerun") else "pam"
        pam = curve_of(reference)
        steps = sorted(map(int, curve))[-LAST_K:]
        cover = [curve[str(s)]["avg_max_reward"] for s in steps]
        row = {
            "steps": steps,
            "last5_mean": float(np.mean(cover)),
            "last5_std": float(np.std(cover)),
            "success_last5": float(np.mean([curve[str(s)]["pc_success"] for s in steps])),
            "ddpm100_last": (runs[arm][str(seed)].get("ddpm100") or {}).get("avg_max_reward"),
        }
        if pam and arm != reference and all(str(s) in pam for s in steps):
            row["vs_pam"] = paired_difference(
                per_episode(curve, steps).mean(0), per_episode(pam, steps).mean(0)
            )
            row["reference"] = reference
        rows[arm] = row
    return rows


def print_ablations(rows: dict, seed: int = 0) -> None:
    """Table 5 from ablation_rows, beside the paper's values."""
    print(f"\n### Ablations (Table 5), training seed {seed}: coverage over the last {LAST_K} checkpoints\n")
    header = [
        "variant",
        f"coverage, last {LAST_K} (mean ± std)",
        f"success, last {LAST_K}",
        "paired Δ vs PAM lead 1/8 [95%]",
        "DDPM-100, last",
        "paper (image Push-T)",
    ]
    cells = []
    for arm, row in rows.items():
        delta = row.get("vs_pam")
        cover = f"{row['last5_mean']:.3f} ± {row['last5_std']:.3f}"
        if len(row["steps"]) < LAST_K:  # e.g. zero_lead --from-shipped: the final checkpoint alone
            cover = (
                f"{row['last5_mean']:.3f} (step {row['steps'][-1]} only)"
                if len(row["steps"]) == 1
                else f"{cover} ({len(row['steps'])} checkpoints)"
            )
        cells.append(
            [
                VARIANT_NAMES[arm],
                cover,
                f"{row['success_last5']:.1f}%",
                "-"
                if delta is None
                else signed(delta)
                + (
                    f" (vs {VARIANT_NAMES[row['reference']]})" if row.get("reference", "pam") != "pam" else ""
                ),
                fmt(row["ddpm100_last"]),
                PAPER_TABLE5.get(arm, "-"),
            ]
        )
    print("\n".join(markdown_table(header, "lrrrrr", cells)))


def plot_ablations(
    runs: dict, anchors: int, path: Path, colors: dict[str, str], eval_only: set[str], seed: int = 0
) -> None:
    """Coverage by epoch of every variant at one training seed: the main arms in their `colors`, the
    `eval_only` arms (PAM's checkpoints evaluated otherwise) dotted in PAM's."""
    fig, ax = pyplot().subplots(figsize=(7, 4))
    others = iter(["tab:green", "tab:red", "tab:purple", "tab:brown"])  # main arms keep their colours
    for arm, name in VARIANT_NAMES.items():
        color = colors.get("pam" if arm in eval_only else arm) or next(others)
        run = runs.get(arm, {}).get(str(seed))
        if not (run and run.get("ddim16")):
            continue
        style = ":" if arm in eval_only else "-"
        plot_by_epoch(
            ax, run, anchors, style, marker="x" if arm == "pam_rerun" else ".", color=color, label=name
        )
    save_epoch_plot(
        fig,
        ax,
        path,
        "coverage, 50 episodes, DDIM-16",
        f"Push-T keypoints, ablations at training seed {seed}",
        8,
    )


def plot_pilot(runs: dict, anchors: int, path: Path) -> None:
    """Coverage by epoch of every pilot run (label -> seed -> run), PAM's solid."""
    fig, ax = pyplot().subplots(figsize=(7, 4))
    for label, seeds in runs.items():
        for seed, run in sorted(seeds.items()):
            style = "-" if label.startswith("pam") else "--"
            plot_by_epoch(ax, run, anchors, style, marker=".", label=f"{label} seed {seed}")
    save_epoch_plot(fig, ax, path, "coverage (avg max reward, DDIM-16)", "Recipe pilot", 6)


def report(path: Path, colors: dict[str, str], eval_only: set[str]) -> None:
    """Print the tables of the results at `path`, plot the pilot, the main arms' curves (in `colors`) and the
    ablations beside it, and write the summary back into it; `eval_only` arms train nothing."""
    results = read_json(path)
    if results is None:
        raise SystemExit(f"No results at {path}; run the benchmark first.")
    anchors = results["split"]["anchors"]
    summary = {"last_k": LAST_K}
    for name, runs in results.get("pilot", {}).items():
        summary.setdefault("pilot", {})[name] = print_run_table(f"Pilot {name}", runs)
    if results.get("pilot"):
        pilot_runs = {
            f"{arm} {name}": seeds for name, runs in results["pilot"].items() for arm, seeds in runs.items()
        }
        plot_pilot(pilot_runs, anchors, path.with_name(path.stem + "_pilot.png"))
    runs = results.get("runs", {})
    if runs:
        summary["runs"] = print_run_table(
            "Main runs and ablations (DDIM K=16, lead 1/8; zero_lead at lead 0)", runs
        )
        summary["paired"] = paired_rows(runs)
        if summary["paired"]:
            print_paired(summary["paired"], "PAM - action-only")
        summary["equal_time"] = equal_time_rows(runs, "pam", "action_only")
        for seed, row in summary["equal_time"].items():
            print(
                f"\nequal time, seed {seed}: within action-only's {row['wall_s'] / 3600:.2f} h PAM reached step "
                f"{row['pam_step']}, coverage {row['pam']:.3f} vs action-only's final {fmt(row['action_only'])}"
            )
        plot_curves(
            runs,
            anchors,
            path.with_name(path.stem + "_curve.png"),
            "Push-T keypoints, DP split (90 episodes), converged CPU protocol",
            colors,
            "training wall time (h, one thread, two runs side by side)",
        )
        summary["ablations"] = ablation_rows(runs)
        if set(summary["ablations"]) - set(colors):
            print_ablations(summary["ablations"])
            plot_ablations(runs, anchors, path.with_name(path.stem + "_ablations.png"), colors, eval_only)
    print_sketch_errors(
        runs,
        "Sketch error vs the true remaining path, validation episodes (median RMSE over anchors, px; "
        "B-spline floor E_rec = 3.2 px, delta_step = 8 px)",
    )
    print_stage_times(results, eval_only)
    set_result(path, ["summary"], summary)
