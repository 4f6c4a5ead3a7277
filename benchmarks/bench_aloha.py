"""Bimanual benchmark, CPU protocol: PAM vs the action-only switch on gym_aloha TransferCube.

Stages (each one skipped when its output exists, so rerunning the same command resumes):
  1. data: `lerobot-pam-record-aloha` records --episodes scripted demonstrations (IK expert,
     seeds 0.., 50 fps, top camera at --image-size); only successful episodes are kept.
  2. audit: the sketch capacity audit (Appendix A.3) on that data; M = --num-control-points,
     or the audit's recommendation when not given.
  3. train: `lerobot-train --policy.type=pam` once per arm (pam, action_only =
     `--policy.use_sketch=false`): same data, backbone, optimizer, steps, batch and seed; the
     arms run side by side, --threads torch threads each. An interrupted run resumes from its
     last checkpoint.
  4. eval: the final checkpoint of each arm, `lerobot-eval --env.type=aloha
     --env.task=AlohaTransferCube-v0` (through `python -m lerobot_pam.aloha.eval`: lerobot-eval's
     main, with gym_aloha not rendering two cameras nobody reads and a diverged simulation
     counted as a failed episode instead of killing the run) on --eval-episodes episodes with
     env seeds --eval-seed.. (the seed sets the cube pose), 400 steps (8 s) at most each.
Results go to --results (benchmarks/results/aloha.json) after every stage; `--report` prints
the table.

    nohup .venv/bin/python benchmarks/bench_aloha.py > bench_runs/aloha.log 2>&1 &   # the real run
    .venv/bin/python benchmarks/bench_aloha.py --report
    .venv/bin/python benchmarks/bench_aloha.py --smoke                               # ~10 min check
"""

from __future__ import annotations

import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from harness import (
    checkpoint_dir,
    load_results,
    make_parser,
    markdown_table,
    run_logged,
    say,
    stage_counts,
    update_results,
)
from harness.aloha import STAGES as TASK_STAGES
from harness.aloha import ensure_audit, ensure_recording
from harness.aloha_report import plot_stages, shown, wall_minutes

STAGES = TASK_STAGES["transfer_cube"]  # gym_aloha TransferCube's reward stages

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ARMS: dict[str, list[str]] = {"pam": [], "action_only": ["--policy.use_sketch=false"]}
REPO_ID = "local/aloha_transfer_cube_bench"


# ----------------------------------------------------------------------------- stages


def ensure_data(args) -> dict:
    """The TransferCube demonstrations (env seeds 0..) with the top camera at --image-size."""
    root = args.work_dir / "data"
    wanted = {"episodes": args.episodes, "image_size": list(args.image_size), "fps": 50}
    cmd = [
        str(BIN / "lerobot-pam-record-aloha"),
        f"--repo-id={REPO_ID}",
        f"--root={root}",
        f"--num-episodes={args.episodes}",
        "--task=transfer_cube",
        "--seed=0",
        "--cameras=top",
        f"--image-size={args.image_size[0]}x{args.image_size[1]}",
        "--overwrite",
    ]
    message = f"recording {args.episodes} TransferCube demonstrations to {root}"
    return ensure_recording(root, wanted, cmd, message, args.work_dir / "record.log", threads=2)


def policy_flags(args, num_control_points: int) -> list[str]:
    h, w = args.image_size
    return [
        "--policy.type=pam",
        "--policy.device=cpu",
        f"--policy.resize_shape=[{h},{w}]",
        f"--policy.crop_shape=[{args.crop[0]},{args.crop[1]}]",
        f"--policy.num_control_points={num_control_points}",
        f"--policy.n_layers={args.layers}",
        f"--policy.dim_model={args.dim}",
        f"--policy.n_heads={args.heads}",
        f"--policy.num_inference_steps={args.inference_steps}",
        f"--policy.scheduler_warmup_steps={args.warmup}",
    ]


