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

import os
import sys
import time
from pathlib import Path

from harness import make_parser, parse_sizes, write_json
from harness.rollout import image_checkpoint, rollout

from lerobot_pam.sampler import lead_offset

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RESULTS = REPO / "benchmarks" / "results" / "rollout_rate.json"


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
        ckpt = image_checkpoint(layers, width, args.work_dir, log)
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
