"""End-to-end training throughput: lerobot-train vs lerobot-pam-train vs the model-only step.

Each cell runs one training CLI as a subprocess on the full keypoint Push-T port -- 4 x 128 PAM,
one torch thread (OMP_NUM_THREADS=1), --num_workers=0 -- at a batch size and precision (fp32, or
bf16 via --policy.use_amp=true, which lerobot-train turns into Accelerate's CPU bf16 autocast),
with --log_freq=1 so every step's log line carries that step's own `data_s` (next batch +
preprocessor) and `updt_s` (forward, backward, clip, AdamW, scheduler, EMA). A step costs
data_s + updt_s, the figure lerobot-train's own smp/s is derived from; the first --warmup-steps
are dropped and medians are reported. The model-only step of bench_precision.py (same
model, optimizer and preprocessed batches in memory, no data cost) is measured in the same run,
so `end_to_end / model_only` shows what the data path costs (target for lerobot-pam-train:
within 1.15x). Cells run one after another, never two at once.

Why --num_workers=0: lerobot-train's default is 4 workers (prefetch 4, persistent). On a 2-core
machine 4 reader processes compete with the training process for the cores, so a 1-thread
measurement of the training loop is no longer 1-thread; pass --num-workers 4 to measure that
setting too (its data_s then only shows waiting for the workers).

    python benchmarks/bench_training_throughput.py                 # full: ~15 min on a quiet 2-core VM
    python benchmarks/bench_training_throughput.py --steps 4 --warmup-steps 2 --batch-sizes 64 \
        --output /tmp/tp.json                                      # smoke
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import make_parser, markdown_table, parse_ints, parse_list, write_json
from harness.model_step import environment, load_meta, model_step_times
from harness.pusht import DATA_ROOT, ensure_pusht
from harness.runs import BIN, REPO

CLIS = {"lerobot-train": "lerobot.scripts.lerobot_train", "lerobot-pam-train": "lerobot_pam.train"}
LOG_LINE = re.compile(
    r"step:\s*(?P<step>[\d.]+[KMB]?)\s.*?updt_s:\s*(?P<updt>[\d.]+)\s+data_s:\s*(?P<data>[\d.]+)"
)


def cli_command(name: str) -> tuple[list[str], str]:
    """The CLI's console script, or `python -m` its module when the script is not installed yet."""
    script = BIN / name
    if script.exists():
        return [str(script)], str(script)
    return [sys.executable, "-m", CLIS[name]], f"python -m {CLIS[name]} ({name} not installed in {BIN})"


def train_flags(args, batch_size: int, precision: str, output_dir: Path) -> list[str]:
    return [
        "--dataset.repo_id=local/pusht_keypoints",
        f"--dataset.root={args.data_root}",
        "--policy.type=pam",
        f"--policy.n_layers={args.layers}",
        f"--policy.dim_model={args.dim}",
        f"--policy.n_heads={args.heads}",
        "--policy.num_inference_steps=16",
        "--policy.sampler=ddim",
        "--policy.device=cpu",
        f"--policy.scheduler_warmup_steps={args.warmup}",
        f"--policy.use_amp={'true' if precision == 'bf16' else 'false'}",
        "--policy.push_to_hub=false",
        f"--steps={args.warmup_steps + args.steps}",
        f"--batch_size={batch_size}",
        "--log_freq=1",
        "--save_checkpoint=false",
        "--env_eval_freq=0",
        f"--num_workers={args.num_workers}",
        f"--seed={args.seed}",
        f"--output_dir={output_dir}",
        "--wandb.enable=false",
    ]


def parse_steps(log: str) -> list[tuple[float, float]]:
    """(data_s, updt_s) of every logged step, in order."""
    return [(float(m["data"]), float(m["updt"])) for m in LOG_LINE.finditer(log)]


def run_cell(args, cli: str, batch_size: int, precision: str, workdir: Path) -> dict:
    command, how = cli_command(cli)
    output_dir = workdir / f"{cli}_b{batch_size}_{precision}"
    shutil.rmtree(output_dir, ignore_errors=True)
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(args.threads),
        "MKL_NUM_THREADS": str(args.threads),
        "WANDB_MODE": "disabled",
        "HF_HUB_OFFLINE": "1",
        "PYTHONWARNINGS": "ignore",
    }
    start = time.perf_counter()
    result = subprocess.run(
        [*command, *train_flags(args, batch_size, precision, output_dir)],
        capture_output=True,
        text=True,
        env=env,
    )
    wall = time.perf_counter() - start
    log = result.stdout + result.stderr
    (workdir / f"{output_dir.name}.log").write_text(log)
    if result.returncode != 0:
        raise SystemExit(
            f"{how} failed (batch {batch_size}, {precision}); log: {workdir / (output_dir.name + '.log')}\n"
            f"{log[-3000:]}"
        )
    steps = parse_steps(log)
    if len(steps) != args.warmup_steps + args.steps:
        raise SystemExit(
            f"Parsed {len(steps)} step log lines from {how}, expected {args.warmup_steps + args.steps}: "
            f"the log format may have changed (see {workdir / (output_dir.name + '.log')})."
        )
    timed = steps[args.warmup_steps :]
    data = [d for d, _ in timed]
    update = [u for _, u in timed]
    total = [d + u for d, u in timed]
    step_s = statistics.median(total)
    return {
        "cli": how,
        "steps_timed": len(timed),
        "median_step_s": step_s,
        "steps_per_s": 1.0 / step_s,
        "median_data_s": statistics.median(data),
        "median_updt_s": statistics.median(update),
        "process_wall_s": wall,
    }