def train(arm: str, args, num_control_points: int) -> Path:
    run_dir = args.work_dir / arm
    final = checkpoint_dir(run_dir, args.steps) / "pretrained_model"
    if final.exists():
        return final
    last = run_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if last.exists():
        say(f"{arm}: resuming training from {last.parent.parent.resolve().name}")
        cmd = [str(BIN / "lerobot-train"), f"--config_path={last}", "--resume=true", "--policy.device=cpu"]
    else:
        say(f"{arm}: training {args.steps} steps")
        cmd = [
            str(BIN / "lerobot-train"),
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={args.work_dir / 'data'}",
            *policy_flags(args, num_control_points),
            *ARMS[arm],
            f"--steps={args.steps}",
            f"--batch_size={args.batch_size}",
            f"--save_freq={args.save_freq}",
            "--env_eval_freq=0",
            f"--log_freq={max(1, min(100, args.steps // 10))}",
            "--num_workers=0",
            f"--seed={args.seed}",
            f"--output_dir={run_dir}",
            "--wandb.enable=false",
        ]
    run_logged(cmd, args.work_dir / f"{arm}.train.log", args.threads)
    return final


def evaluate(arm: str, checkpoint: Path, args) -> dict:
    out = args.work_dir / "eval" / arm
    info_path = out / "eval_info.json"
    if not info_path.exists():
        say(f"{arm}: evaluating {args.eval_episodes} episodes")
        cmd = [
            sys.executable,
            "-m",
            "lerobot_pam.aloha.eval",
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--env.type=aloha",
            "--env.task=AlohaTransferCube-v0",
            f"--env.episode_length={args.episode_length}",
            f"--eval.n_episodes={args.eval_episodes}",
            f"--eval.batch_size={args.eval_batch}",
            "--eval.use_async_envs=false",
            f"--seed={args.eval_seed}",
            f"--output_dir={out}",
        ]
        run_logged(cmd, args.work_dir / f"{arm}.eval.log", args.threads)
    info = json.loads(info_path.read_text())
    overall = info["overall"]
    metrics = info["per_task"][0]["metrics"]
    return {
        "pc_success": overall["pc_success"],
        "avg_max_reward": overall["avg_max_reward"],
        "n_episodes": overall["n_episodes"],
        "successes": [bool(s) for s in metrics["successes"]],
        "max_rewards": metrics["max_rewards"],
        "eval_s": round(overall.get("eval_s", 0.0), 1),
    }


def run_arm(arm: str, args, num_control_points: int) -> dict:
    previous = load_results(args.results).get("arms", {}).get(arm, {})
    wall = dict(previous.get("wall_s", {}))  # seconds per stage, summed over the invocations that ran it
    start = time.time()
    checkpoint = train(arm, args, num_control_points)
    trained = time.time()
    if trained - start > 5:
        wall["train"] = wall.get("train", 0) + round(trained - start)
    result = evaluate(arm, checkpoint, args)
    if time.time() - trained > 5:
        wall["eval"] = wall.get("eval", 0) + round(time.time() - trained)
    result["wall_s"] = wall
    update_results(args.results, arms={arm: result})
    say(
        f"{arm}: {result['pc_success']:.1f}% success ({sum(result['successes'])}/{result['n_episodes']}), "
        f"avg max reward {result['avg_max_reward']:.2f}"
    )
    return result


# ----------------------------------------------------------------------------- report


def report(path: Path) -> None:
    results = load_results(path)
    if not results:
        raise SystemExit(f"No results at {path} yet.")
    protocol = results.get("protocol", {})
    print(json.dumps(protocol, indent=2))
    arms = results.get("arms", {})
    header = [
        "arm",
        "success",
        "episodes",
        "avg max reward (0-4)",
        "episodes per furthest stage 0/1/2/3/4",
        "train wall",
        "eval wall",
    ]
    print()
    print(
        "\n".join(
            markdown_table(
                header,
                "lrrrlrr",
                [
                    [
                        arm,
                        f"{result['pc_success']:.1f}%",
                        result["n_episodes"],
                        f"{result['avg_max_reward']:.2f}",
                        "/".join(map(str, stage_counts(result["max_rewards"]))),
                        wall_minutes(result, "train"),
                        wall_minutes(result, "eval"),
                    ]
                    for arm, result in arms.items()
                ],
            )
        )
    )
    if arms:
        figure = path.with_name(path.stem + "_stages.png")
        plot_stages(arms, STAGES, "TransferCube: furthest stage reached per evaluation episode", figure)
        print(f"\nfigure: {shown(figure)}")


