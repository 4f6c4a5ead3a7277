"""Sketch capacity audit (paper Appendix A.3, Figure 8): choose the number of control points M.

For each candidate M the audit fits the sketch of every training-sampler anchor's remaining
path and measures

  E_rec(M)    scalar RMSE between each anchor's fitted spline, decoded at the N = 64 phase
              samples, and its N resampled phase targets; anchors, phase samples and
              configuration dimensions weigh equally;
  delta_step  RMS of the configuration increments over all adjacent frame pairs within
              episodes and all dimensions, stationary steps retained (the per-step motion
              reference).

It recommends the smallest M with E_rec(M) < delta_step (the paper's criterion; the paper does
not require the smallest such M, it only checks that the adopted one satisfies it).

Anchors are the frames a LeRobot `EpisodeAwareSampler` draws with `drop_n_last_frames`
(default 7, the value of LeRobot's diffusion policy and of Diffusion Policy's Push-T sampler:
horizon 16 - n_action_steps 8 - n_obs_steps 2 + 1 = 7, so the last 7 frames of each episode are
never the current frame of a training sample). Pass 0 to audit every frame (the paper's LIBERO
audit). The audit runs over the training episodes, `--dataset.episodes` (default: every episode
of the dataset), through the same `training_anchors` as the sketch normalizer.

    lerobot-pam-audit --dataset.repo_id=lerobot/pusht --dataset.root=/data/pusht \\
        --num-control-points=4,6,8,10,12,14,16,20,24 --output-dir=outputs/pam_audit
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from lerobot_pam.joint_paths import ConfigurationTable, training_anchors
from lerobot_pam.sketch import DEFAULT_NUM_PHASE_SAMPLES, PARAMETERIZATIONS, BatchedSketchFitter, fit_operator

DEFAULT_CANDIDATES = (4, 6, 8, 10, 12, 14, 16, 20, 24)
DEFAULT_DROP_N_LAST_FRAMES = 7
DEFAULT_BATCH_SIZE = 512


# ----------------------------------------------------------------------------- the pure audit


def delta_step(table: ConfigurationTable) -> float:
    """RMS of configuration increments over adjacent frame pairs within episodes and all dims.

    Paper: App. A.3 (per-step motion reference delta_step).
    """
    increments = [np.diff(path, axis=0) for path in table.episode_paths() if len(path) > 1]  # (T_e - 1, d)
    if not increments:
        raise ValueError("Every episode has a single frame; the per-step motion reference is undefined.")
    return float(np.sqrt(np.mean(np.concatenate(increments) ** 2)))


def reconstruction_errors(
    table: ConfigurationTable,
    anchors: np.ndarray,
    num_control_points: Sequence[int],
    num_phase_samples: int = DEFAULT_NUM_PHASE_SAMPLES,
    parameterization: str = "arc_length",
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = False,
) -> tuple[dict[int, float], int]:
    """E_rec(M) for each M over `anchors`, and the number of degenerate (zero-sketch) anchors.

    The phase resampling does not depend on M, so each batch is resampled once and fitted for
    every candidate.
    Paper: App. A.3 (E_rec(M)).
    """
    fitters = {m: BatchedSketchFitter(m, num_phase_samples, parameterization) for m in num_control_points}
    bases = {
        m: torch.from_numpy(fit_operator(m, num_phase_samples).basis.copy()) for m in num_control_points
    }  # (N, M)
    squared_error = dict.fromkeys(num_control_points, 0.0)
    resampler = next(iter(fitters.values()))
    num_degenerate = 0
    batches = range(0, len(anchors), batch_size)
    for start in tqdm(batches, desc="sketch audit", unit="batch", disable=not progress, file=sys.stderr):
        paths, lengths = table.remaining_paths(anchors[start : start + batch_size])  # (B, L, d), (B,)
        resampled, degenerate = resampler.resample(paths, lengths, eps=table.eps)  # (B, N, d), (B,)
        num_degenerate += int(degenerate.sum())
        for m, fitter in fitters.items():
            decoded = torch.einsum("nm,bmd->bnd", bases[m], fitter.fit(resampled, degenerate))  # (B, N, d)
            squared_error[m] += float(((decoded - resampled) ** 2).sum())
    count = len(anchors) * num_phase_samples * table.configurations.shape[1]
    return {m: float(np.sqrt(squared_error[m] / count)) for m in num_control_points}, num_degenerate


def recommend(errors: dict[int, float], reference: float) -> int | None:
    """Smallest M with E_rec(M) < delta_step, or None when no candidate qualifies.

    Paper: App. A.3 criterion (the paper checks it for the adopted M; it does not pick the smallest).
    """
    passing = [m for m, error in sorted(errors.items()) if error < reference]
    return passing[0] if passing else None


def audit_capacity(
    table: ConfigurationTable,
    num_control_points: list[int],
    num_phase_samples: int = DEFAULT_NUM_PHASE_SAMPLES,
    parameterization: str = "arc_length",
    drop_n_last_frames: int = DEFAULT_DROP_N_LAST_FRAMES,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = False,
) -> dict:
    """Run the Appendix A.3 audit over `table`'s training episodes; returns a JSON-ready dict.

    Keys: delta_step, candidates (list of {num_control_points, e_rec, normalized_error}, sorted by
    M), recommended_num_control_points (None if no candidate has E_rec < delta_step), and the
    settings and counts the numbers depend on.
    """
    candidates = sorted({int(m) for m in num_control_points})
    if not candidates:
        raise ValueError("Give at least one candidate number of control points.")
    if parameterization not in PARAMETERIZATIONS:
        raise ValueError(f"Unknown parameterization {parameterization!r}; use one of {PARAMETERIZATIONS}.")
    anchors = training_anchors(table, drop_n_last_frames)
    if len(anchors) == 0:
        raise ValueError(
            f"No anchors: every episode has at most drop_n_last_frames={drop_n_last_frames} frames. Lower --drop-n-last-frames."
        )
    reference = delta_step(table)
    if reference == 0.0:
        raise ValueError("The configuration never changes (delta_step = 0); check --state-key and --exclude.")
    errors, num_degenerate = reconstruction_errors(
        table, anchors, candidates, num_phase_samples, parameterization, batch_size, progress
    )
    return {
        "delta_step": reference,
        "candidates": [
            {"num_control_points": m, "e_rec": errors[m], "normalized_error": errors[m] / reference}
            for m in candidates
        ],
        "recommended_num_control_points": recommend(errors, reference),
        "num_anchors": int(len(anchors)),
        "num_degenerate_anchors": num_degenerate,
        "num_frames": len(table),
        "num_episodes": len(table.episode_paths()),
        "training_episodes": table.training_episodes,
        "sketch_dims": list(table.sketch_dims),
        "eps": table.eps,
        "num_phase_samples": num_phase_samples,
        "parameterization": parameterization,
        "drop_n_last_frames": drop_n_last_frames,
    }


# ----------------------------------------------------------------------------- reporting


def format_table(result: dict) -> str:
    """Markdown table of M, E_rec(M), E_rec/delta_step, with the recommended row marked."""
    lines = ["| M | E_rec(M) | E_rec / delta_step |", "|---:|---:|---:|"]
    for row in result["candidates"]:
        mark = (
            " <- recommended" if row["num_control_points"] == result["recommended_num_control_points"] else ""
        )
        lines.append(
            f"| {row['num_control_points']} | {row['e_rec']:.4g} | {row['normalized_error']:.4f}{mark} |"
        )
    return "\n".join(lines)


def plot_audit(result: dict, path: Path, title: str = "") -> None:
    """Figure-8-style plot: E_rec(M)/delta_step on a log axis, dashed line at 1, recommended M filled."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ms = [row["num_control_points"] for row in result["candidates"]]
    ratio = np.maximum([row["normalized_error"] for row in result["candidates"]], 1e-12)  # log axis needs > 0
    figure, axis = plt.subplots(figsize=(5, 3.5), dpi=120)
    axis.plot(ms, ratio, "o-", color="tab:blue", markerfacecolor="white", label="E_rec(M) / δ_step")
    axis.axhline(1.0, linestyle="--", color="gray", label="ratio = 1")
    recommended = result["recommended_num_control_points"]
    if recommended is not None:
        axis.plot(
            [recommended],
            [ratio[ms.index(recommended)]],
            "o",
            color="tab:blue",
            markersize=9,
            label=f"recommended M = {recommended}",
        )
    axis.set_yscale("log")
    axis.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    axis.yaxis.set_minor_locator(matplotlib.ticker.LogLocator(subs=(2.0, 3.0, 5.0)))
    axis.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    axis.set_xlabel("control points M")
    axis.set_ylabel("E_rec / δ_step")
    axis.set_xticks(ms)
    axis.set_title(title or f"Sketch capacity audit (δ_step = {result['delta_step']:.4g})", fontsize=9)
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


