"""`lerobot-pam-demo`: the whole path on a fresh machine, from the embedded Push-T data.

1. `lerobot-pam-train --policy.type=pam` (`lerobot-train` with PAM's in-memory reader) on the
   embedded keypoints demonstrations (a small PAM, a few minutes on the CPU),
2. `lerobot-eval --policy.path=<checkpoint>` in gym_pusht,
3. a video of one rollout with the predicted sketch (orange) and action chunk (blue) drawn on,
4. the same evaluation and video for the converged PAM that ships with the package
   (`lerobot_pam.checkpoints`, trained for 150 epochs on the 90 training demonstrations of
   the full Push-T data), so a new user also sees a policy that works,
5. and, in a clone of the repository, for the image PAM shipped under
   `benchmarks/checkpoints/pusht_image/pam` (trained from the 96 x 96 camera of all 206
   demonstrations on two CPU cores): a policy that sees what a real robot's camera sees.

Each stage is LeRobot's own CLI run as a subprocess, exactly as a user would type it; the
commands are printed so they can be rerun by hand.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, PIXELS, embedded_dataset_root

BIN = Path(sys.executable).parent
EVAL_SEED = 100000  # first env seed of every evaluation (the benchmarks' test seeds)
IMAGE_CHECKPOINT = Path(__file__).resolve().parents[2] / "benchmarks" / "checkpoints" / "pusht_image" / "pam"


def _run(cmd: list[str]) -> None:
    print("\n$ " + shlex.join(cmd), flush=True)
    started = time.perf_counter()
    subprocess.run(cmd, check=True)
    print(f"  ({time.perf_counter() - started:.0f} s)", flush=True)


def train_command(output_dir: Path, steps: int, batch_size: int, seed: int) -> list[str]:
    return [
        str(BIN / "lerobot-pam-train"),
        f"--dataset.repo_id={EMBEDDED_REPO_IDS[KEYPOINTS]}",
        f"--dataset.root={embedded_dataset_root(KEYPOINTS)}",
        "--policy.type=pam",
        "--policy.device=cpu",
        "--policy.n_layers=4",
        "--policy.dim_model=128",
        "--policy.scheduler_warmup_steps=100",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        "--env_eval_freq=0",
        "--log_freq=100",
        "--num_workers=0",
        f"--seed={seed}",
        f"--output_dir={output_dir}",
        "--wandb.enable=false",
    ]


def eval_command(checkpoint: Path, output_dir: Path, episodes: int, obs_type: str = KEYPOINTS) -> list[str]:
    from lerobot_pam.precision import fp32_where_bf16_is_emulated

    return [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=pusht",
        f"--env.obs_type={obs_type}",
        f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={min(episodes, 5)}",
        "--eval.use_async_envs=false",
        f"--seed={EVAL_SEED}",
        f"--output_dir={output_dir}",
        *fp32_where_bf16_is_emulated(),  # the packaged PAM was trained in bf16 on AMX
    ]


def run_shipped(checkpoint: Path, output_dir: Path, name: str, episodes: int, obs_type: str = KEYPOINTS):
    """lerobot-eval and a sketch video (of its best episode's env seed) for a shipped PAM."""
    from lerobot_pam.viz import record_pusht_rollout

    eval_dir = output_dir / f"{name}_eval"
    _run(eval_command(checkpoint, eval_dir, episodes, obs_type))
    info = json.loads((eval_dir / "eval_info.json").read_text())
    seed, coverage = best_episode_seed(info, EVAL_SEED)
    video = record_pusht_rollout(
        checkpoint, output_dir / f"{name}_pam_sketch_rollout.mp4", obs_type, seed=seed
    )
    return checkpoint, info["overall"], seed, coverage, video


def print_shipped(title: str, checkpoint: Path, overall: dict, seed: int, coverage: float, video) -> None:
    print(f"\n{title}")
    print(f"checkpoint      {checkpoint}")
    print(
        f"lerobot-eval    coverage (avg_max_reward) {overall['avg_max_reward']:.3f}, success {overall['pc_success']:.0f}% "
        f"over {overall['n_episodes']} episodes"
    )
    print(
        f"sketch video    {video.video_path}: env seed {seed} (the best of those episodes, coverage {coverage:.3f}); "
        f"this rollout reached {video.max_reward:.3f}{', success' if video.success else ''}"
    )


def best_episode_seed(eval_info: dict, first_seed: int) -> tuple[int, float]:
    """The env seed (and coverage) of the best episode of a lerobot-eval run seeded from `first_seed`."""
    (task,) = eval_info["per_task"]
    rewards = task["metrics"]["max_rewards"]
    best = max(range(len(rewards)), key=rewards.__getitem__)
    return first_seed + best, float(rewards[best])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lerobot-pam-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/pam_demo"))
    parser.add_argument("--steps", type=int, default=600, help="training steps (about 75 s on 2 CPU cores)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument(
        "--converged",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also evaluate the shipped converged PAM and draw its sketch video",
    )
    parser.add_argument(
        "--image",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also evaluate the shipped image PAM (in a clone of the repository) and draw its sketch video",
    )
    args = parser.parse_args(argv)
    if args.output_dir.exists() and any(args.output_dir.iterdir()):
        parser.error(f"{args.output_dir} is not empty; pass --output-dir to a new folder or delete it.")

    train_dir, eval_dir = args.output_dir / "train", args.output_dir / "eval"
    checkpoint = train_dir / "checkpoints" / f"{args.steps:06d}" / "pretrained_model"
    _run(train_command(train_dir, args.steps, args.batch_size, args.seed))
    _run(eval_command(checkpoint, eval_dir, args.eval_episodes))
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]

    from lerobot_pam.viz import record_pusht_rollout

    video = record_pusht_rollout(
        checkpoint, args.output_dir / "pam_sketch_rollout.mp4", KEYPOINTS, seed=EVAL_SEED
    )
    converged = image = None
    if args.converged:
        from lerobot_pam.checkpoints import shipped_checkpoint

        converged = run_shipped(shipped_checkpoint(), args.output_dir, "converged", args.eval_episodes)
    if args.image and IMAGE_CHECKPOINT.is_dir():
        image = run_shipped(IMAGE_CHECKPOINT, args.output_dir, "image", args.eval_episodes, PIXELS)
    print("\n== PAM demo ==")
    print(f"checkpoint      {checkpoint}")
    print(
        f"lerobot-eval    coverage (avg_max_reward) {overall['avg_max_reward']:.3f}, success {overall['pc_success']:.0f}% "
        f"over {overall['n_episodes']} episodes"
    )
    print(f"sketch video    {video.video_path} ({video.steps} steps, {video.replans} replans)")
    print(
        "Trained on 4 embedded demonstrations for a few minutes: expect low coverage; the full recipe is in README."
    )
    if converged is not None:
        print_shipped("converged PAM (keypoints, shipped with the package)", *converged)
    if image is not None:
        print_shipped("image PAM (from the 96 x 96 camera, shipped in benchmarks/checkpoints)", *image)
    elif args.image:
        print(f"\nimage PAM       not run: {IMAGE_CHECKPOINT} is there only in a clone of the repository.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