def protocol(args, num_control_points: int, data: dict) -> dict:
    h, w = args.image_size
    return {
        "task": "gym_aloha AlohaTransferCube-v0 (standard env, 50 Hz, top camera 480x640 -> resize)",
        "data": f"{data['episodes']} scripted IK-expert episodes (seeds {data['seeds'][0]}..{data['seeds'][-1]}, "
        f"{data['tried']} tried), 50 fps, top camera stored at {h}x{w}",
        "policy": f"PAM-DP {args.layers} layers x {args.dim}, {args.heads} heads; resize {h}x{w}, crop "
        f"{args.crop[0]}x{args.crop[1]}; M = {num_control_points}; DDIM K={args.inference_steps}",
        "train": f"{args.steps} steps, batch {args.batch_size}, lr 1e-4 cosine, warmup {args.warmup}, seed {args.seed}",
        "cpu_budget": f"{args.threads} torch thread(s) per arm, arms side by side, on a 2-core shared CPU VM",
        "eval": f"{args.eval_episodes} episodes, env seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}, "
        f"episode_length {args.episode_length}; success = the env's reward 4 (left gripper holds the cube "
        "off the table) at any step",
        "date": time.strftime("%Y-%m-%d"),
    }


def parse_size(text: str) -> tuple[int, int]:
    height, width = (int(v) for v in text.lower().split("x"))
    return height, width


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--work-dir", type=Path, default=REPO / "bench_runs" / "aloha")
    parser.add_argument(
        "--results",
        type=Path,
        default=None,
        help="default benchmarks/results/aloha.json (aloha_smoke.json with --smoke)",
    )
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--image-size", type=parse_size, default=(96, 128))
    parser.add_argument("--crop", type=parse_size, default=(88, 116))
    parser.add_argument(
        "--num-control-points", type=int, default=None, help="default: the audit's recommendation"
    )
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--dim", type=int, default=128)
    parser.add_argument("--heads", type=int, default=4)
    parser.add_argument("--inference-steps", type=int, default=16)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument(
        "--save-freq",
        type=int,
        default=1000,
        help="checkpoint every N steps (~175 MB each); resume granularity",
    )
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--eval-batch", type=int, default=10)
    parser.add_argument("--eval-seed", type=int, default=100000)
    parser.add_argument("--episode-length", type=int, default=400)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per arm")
    parser.add_argument("--arms", default="pam,action_only")
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="tiny budget: 2 episodes, 4 steps, 2 eval episodes of 20 steps, in bench_runs/aloha_smoke",
    )
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    if args.smoke:
        args.work_dir = REPO / "bench_runs" / "aloha_smoke"
        args.episodes, args.steps, args.save_freq, args.warmup = 2, 4, 2, 1
        args.layers, args.dim, args.heads, args.inference_steps, args.batch_size = 2, 64, 2, 4, 4
        args.eval_episodes, args.eval_batch, args.episode_length = 2, 2, 20
    if args.results is None:
        args.results = REPO / "benchmarks" / "results" / ("aloha_smoke.json" if args.smoke else "aloha.json")
    if args.report:
        return report(args.results)
    arms = args.arms.split(",")
    unknown = [arm for arm in arms if arm not in ARMS]
    if unknown:
        raise SystemExit(f"Unknown arms {unknown}; choose from {list(ARMS)}.")
    args.work_dir.mkdir(parents=True, exist_ok=True)
    start = time.time()
    data = ensure_data(args)
    audit = ensure_audit(
        args.work_dir / "data",
        args.work_dir / "audit",
        "sketch capacity audit",
        args.work_dir / "audit.log",
        2,
    )
    num_control_points = args.num_control_points or audit["recommended_num_control_points"] or 12
    update_results(
        args.results,
        protocol=protocol(args, num_control_points, data),
        audit={
            "delta_step": audit["delta_step"],
            "recommended": audit["recommended_num_control_points"],
            "rows": {
                str(r["num_control_points"]): round(r["normalized_error"], 4) for r in audit["candidates"]
            },
        },
    )
    with ThreadPoolExecutor(max_workers=len(arms)) as pool:
        futures = {arm: pool.submit(run_arm, arm, args, num_control_points) for arm in arms}
        for future in futures.values():
            future.result()
    update_results(args.results, wall_s_last_invocation=round(time.time() - start))
    report(args.results)


if __name__ == "__main__":
    main()