def model_only(args, batch_size: int) -> dict:
    meta = load_meta(args.data_root)
    return model_step_times(meta, args.data_root, args, batch_size, args.precisions, args.model_steps)


def table(results: dict, args) -> str:
    header = ["batch", "precision", "model-only ms"]
    for cli in args.clis:
        header += [f"{cli} ms (data + updt)", f"{cli} steps/s", f"{cli} / model"]
    rows = []
    for size in args.batch_sizes:
        for precision in args.precisions:
            cell = results[f"batch_{size}"][precision]
            model_ms = cell["model_only"]["median_s"] * 1e3
            row = [str(size), precision, f"{model_ms:.0f}"]
            for cli in args.clis:
                e2e = cell[cli]
                row += [
                    f"{e2e['median_step_s'] * 1e3:.0f} ({e2e['median_data_s'] * 1e3:.0f} + {e2e['median_updt_s'] * 1e3:.0f})",
                    f"{e2e['steps_per_s']:.2f}",
                    f"{e2e['ratio_to_model_only']:.2f}x",
                ]
            rows.append(row)
    return "\n".join(markdown_table(header, "rlr" + "rrr" * len(args.clis), rows))


def build_parser() -> argparse.ArgumentParser:
    p = make_parser(__doc__)
    p.add_argument("--data-root", type=Path, default=DATA_ROOT)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--dim", type=int, default=128)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--threads", type=int, default=1, help="OMP/torch threads of every run")
    p.add_argument(
        "--num-workers", type=int, default=0, help="lerobot-train --num_workers (its default is 4)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--warmup", type=int, default=50, help="LR scheduler warm-up steps (--policy.scheduler_warmup_steps)"
    )
    p.add_argument(
        "--total-steps", type=int, default=2000, help="cosine schedule length of the model-only step"
    )
    p.add_argument("--batch-sizes", type=parse_ints, default=[64, 256])
    p.add_argument("--precisions", type=parse_list, default=["fp32", "bf16"])
    p.add_argument("--clis", type=parse_list, default=list(CLIS))
    p.add_argument("--steps", type=int, default=60, help="timed steps per cell")
    p.add_argument("--warmup-steps", type=int, default=10, help="steps dropped at the start of each cell")
    p.add_argument("--model-steps", type=int, default=30, help="timed model-only steps per precision")
    p.add_argument("--time-warmup", type=int, default=3, help="model-only warm-up steps")
    p.add_argument(
        "--time-batches", type=int, default=4, help="distinct batches cycled by the model-only step"
    )
    p.add_argument("--workdir", type=Path, default=None, help="run folders and logs (default: a temp dir)")
    p.add_argument(
        "--output", type=Path, default=REPO / "benchmarks" / "results" / "training_throughput.json"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    unknown = [c for c in args.clis if c not in CLIS]
    if unknown:
        raise SystemExit(f"Unknown CLI(s) {unknown}: choose from {list(CLIS)}.")
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import torch
    from tqdm import tqdm

    torch.set_num_threads(args.threads)
    ensure_pusht(args.data_root)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="pam_throughput_"))
    workdir.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    cells = [(s, p, c) for s in args.batch_sizes for p in args.precisions for c in args.clis]
    start = time.perf_counter()
    for size, precision, cli in tqdm(cells, desc="CLI cells"):
        if f"batch_{size}" not in results:  # the model-only step right before this batch size's CLI runs
            results[f"batch_{size}"] = {p: {"model_only": r} for p, r in model_only(args, size).items()}
        cell = run_cell(args, cli, size, precision, workdir)
        model_s = results[f"batch_{size}"][precision]["model_only"]["median_s"]
        cell["ratio_to_model_only"] = cell["median_step_s"] / model_s
        cell["updt_over_model_only"] = (
            cell["median_updt_s"] / model_s
        )  # same work: ~1.0 unless the machine's load moved
        results[f"batch_{size}"][precision][cli] = cell
        tqdm.write(
            f"batch {size} {precision} {cli}: {cell['median_step_s'] * 1e3:.0f} ms/step "
            f"(data {cell['median_data_s'] * 1e3:.0f} + updt {cell['median_updt_s'] * 1e3:.0f}), "
            f"{cell['ratio_to_model_only']:.2f}x model-only"
        )
    out = {
        "environment": environment(args),
        "args": {k: str(v) for k, v in vars(args).items()},
        "method": "median over timed steps of data_s + updt_s from lerobot-train's per-step log lines (--log_freq=1)",
        "results": results,
        "wall_s": time.perf_counter() - start,
        "logs": str(workdir),
    }
    write_json(args.output, out)
    print(table(results, args))
    print(f"\nwrote {args.output}; logs in {workdir} ({out['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
