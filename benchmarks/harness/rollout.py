"""PAM on the simulated Push-T robot: a small image checkpoint to drive it, and `lerobot-rollout` runs."""

from __future__ import annotations

import json
import time
from pathlib import Path

from .runs import BIN, REPO, run_logged

PIXELS_ROOT = REPO / "src" / "lerobot_pam" / "datasets" / "embedded" / "pusht_pixels"


def image_checkpoint(layers: int, width: int, work: Path, log: Path) -> Path:
    """A PAM image checkpoint of the given size (one training step on the embedded data)."""
    out = work / f"ckpt_{layers}x{width}"
    path = out / "checkpoints" / "000001" / "pretrained_model"
    if not path.exists():
        run_logged(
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


def rollout_command(ckpt: Path, mode: str, steps: int, args, summary: Path, duration: float) -> list[str]:
    """`lerobot-rollout` of `ckpt` on the simulated Push-T robot for `duration` s (0: until Ctrl-C) at --fps,
    sync or rtc (--rtc-execution-horizon, --rtc-queue-threshold), K = `steps`, the robot's summary to
    `summary`."""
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
        f"--duration={duration:g}",
        f"--robot.summary_path={summary}",
        f"--policy.num_inference_steps={steps}",
    ]
    if mode == "rtc":
        cmd += [
            f"--inference.rtc.execution_horizon={args.rtc_execution_horizon}",
            f"--inference.queue_threshold={args.rtc_queue_threshold}",
        ]
    return cmd


def rollout(ckpt: Path, mode: str, steps: int, args, summary: Path, log: Path) -> dict:
    """`lerobot-rollout` of `ckpt` on the simulated Push-T robot for --duration s at --fps, sync or rtc, K =
    `steps`; its achieved rate and action count (from the robot's `summary` file) and wall time."""
    summary.unlink(missing_ok=True)
    cmd = rollout_command(ckpt, mode, steps, args, summary, args.duration)
    start = time.perf_counter()
    run_logged(cmd, log, threads=args.threads)
    data = json.loads(summary.read_text())
    return {
        "achieved_hz": data["achieved_hz"],
        "actions": data["actions"],
        "wall_s": time.perf_counter() - start,
        "command": " ".join(cmd),
    }
