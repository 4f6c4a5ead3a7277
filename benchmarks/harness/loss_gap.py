"""fp32 vs bf16 loss curves of one run on the same batches and noise: their gap over the final steps and
the figure of both."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

from .report import pyplot


def gap_report(curves: dict, window: int) -> dict:
    """Mean losses over the final `window` steps, the relative and paired (per step, bf16 - fp32) gaps, and the
    held-out fp32 scores' relative gap."""
    fp32, bf16 = curves["losses"]["fp32"], curves["losses"]["bf16"]
    window = min(window, len(fp32))
    tail32, tail16 = fp32[-window:], bf16[-window:]
    diffs = [b - a for a, b in zip(tail32, tail16)]
    mean32, mean16 = statistics.fmean(tail32), statistics.fmean(tail16)
    sem = statistics.stdev(diffs) / math.sqrt(len(diffs)) if len(diffs) > 1 else float("nan")
    held = curves["heldout_fp32_loss"]
    return {
        "final_window_steps": window,
        "final_window_mean_loss": {"fp32": mean32, "bf16": mean16},
        "relative_gap": (mean16 - mean32) / mean32,
        "paired_diff_mean": statistics.fmean(diffs),
        "paired_diff_sem": sem,
        "heldout_fp32_loss": held,
        "heldout_relative_gap": (held["bf16"] - held["fp32"]) / held["fp32"],
    }


def smooth(values: list[float], window: int) -> list[float]:
    """Trailing moving average over `window` values (fewer at the start)."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def plot_loss_gap(curves: dict, report: dict, window: int, path: Path, batch_size: int) -> None:
    """Both loss curves (raw and smoothed over `window`, log scale) over their smoothed difference, at `path`."""
    plt = pyplot()
    fig, (top, bottom) = plt.subplots(
        2, 1, figsize=(7, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]}
    )
    styles = {
        "fp32": ("tab:blue", 4.0, "-"),
        "bf16": ("tab:orange", 1.5, "--"),
    }  # bf16 drawn over a wide fp32 line
    for precision, losses in curves["losses"].items():
        steps = range(1, len(losses) + 1)
        color, width, dash = styles[precision]
        top.plot(steps, losses, color=color, alpha=0.2, lw=0.8)
        top.plot(
            steps,
            smooth(losses, window),
            color=color,
            lw=width,
            ls=dash,
            label=f"{precision} (mean of last {report['final_window_steps']}: "
            f"{report['final_window_mean_loss'][precision]:.4f})",
        )
    top.set_yscale("log")
    top.set_ylabel("training loss (Eq. 5)")
    top.set_title(f"PAM 4x128, keypoint Push-T, batch {batch_size}: fp32 vs bf16 autocast")
    top.legend(fontsize=8)
    top.grid(alpha=0.3)
    diff = [b - a for a, b in zip(curves["losses"]["fp32"], curves["losses"]["bf16"])]
    bottom.plot(range(1, len(diff) + 1), smooth(diff, window), color="tab:gray", lw=1.5)
    bottom.axhline(0, color="black", lw=0.6)
    bottom.set_ylabel("bf16 - fp32\n(smoothed)")
    bottom.set_xlabel("training step (same batches and noise in both)")
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