# ----------------------------------------------------------------------------- CLI


def _int_list(text: str) -> list[int]:
    """'4,6,8' or '[4, 6, 8]' -> [4, 6, 8]."""
    try:
        return [int(item) for item in text.strip("[] ").split(",") if item.strip()]
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from error


def _exclude_list(text: str) -> list[str]:
    """'6,13' or 'left_gripper,right_gripper'; '' or 'none' excludes nothing."""
    if text.strip().lower() in ("", "none", "[]"):
        return []
    return [item.strip() for item in text.strip("[] ").split(",") if item.strip()]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lerobot-pam-audit",
        description="PAM sketch capacity audit (Appendix A.3): E_rec(M) vs the per-step motion reference delta_step.",
    )
    parser.add_argument(
        "--dataset.repo_id",
        dest="repo_id",
        default=None,
        help="dataset repo id; locates the dataset under $HF_LEROBOT_HOME when --dataset.root is not given",
    )
    parser.add_argument(
        "--dataset.root",
        dest="root",
        default=None,
        help="local LeRobotDataset root (the folder holding meta/ and data/)",
    )
    parser.add_argument(
        "--dataset.episodes",
        dest="episodes",
        type=_int_list,
        default=None,
        help="training episodes to audit, comma-separated indices (default: every episode)",
    )
    parser.add_argument("--state-key", default="observation.state", help="robot-configuration feature")
    parser.add_argument(
        "--exclude",
        type=_exclude_list,
        default=None,
        help="dims left out of the sketch, indices or names, comma-separated; default: names "
        "containing 'gripper'; '' or 'none' keeps every dim",
    )
    parser.add_argument(
        "--num-control-points",
        type=_int_list,
        default=list(DEFAULT_CANDIDATES),
        help="candidate M values, comma-separated (default: %(default)s)",
    )
    parser.add_argument("--num-phase-samples", type=int, default=DEFAULT_NUM_PHASE_SAMPLES)
    parser.add_argument("--parameterization", choices=PARAMETERIZATIONS, default="arc_length")
    parser.add_argument(
        "--drop-n-last-frames",
        type=int,
        default=DEFAULT_DROP_N_LAST_FRAMES,
        help="anchors = training-sampler frames: the last N frames of each episode are never "
        "sampled (7 for LeRobot's diffusion policy / Diffusion Policy's Push-T sampler; "
        "0 = every frame)",
    )
    parser.add_argument("--batch-size", type=int, default=DEFAULT_BATCH_SIZE, help="anchors per batch")
    parser.add_argument(
        "--output-dir",
        type=Path,
        default=Path("outputs/pam_audit"),
        help="where audit.json and audit.png are written",
    )
    return parser


