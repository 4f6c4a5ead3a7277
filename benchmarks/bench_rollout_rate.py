"""The real `lerobot-rollout` on the simulated Push-T robot: the control rate it achieves with PAM.

For each backbone size (--sizes) this trains a PAM image checkpoint for one step on the embedded
Push-T images (timing does not depend on the weights; Push-T images are what lerobot-rollout can
deliver), then runs

    lerobot-rollout --strategy.type=base --inference.type={sync,rtc} --policy.path=<ckpt> \
        --robot.type=pusht_sim --fps=10 --duration=<s> --robot.summary_path=<json>

as a subprocess, exactly as a user would, and reads the rate the robot itself measured from its
`send_action` timestamps (`achieved_hz` in the summary the robot writes on disconnect). The loop
holds 10 Hz when the achieved rate is at least --hold-fraction of the target. The policy runs at
PAM's defaults otherwise: K = 16 DDIM steps, lead 1/8 (NFE 18), 8 actions per replan.

    python benchmarks/bench_rollout_rate.py                     # 8x256 and 4x128, sync + rtc, ~5 min
    python benchmarks/bench_rollout_rate.py --sizes 4x128 --modes sync --duration 60
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from harness import make_parser, parse_sizes, write_json

from lerobot_pam.sampler import lead_offset

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RESULTS = REPO / "benchmarks" / "results" / "rollout_rate.json"
PIXELS_ROOT = REPO / "src" / "lerobot_pam" / "datasets" / "embedded" / "pusht_pixels"


def run(cmd: list[str], log: Path, threads: int) -> None:
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "WANDB_MODE": "disabled",
        "HF_HUB_OFFLINE": "1",
        "PYTHONWARNINGS": "ignore",
    }
    with log.open("a") as handle:
        handle.write(f"\n$ {' '.join(cmd)}\n")
        handle.flush()
        done = subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    if done.returncode != 0:
        raise SystemExit(f"{cmd[0]} failed (exit {done.returncode}); see {log}")


def checkpoint(layers: int, width: int, work: Path, log: Path) -> Path:
    """A PAM image checkpoint of the given size (one training step on the embedded data)."""
    out = work / f"ckpt_{layers}x{width}"
    path = out / "checkpoints" / "000001" / "pretrained_model"
    if not path.exists():
        run(
            [
                str(BIN / "lerobot-train"),
                "--dataset.repo_id=lerobot_pam/pusht_embedded_pixels",
                f"--dataset.root={PIXELS_ROOT}",
                "--policy.type=pam",
                "--policy.device=cpu",
                "--policy.push_to_hub=false",
                f"--policy.n_layers={layers}",
                f"--policy.dim_model={width}",
                "--steps=1",
                "--batch_size=2",
                "--save_freq=1",
                "--env_eval_freq=0",
                "--num_workers=0",
                f"--output_dir={out}",
                "--wandb.enable=false",
            ],
            log,
            threads=2,
        )
    return path


def rollout(ckpt: Path, mode: str, steps: int, args, summary: Path, log: Path) -> dict:
    summary.unlink(missing_ok=True)
    cmd = [
        str(BIN / "lerobot-rollout"),
        "--strategy.type=base",
        f"--inference.type={mode}",
        f"--policy.path={ckpt}",
        "--policy.device=cpu",
        "--robot.type=pusht_sim",
        f"--fps={args.fps:g}",
        "--play_sounds=false",
        '--rename_map={"observation.images.top": "observation.image"}',
        "--return_to_initial_position=false",
        f"--duration={args.duration:g}",
        f"--robot.summary_path={summary}",
        f"--policy.num_inference_steps={steps}",
    ]
    if mode == "rtc":
        cmd += [
            f"--inference.rtc.execution_horizon={args.rtc_execution_horizon}",
            f"--inference.queue_threshold={args.rtc_queue_threshold}",
        ]
    start = time.perf_counter()
    run(cmd, log, threads=args.threads)
    data = json.loads(summary.read_text())
    return {
        "achieved_hz": data["achieved_hz"],
        "actions": data["actions"],
        "wall_s": time.perf_counter() - start,
        "command": " ".join(cmd),
    }


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--sizes", default="8x256,4x128", help="LAYERSxWIDTH,...")
    parser.add_argument("--modes", default="sync,rtc")
    parser.add_argument("--inference-steps", default="16", help="K values to run, e.g. 16,8 (lead stays 1/8)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of rollout per row")
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS for lerobot-rollout")
    parser.add_argument("--rtc-queue-threshold", type=int, default=8)
    parser.add_argument("--rtc-execution-horizon", type=int, default=8)
    parser.add_argument(
        "--hold-fraction", type=float, default=0.98, help="'holds the rate' = achieved >= this x fps"
    )
    parser.add_argument("--work-dir", type=Path, default=REPO / "bench_runs" / "rollout_rate")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    sizes = parse_sizes(args.sizes)
    args.work_dir.mkdir(parents=True, exist_ok=True)
    log = args.work_dir / "log.txt"
    load = os.getloadavg()[0]
    rows = []
    for layers, width in sizes:
        ckpt = checkpoint(layers, width, args.work_dir, log)
        for steps in (int(k) for k in args.inference_steps.split(",")):
            for mode in args.modes.split(","):
                summary = args.work_dir / f"summary_{layers}x{width}_k{steps}_{mode}.json"
                row = {
                    "size": f"{layers}x{width}",
                    "mode": mode,
                    "num_inference_steps": steps,
                    "nfe": steps + lead_offset(0.125, steps),
                    **rollout(ckpt, mode, steps, args, summary, log),
                }
                row["holds_rate"] = row["achieved_hz"] >= args.hold_fraction * args.fps
                rows.append(row)
                print(
                    f"{row['size']:>7} K={steps:<3} {mode:>4}: {row['achieved_hz']:.2f} Hz achieved of {args.fps:g} "
                    f"({row['actions']} actions){'  holds' if row['holds_rate'] else ''}",
                    flush=True,
                )
    result = {
        "command": "python benchmarks/bench_rollout_rate.py " + " ".join(sys.argv[1:]),
        "rows": rows,
        "threads": args.threads,
        "duration_s": args.duration,
        "rtc_queue_threshold": args.rtc_queue_threshold,
        "load_average_1min_at_start": load,
        "load_average_1min_at_end": os.getloadavg()[0],
        "machine": f"{os.cpu_count()}-vCPU VM",
        "date": time.strftime("%Y-%m-%d"),
    }
    write_json(args.output, result)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
