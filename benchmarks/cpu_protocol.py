"""Task benchmark, CPU protocol: PAM vs the action-only switch on full keypoints Push-T.

Same backbone, data, optimizer, steps, batch and seed for every arm; only the arm's switches
differ. Each run trains with `lerobot-train` and every saved checkpoint is evaluated with
`lerobot-eval` on 50 episodes with env seeds 100000..100049 (Diffusion Policy's test seeds),
recording `avg_max_reward` (the paper's coverage) and `pc_success`. Resumable: rerun the same
command and it continues where it stopped (training resumes from the last checkpoint,
evaluated checkpoints are skipped). Runs go two at a time, one thread each, so both arms of a
seed share the machine's noise.

    python benchmarks/cpu_protocol.py                       # the protocol (background: nohup ... &)
    python benchmarks/cpu_protocol.py --report              # table + learning-curve plot from results

Arms: pam, action_only, and the Table 5 ablations auxiliary_only, time_indexed, bidirectional,
shared_time, zero_lead (zero_lead reuses the pam checkpoints and evaluates them at lead 0).
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from harness import ARM_COLORS, load_results, make_parser, markdown_table, run_logged, write_json
from harness.pusht import OBS_TYPE, ensure_pusht
from harness.results import RESULTS_LOCK
from harness.runs import BIN, REPO, checkpoint_dir, resume_command

ARMS: dict[str, list[str]] = {
    "pam": [],
    "action_only": ["--policy.use_sketch=false"],
    "auxiliary_only": ["--policy.attention=auxiliary_only"],
    "time_indexed": ["--policy.sketch_parameterization=time"],
    "bidirectional": ["--policy.attention=bidirectional"],
    "shared_time": ["--policy.shared_time_training=true"],
}
EVAL_ONLY_ARMS = {"zero_lead": ("pam", ["--policy.sketch_lead=0.0"])}


def backbone_flags(args) -> list[str]:
    return [
        f"--policy.n_layers={args.layers}",
        f"--policy.dim_model={args.dim}",
        f"--policy.n_heads={args.heads}",
        "--policy.num_inference_steps=16",
        "--policy.sampler=ddim",
        "--policy.device=cpu",
        f"--policy.scheduler_warmup_steps={args.warmup}",
    ]


def train(arm: str, seed: int, args, run_dir: Path) -> None:
    final = checkpoint_dir(run_dir, args.steps)
    if final.exists():
        return
    cmd = resume_command(run_dir, str(BIN / "lerobot-train")) or [
        str(BIN / "lerobot-train"),
        "--dataset.repo_id=local/pusht_keypoints",
        f"--dataset.root={args.data_root}",
        "--policy.type=pam",
        *backbone_flags(args),
        *ARMS[arm],
        f"--steps={args.steps}",
        f"--batch_size={args.batch_size}",
        f"--save_freq={args.save_freq}",
        "--env_eval_freq=0",
        "--log_freq=100",
        "--num_workers=0",
        f"--seed={seed}",
        f"--output_dir={run_dir}",
        "--wandb.enable=false",
    ]
    run_logged(cmd, run_dir.parent / f"{run_dir.name}.log", args.threads)


def evaluate(checkpoint: Path, out: Path, extra: list[str], args, log: Path) -> dict:
    info_path = out / "eval_info.json"
    if not info_path.exists():
        cmd = [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--env.type=pusht",
            f"--env.obs_type={OBS_TYPE}",
            f"--eval.n_episodes={args.eval_episodes}",
            f"--eval.batch_size={args.eval_batch}",
            "--eval.use_async_envs=false",
            f"--seed={args.eval_seed}",
            f"--output_dir={out}",
            *extra,
        ]
        run_logged(cmd, log, args.threads)
    overall = json.loads(info_path.read_text())["overall"]
    return {
        "avg_max_reward": overall["avg_max_reward"],
        "pc_success": overall["pc_success"],
        "n": overall["n_episodes"],
    }


def run_one(arm: str, seed: int, args) -> dict:
    source_arm, extra = EVAL_ONLY_ARMS.get(arm, (arm, []))
    run_dir = args.out / f"{source_arm}_seed{seed}"
    train(source_arm, seed, args, run_dir)
    curve = {}
    for step in range(args.save_freq, args.steps + 1, args.save_freq):
        checkpoint = checkpoint_dir(run_dir, step) / "pretrained_model"
        eval_dir = args.out / "evals" / f"{arm}_seed{seed}" / f"{step:06d}"
        curve[step] = evaluate(checkpoint, eval_dir, extra, args, args.out / f"{arm}_seed{seed}.eval.log")
        save_result(args, arm, seed, curve)
    return curve


def save_result(args, arm: str, seed: int, curve: dict) -> None:
    with RESULTS_LOCK:
        results = load_results(args.results)
        results.setdefault("protocol", protocol(args))
        results.setdefault("runs", {}).setdefault(arm, {})[str(seed)] = {str(k): v for k, v in curve.items()}
        write_json(args.results, results)


def protocol(args) -> dict:
    return {
        "data": "Push-T keypoints, all 206 episodes (ported from pusht_cchi_v7_replay.zarr)",
        "backbone": f"{args.layers} layers x {args.dim}, {args.heads} heads",
        "batch_size": args.batch_size,
        "steps": args.steps,
        "save_freq": args.save_freq,
        "warmup": args.warmup,
        "sampler": "DDIM K=16, lead 1/8",
        "eval": f"{args.eval_episodes} episodes, env seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}",
        "threads_per_run": args.threads,
        "machine": "2-core CPU VM (shared)",
        "date": time.strftime("%Y-%m-%d"),
    }


MAIN_ARMS = ARM_COLORS  # the main arms, in the colours every figure gives them


def late_mean(curve: dict, from_step: int) -> float:
    """Mean coverage over the checkpoints at or after `from_step` (a steadier figure than the last one)."""
    values = [v["avg_max_reward"] for s, v in curve.items() if int(s) >= from_step]
    return sum(values) / len(values)


def report(args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = json.loads(args.results.read_text())
    steps = list(range(args.save_freq, args.steps + 1, args.save_freq))
    late = steps[len(steps) // 2] if len(steps) > 1 else steps[0]

    def cell(curve: dict, step: int) -> str:
        return (
            f"{curve[str(step)]['avg_max_reward']:.3f} ({curve[str(step)]['pc_success']:.0f}%)"
            if str(step) in curve
            else "-"
        )

    header = ["arm", "seed", *(f"step {s}" for s in steps), f"mean from step {late}"]
    print(
        "\n".join(
            markdown_table(
                header,
                "ll" + "r" * (len(steps) + 1),
                [
                    [arm, seed, *(cell(curve, s) for s in steps), f"{late_mean(curve, late):.3f}"]
                    for arm, seeds in results["runs"].items()
                    for seed, curve in sorted(seeds.items())
                ],
            )
        )
    )
    curves_png = args.results.with_name(args.results.stem + "_curve.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    for arm, color in MAIN_ARMS.items():
        seeds = results["runs"].get(arm, {})
        for seed, curve in sorted(seeds.items()):
            ax.plot(
                [int(s) for s in curve],
                [v["avg_max_reward"] for v in curve.values()],
                color=color,
                alpha=0.35,
                lw=1,
                marker=".",
                label=f"{arm} seed {seed}",
            )
        complete = [c for c in seeds.values() if all(str(s) in c for s in steps)]
        if len(complete) > 1:
            mean = [sum(c[str(s)]["avg_max_reward"] for c in complete) / len(complete) for s in steps]
            ax.plot(
                steps, mean, color=color, lw=2.5, marker="o", label=f"{arm} mean of {len(complete)} seeds"
            )
    ax.set_xlabel("training step")
    ax.set_ylabel("coverage (avg max reward, 50 episodes)")
    ax.set_title("Push-T keypoints, CPU protocol")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(curves_png, dpi=120)
    print(f"\nplot: {curves_png}")
    ablation_png = args.results.with_name(args.results.stem + "_ablations.png")
    rows = [
        (f"{arm} seed {seed}", late_mean(curve, late), MAIN_ARMS.get(arm, "tab:gray"))
        for arm, seeds in results["runs"].items()
        for seed, curve in sorted(seeds.items())
        if all(str(s) in curve for s in steps)
    ]
    if len(rows) > 2:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.barh([r[0] for r in rows][::-1], [r[1] for r in rows][::-1], color=[r[2] for r in rows][::-1])
        ax.set_xlabel(f"coverage, mean of checkpoints from step {late} (50 episodes each)")
        ax.set_title("Table 5 ablations, CPU protocol (one bar per training seed)")
        ax.grid(alpha=0.3, axis="x")
        fig.tight_layout()
        fig.savefig(ablation_png, dpi=120)
        print(f"plot: {ablation_png}")


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--arms", default="pam,action_only")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--dim", type=int, default=128)
    parser.add_argument("--heads", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--save-freq", type=int, default=500)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--eval-batch", type=int, default=10)
    parser.add_argument("--eval-seed", type=int, default=100000)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--parallel", type=int, default=2, help="runs at a time")
    parser.add_argument("--data-root", type=Path, default=REPO / "bench_runs" / "data" / "pusht_keypoints")
    parser.add_argument("--out", type=Path, default=REPO / "bench_runs" / "cpu_protocol")
    parser.add_argument("--results", type=Path, default=REPO / "benchmarks" / "results" / "cpu_protocol.json")
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    if args.report:
        return report(args)
    args.out.mkdir(parents=True, exist_ok=True)
    ensure_pusht(args.data_root)
    jobs = [(arm, int(seed)) for seed in args.seeds.split(",") for arm in args.arms.split(",")]
    unknown = [arm for arm, _ in jobs if arm not in ARMS and arm not in EVAL_ONLY_ARMS]
    if unknown:
        raise SystemExit(f"Unknown arms {unknown}; choose from {list(ARMS) + list(EVAL_ONLY_ARMS)}.")
    with ThreadPoolExecutor(max_workers=args.parallel) as pool:
        for (arm, seed), future in zip(jobs, [pool.submit(run_one, arm, seed, args) for arm, seed in jobs]):
            curve = future.result()
            print(
                f"{arm} seed {seed}: "
                + ", ".join(f"{s}: {v['avg_max_reward']:.3f}" for s, v in curve.items()),
                flush=True,
            )
    report(args)


if __name__ == "__main__":
    main()
