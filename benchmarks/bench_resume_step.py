"""Does a resumed run's step cost what the first process's steps cost? And does glibc's allocator explain it?

`lerobot-pam-train --budget_minutes` times the first steps in one process and resumes the rest in another.
On the AVX2 EPYC the resumed part's steps of the keypoint hour recipe ran 15-40% slower than the first
part's (two runs), with 3x the page faults a step. This measures it directly, for each allocator setting:

  1. **fresh**: the hour recipe (batch 256, fp32 here) from scratch to --steps, a checkpoint halfway;
  2. **resumed**: a new process resumes the halfway checkpoint (``--resume=true``) to --steps.

Each process's steps after its first log interval (the compile) are timed from LeRobot's own log lines
(``updt_s + data_s``, every --log-freq steps), and its minor page faults and system time come from
getrusage. Settings: glibc's default malloc, and ``GLIBC_TUNABLES`` fixing the mmap threshold at 32 MB
and the trim threshold at 1 GB (freed tensors stay in the heap instead of going back to the kernel
and being faulted in, zeroed, on the next step).

    .venv/bin/python benchmarks/bench_resume_step.py     # -> benchmarks/results/resume_step.json
"""

from __future__ import annotations

import os
import resource
import shutil
import statistics
from pathlib import Path

from harness.cli import make_parser
from harness.pusht import ensure_pusht
from harness.results import write_json
from harness.runs import BIN, REPO, checkpoint_dir, run_logged, say
from harness.train_log import INTERVAL

from lerobot_pam.precision import cpu_name

RECIPE = REPO / "src" / "lerobot_pam" / "recipes" / "pusht_keypoints_cpu_hour.json"
TUNED = "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824"
SETTINGS = {"default": None, "tuned": TUNED}


def steady_step_s(log: Path) -> float:
    """Mean of the log's intervals after its first (which holds the compile): seconds per step."""
    per_step = [float(u) + float(d) for u, d in INTERVAL.findall(log.read_text(errors="replace"))]
    if len(per_step) < 2:
        raise SystemExit(f"{log} holds fewer than two step lines")
    return statistics.fmean(per_step[1:])


def timed(cmd: list[str], log: Path, threads: int, tunables: str | None) -> dict:
    """Run `cmd`; its steady step, minor faults and user/system seconds (getrusage of the child)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    saved = os.environ.pop("GLIBC_TUNABLES", None)
    if tunables:
        os.environ["GLIBC_TUNABLES"] = tunables
    try:
        wall_s = run_logged(cmd, log, threads)
    finally:
        os.environ.pop("GLIBC_TUNABLES", None)
        if saved is not None:
            os.environ["GLIBC_TUNABLES"] = saved
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {
        "step_s": round(steady_step_s(log), 4),
        "minor_faults": after.ru_minflt - before.ru_minflt,
        "user_s": round(after.ru_utime - before.ru_utime, 1),
        "system_s": round(after.ru_stime - before.ru_stime, 1),
        "wall_s": round(wall_s, 1),
    }


def measure(setting: str, args) -> dict:
    out = args.work_dir / setting
    if out.exists():
        shutil.rmtree(out)
    half = args.steps // 2
    common = ["--policy.use_amp=auto", f"--log_freq={args.log_freq}"]
    fresh = [
        str(BIN / "lerobot-pam-train"),
        f"--config_path={RECIPE}",
        *common,
        f"--steps={args.steps}",
        f"--save_freq={half}",
        f"--output_dir={out}",
    ]
    say(f"{setting}: fresh, {args.steps} steps")
    first = timed(fresh, args.work_dir / f"{setting}_fresh.log", args.threads, SETTINGS[setting])
    config = checkpoint_dir(out, half) / "pretrained_model" / "train_config.json"
    resumed = [
        str(BIN / "lerobot-pam-train"),
        f"--config_path={config}",
        "--resume=true",
        f"--output_dir={out}",
    ]
    say(f"{setting}: resumed from step {half}")
    second = timed(resumed, args.work_dir / f"{setting}_resumed.log", args.threads, SETTINGS[setting])
    return {
        "fresh": first,
        "resumed": second,
        "resumed_over_fresh": round(second["step_s"] / first["step_s"], 3),
    }


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--log-freq", type=int, default=25)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--work-dir", type=Path, default=REPO / "bench_runs" / "resume_step")
    parser.add_argument("--results", type=Path, default=REPO / "benchmarks" / "results" / "resume_step.json")
    args = parser.parse_args()
    args.work_dir.mkdir(parents=True, exist_ok=True)
    ensure_pusht(REPO / "data" / "pusht_keypoints")
    rows = {setting: measure(setting, args) for setting in SETTINGS}
    write_json(
        args.results,
        {
            "cpu": cpu_name(),
            "threads": args.threads,
            "steps": args.steps,
            "recipe": str(RECIPE.relative_to(REPO)),
            "tunables": TUNED,
            "rows": rows,
        },
    )
    for setting, row in rows.items():
        print(
            f"{setting}: fresh {row['fresh']['step_s']:.3f} s/step ({row['fresh']['minor_faults']:,} faults, "
            f"{row['fresh']['system_s']} s sys), resumed {row['resumed']['step_s']:.3f} s/step "
            f"({row['resumed']['minor_faults']:,} faults, {row['resumed']['system_s']} s sys): "
            f"x{row['resumed_over_fresh']}"
        )


if __name__ == "__main__":
    main()
