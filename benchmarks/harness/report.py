"""Reports: markdown tables, number cells, stage histograms' counts and matplotlib figures saved to files."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

# Every figure draws an arm in the same colour; other arms (ablations) take the colours after these.
ARM_COLORS = {"pam": "tab:blue", "action_only": "tab:orange"}


def markdown_table(header: Sequence[str], align: str, rows: Iterable[Sequence[object]]) -> list[str]:
    """The lines of a markdown table; `align` has one letter per column, "l" (left) or "r" (right)."""
    if len(align) != len(header) or set(align) - {"l", "r"}:
        raise ValueError(f"align needs one 'l' or 'r' per column ({len(header)}), got {align!r}.")
    separator = "|" + "".join("---:|" if a == "r" else "---|" for a in align)
    return [_row(header), separator, *(_row(row) for row in rows)]


def _row(cells: Sequence[object]) -> str:
    return "| " + " | ".join(str(cell) for cell in cells) + " |"


def fmt(value, spec=".3f") -> str:
    """A table cell: `value` formatted with `spec`, "-" for None."""
    return "-" if value is None else format(value, spec)


def signed(difference: dict, scale: float = 1.0, digits: int = 3) -> str:
    """A table cell of a paired difference (stats.paired_difference and kin): its mean and 95% interval,
    signed, times `scale` (100: points), e.g. +0.012 [-0.030, +0.055]."""
    mean, (low, high) = scale * difference["mean"], (scale * v for v in difference["ci95"])
    return f"{mean:+.{digits}f} [{low:+.{digits}f}, {high:+.{digits}f}]"


def stage_counts(max_rewards: list[float], stages: int = 5) -> list[int]:
    """Episodes whose highest reward was 0, 1, ..., stages - 1 (gym_aloha's reward stages: 0..4)."""
    counts = [0] * stages
    for reward in max_rewards:
        counts[int(round(reward))] += 1
    return counts


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> None:
    """Lay `fig` out, save it at `path` (120 dpi), close it and print where it went."""
    plt = pyplot()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"\nplot: {path}")


def save_epoch_plot(fig, ax, path: Path, ylabel: str, title: str, legend_size: int) -> None:
    """Label a metric-vs-epoch axis, then save the figure at `path` (see save_figure)."""
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size)
    save_figure(fig, path)
