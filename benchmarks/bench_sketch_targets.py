"""Sketch-target throughput on Push-T-shaped data, one CPU core.

One "target" is one anchor's sketch: ConfigurationTable.remaining_paths (padded gather of the
remaining configuration path) + BatchedSketchFitter (resample onto N phase samples and fit M
control points), i.e. exactly the work the training preprocessor does per sample. Anchors are
drawn at random from the training-sampler anchors (drop_n_last_frames = 7) of the real Push-T
configurations (agent xy of pusht_cchi_v7_replay.zarr) when the zarr is present, else from a
synthetic random-walk table with Push-T's episode lengths.

    python benchmarks/bench_sketch_targets.py --output benchmarks/results/sketch_targets.json
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from harness import make_parser, markdown_table, write_json

from lerobot_pam.joint_paths import ConfigurationTable, training_anchors
from lerobot_pam.sketch import BatchedSketchFitter

DEFAULT_ZARR = Path(__file__).resolve().parents[2] / "shared" / "data" / "pusht_cchi_v7_replay.zarr"
TARGET_PER_SECOND = 50_000


def load_table(zarr_path: Path) -> tuple[ConfigurationTable, str]:
    """Push-T agent-xy configurations (25650, 2) in 206 episodes, or a synthetic stand-in."""
    if zarr_path.exists():
        import zarr

        root = zarr.open(str(zarr_path), mode="r")
        states = np.asarray(root["data/state"][:, :2], dtype=np.float64)  # (F, 2) agent xy, pixels
        ends = np.asarray(root["meta/episode_ends"][:])  # (E,)
        source = f"Push-T zarr {zarr_path.name}"
    else:
        rng = np.random.default_rng(0)
        ends = np.cumsum(rng.integers(49, 247, size=206))
        states = 256 + np.cumsum(rng.normal(scale=8.0, size=(int(ends[-1]), 2)), axis=0)
        source = "synthetic random walk (Push-T episode lengths)"
    episode = np.repeat(np.arange(len(ends)), np.diff(np.r_[0, ends]))
    return ConfigurationTable.from_arrays(states, episode), source


def time_batches(table, fitter, batches: list[np.ndarray]) -> tuple[list[float], list[float], float]:
    """Per-batch wall seconds for (remaining_paths + fit) and for remaining_paths alone, and the
    thread CPU seconds of the whole loop (insensitive to other processes competing for the core)."""
    total, gather = [], []
    cpu_start = time.thread_time()
    for frames in batches:
        start = time.perf_counter()
        paths, lengths = table.remaining_paths(frames)  # (B, L, 2), (B,)
        middle = time.perf_counter()
        fitter(paths, lengths, eps=table.eps)  # (B, M, 2)
        end = time.perf_counter()
        total.append(end - start)
        gather.append(middle - start)
    return total, gather, time.thread_time() - cpu_start


def machine_info() -> dict:
    """nproc, CPU model, versions."""
    model = ""
    try:
        model = next(
            line.split(":", 1)[1].strip()
            for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines()
            if line.startswith("Model name")
        )
    except (OSError, StopIteration):
        model = platform.processor()
    nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    return {
        "nproc": nproc,
        "cpu_model": model,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "torch_threads": torch.get_num_threads(),
    }


def run(args) -> dict:
    torch.set_num_threads(1)
    table, source = load_table(Path(args.zarr_path))
    anchors = training_anchors(table, 7)
    fitter = BatchedSketchFitter(args.num_control_points, args.num_phase_samples)
    rng = np.random.default_rng(args.seed)
    draw = lambda: [rng.choice(anchors, size=args.batch_size) for _ in range(args.batches_per_repeat)]  # noqa: E731
    time_batches(table, fitter, draw())  # warm-up
    repeat_medians, repeat_cpu, all_batches, all_gather = [], [], [], []
    for _ in range(args.repeats):
        total, gather, cpu = time_batches(table, fitter, draw())
        repeat_medians.append(statistics.median(total))
        repeat_cpu.append(cpu / len(total))
        all_batches += total
        all_gather += gather
    batch_s = statistics.median(repeat_medians)
    cpu_batch_s = statistics.median(repeat_cpu)
    return {
        "source": source,
        "num_frames": len(table),
        "num_anchors": int(len(anchors)),
        "batch_size": args.batch_size,
        "num_control_points": args.num_control_points,
        "num_phase_samples": args.num_phase_samples,
        "repeats": args.repeats,
        "batches_per_repeat": args.batches_per_repeat,
        "median_batch_ms": 1e3 * batch_s,
        "p90_batch_ms": 1e3 * float(np.percentile(all_batches, 90)),
        "median_remaining_paths_ms": 1e3 * statistics.median(all_gather),
        "targets_per_second": args.batch_size / batch_s,
        "median_cpu_batch_ms": 1e3 * cpu_batch_s,
        "targets_per_cpu_second": args.batch_size / cpu_batch_s,
        "load_average_1min": os.getloadavg()[0],
        "target_per_second": TARGET_PER_SECOND,
        "meets_target": args.batch_size / batch_s >= TARGET_PER_SECOND,
        "machine": machine_info(),
    }


def markdown(result: dict) -> str:
    r = result
    header = [
        "batch",
        "M",
        "N",
        "median ms / batch (wall)",
        "p90 ms / batch",
        "of which remaining_paths",
        "targets / s (wall, 1 thread)",
        "targets / CPU-s",
        "target",
    ]
    return "\n".join(
        markdown_table(
            header,
            "r" * len(header),
            [
                [
                    r["batch_size"],
                    r["num_control_points"],
                    r["num_phase_samples"],
                    f"{r['median_batch_ms']:.3f}",
                    f"{r['p90_batch_ms']:.3f}",
                    f"{r['median_remaining_paths_ms']:.3f}",
                    f"{r['targets_per_second']:,.0f}",
                    f"{r['targets_per_cpu_second']:,.0f}",
                    f">= {r['target_per_second']:,} ({'met' if r['meets_target'] else 'NOT met'})",
                ]
            ],
        )
    )


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--zarr-path", default=str(DEFAULT_ZARR))
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--num-control-points", type=int, default=12)
    parser.add_argument("--num-phase-samples", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--batches-per-repeat", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/sketch_targets.json"))
    args = parser.parse_args()
    result = run(args)
    print(
        f"{result['source']}: {result['num_anchors']} anchors; {result['machine']}; "
        f"1-min load average {result['load_average_1min']:.2f}"
    )
    print(markdown(result))
    write_json(args.output, result)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