def resolve_root(repo_id: str | None, root: str | None) -> Path:
    """--dataset.root, else $HF_LEROBOT_HOME/<repo_id> (LeRobot's default); must exist."""
    if root is None and repo_id is None:
        raise SystemExit(
            "error: pass --dataset.root=/path/to/dataset (or --dataset.repo_id of a dataset in $HF_LEROBOT_HOME)."
        )
    if root is None:
        home = (
            os.environ.get("HF_LEROBOT_HOME")
            or Path(os.environ.get("HF_HOME", "~/.cache/huggingface")) / "lerobot"
        )
        path = Path(home).expanduser() / repo_id
    else:
        path = Path(root).expanduser()
    if not path.is_dir():
        raise SystemExit(
            f"error: dataset root {path} does not exist. Pass --dataset.root=<folder holding meta/ and data/> of a local "
            "LeRobotDataset (for Push-T, build one first with `lerobot-pam-port-pusht`)."
        )
    return path


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    root = resolve_root(args.repo_id, args.root)
    try:
        table = ConfigurationTable.from_dataset(
            root, args.state_key, exclude=args.exclude, training_episodes=args.episodes
        )
        result = audit_capacity(
            table,
            args.num_control_points,
            args.num_phase_samples,
            args.parameterization,
            args.drop_n_last_frames,
            args.batch_size,
            progress=True,
        )
    except (FileNotFoundError, KeyError, ValueError) as error:
        raise SystemExit(f"error: {error.args[0] if error.args else error}") from error
    result = {"dataset_root": str(root), "repo_id": args.repo_id, "state_key": args.state_key, **result}
    args.output_dir.mkdir(parents=True, exist_ok=True)
    (args.output_dir / "audit.json").write_text(json.dumps(result, indent=2))
    plot_audit(
        result,
        args.output_dir / "audit.png",
        title=f"{args.repo_id or root.name}: δ_step = {result['delta_step']:.4g}",
    )
    print(
        f"{result['num_anchors']} anchors in {result['num_episodes']} episodes, sketch dims {result['sketch_dims']}, "
        f"delta_step = {result['delta_step']:.6g}"
    )
    print(format_table(result))
    recommended = result["recommended_num_control_points"]
    print(
        f"recommended M = {recommended} (smallest M with E_rec(M) < delta_step)"
        if recommended is not None
        else "no candidate reaches E_rec(M) < delta_step; try larger M"
    )
    print(f"wrote {args.output_dir / 'audit.json'} and {args.output_dir / 'audit.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
