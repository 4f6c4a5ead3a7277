"""Training on more than one process (issue 37): samples/s of 1 process x T threads against P processes
x T/P threads (`accelerate launch --multi_gpu` with --policy.device=cpu: torchrun, gloo) at the same
global batch, and what each rank computes
before its first step.

Throughput cells run `lerobot-pam-train` (4 x 128 PAM, fp32, --num_workers=0) as a subprocess on the
full keypoint Push-T port, with --log_freq=1; a step costs data_s + updt_s, which under accelerate
LeRobot reduces to the slowest rank's. The first --warmup-steps are dropped and medians reported;
samples/s = global batch / step. Start-up is the process wall time minus the training steps (no
checkpoint is written): interpreter and imports, dataset, statistics, policy, DDP set-up.

Statistics cell: what every rank fits at start-up, on a synthetic table of --frames configurations
(random walks, --episode-length frames each, --dims dims): the configuration table and PAM's sketch
statistics over every training anchor (PamSketchTargetStep.fit_statistics), one torch thread.

    python benchmarks/bench_multiprocess.py                          # ~6 min on a quiet 2-core VM
    python benchmarks/bench_multiprocess.py --steps 3 --warmup-steps 1 --frames 20000 --output /tmp/mp.json \
        --repo-id lerobot_pam/pusht_embedded_keypoints --data-root src/lerobot_pam/datasets/embedded/pusht_keypoints  # smoke
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import make_parser, markdown_table, write_json
from harness.pusht import DATA_ROOT, ensure_pusht
from harness.runs import BIN, REPO

LOG_LINE = re.compile(r"step:\s*[\d.]+[KMB]?\s.*?updt_s:\s*(?P<updt>[\d.]+)\s+data_s:\s*(?P<data>[\d.]+)")


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def train_flags(args, batch_size: int, output_dir: Path) -> list[str]:
    return [
        f"--dataset.repo_id={args.repo_id}",
        f"--dataset.root={args.data_root}",
        "--policy.type=pam",
        f"--policy.n_layers={args.layers}",
        f"--policy.dim_model={args.dim}",
        f"--policy.n_heads={args.heads}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--steps={args.warmup_steps + args.steps}",
        f"--batch_size={batch_size}",
        "--log_freq=1",
        "--save_checkpoint=false",
        "--env_eval_freq=0",
        "--num_workers=0",
        f"--seed={args.seed}",
        f"--output_dir={output_dir}",
        "--wandb.enable=false",
    ]


def command(processes: int) -> list[str]:
    """lerobot-pam-train, under accelerate on the CPU (gloo) when `processes` > 1."""
    if processes == 1:
        return [str(BIN / "lerobot-pam-train")]
    return [
        str(BIN / "accelerate"),
        "launch",
        "--multi_gpu",  # torchrun's launcher; --cpu would start one process unless MPI is set up
        f"--num_processes={processes}",
        "--num_machines=1",
        "--mixed_precision=no",
        "--dynamo_backend=no",
        f"--main_process_port={free_port()}",
        "-m",
        "lerobot_pam.train",
    ]


def run_cell(args, processes: int, threads: int, workdir: Path) -> dict:
    """One training run of `processes` x `threads` at the global batch --batch: its step times and start-up."""
    if args.batch % processes:
        raise SystemExit(f"--batch {args.batch} does not split over {processes} processes.")
    name = f"p{processes}_t{threads}"
    output_dir = workdir / name
    shutil.rmtree(output_dir, ignore_errors=True)
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "WANDB_MODE": "disabled",
        "HF_HUB_OFFLINE": "1",
        "PYTHONWARNINGS": "ignore",
    }
    cmd = [*command(processes), *train_flags(args, args.batch // processes, output_dir)]
    start = time.perf_counter()
    result = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    log = result.stdout + result.stderr
    (workdir / f"{name}.log").write_text(log)
    steps = [float(m["data"]) + float(m["updt"]) for m in LOG_LINE.finditer(log)]
    if result.returncode != 0 or len(steps) != args.warmup_steps + args.steps:
        raise SystemExit(
            f"{name}: exit {result.returncode}, {len(steps)} step lines; log {workdir / name}.log"
        )
    step_s = statistics.median(steps[args.warmup_steps :])
    return {
        "processes": processes,
        "threads_per_process": threads,
        "batch_per_process": args.batch // processes,
        "median_step_s": step_s,
        "samples_per_s": args.batch / step_s,
        "startup_s": wall - sum(steps),
        "wall_s": wall,
    }


def statistics_cost(args) -> dict:
    """Seconds one rank spends on the configuration table and the sketch statistics, one thread."""
    import numpy as np
    import torch

    from lerobot_pam.joint_paths import ConfigurationTable
    from lerobot_pam.processor_pam import PamSketchTargetStep

    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    episodes = args.frames // args.episode_length
    steps = rng.normal(size=(episodes, args.episode_length, args.dims)).cumsum(axis=1)  # random walks
    episode_index = np.repeat(np.arange(episodes), args.episode_length)
    start = time.perf_counter()
    table = ConfigurationTable.from_arrays(steps.reshape(-1, args.dims), episode_index)
    table_s = time.perf_counter() - start
    step = PamSketchTargetStep(drop_n_last_frames=7)
    step._table = table  # what configuration_table() reads from parquet in a training run
    start = time.perf_counter()
    step.fit_statistics()
    return {
        "frames": episodes * args.episode_length,
        "episodes": episodes,
        "dims": args.dims,
        "table_s": table_s,
        "fit_s": time.perf_counter() - start,
    }


def build_parser():
    p = make_parser(__doc__)
    p.add_argument("--data-root", type=Path, default=DATA_ROOT, help="default: the full keypoint port")
    p.add_argument("--repo-id", default="local/pusht_keypoints")
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--dim", type=int, default=128)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--batch", type=int, default=256, help="global batch (split over the processes)")
    p.add_argument("--cores", type=int, default=os.cpu_count() or 2, help="threads x processes of every cell")
    p.add_argument("--processes", type=int, default=2, help="processes of the multi-process cell")
    p.add_argument("--steps", type=int, default=20, help="timed steps per cell")
    p.add_argument("--warmup-steps", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=1_000_000, help="frames of the statistics cell")
    p.add_argument("--episode-length", type=int, default=250)
    p.add_argument("--dims", type=int, default=2, help="sketch dims of the statistics cell (Push-T: 2)")
    p.add_argument("--workdir", type=Path, default=None)
    p.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "multiprocess.json")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.data_root == DATA_ROOT:
        ensure_pusht(args.data_root)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="pam_multiprocess_"))
    workdir.mkdir(parents=True, exist_ok=True)
    cells = [
        run_cell(args, 1, args.cores, workdir),
        run_cell(args, args.processes, max(1, args.cores // args.processes), workdir),
    ]
    stats = statistics_cost(args)
    write_json(args.output, {"cpu_count": os.cpu_count(), "cells": cells, "statistics": stats})
    rows = [
        [
            f"{c['processes']} x {c['threads_per_process']}",
            str(c["batch_per_process"]),
            f"{c['median_step_s'] * 1e3:.0f}",
            f"{c['samples_per_s']:.0f}",
            f"{c['startup_s']:.1f}",
        ]
        for c in cells
    ]
    header = ["processes x threads", "batch / process", "step ms", "samples/s", "start-up s"]
    print("\n".join(markdown_table(header, "lrrrr", rows)))
    print(
        f"statistics at {stats['frames']:,} frames ({stats['dims']} dims): table {stats['table_s']:.1f} s, "
        f"fit {stats['fit_s']:.1f} s (one thread, per rank)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
