"""Bimanual benchmark with object state (issue #13): PAM vs the action-only switch on gym_aloha.

The policy observes the 14 joint positions and the object poses (``--env.type=aloha_state``,
no camera), so the comparison isolates what the sketch adds at CPU cost. The sketch covers the
12 arm joints; both grippers are excluded by name and stay in the action stream.

Stages (each skipped when its output exists, so rerunning the same command resumes):
  1. data: per control rate k (``--repeats``), `lerobot-pam-record-aloha --obs-type state
     --subsample k` records --episodes scripted demonstrations (IK expert, seeds 0..; every k-th
     command sent, spread over k physics steps with --interpolation, as the eval env does; only
     successful episodes kept).
  2. audit: `lerobot-pam-audit` on each recording; M = --num-control-points, else the audit's
     recommendation (else 12).
  3. pilot (sizes the budget and picks k): for each budget of --pilot-budgets in turn, train the
     action-only arm at every k for that many steps and evaluate it on --pilot-episodes episodes
     with env seeds --pilot-seed.. (disjoint from the final evaluation's seeds). The first
     budget where some k reaches --target success is chosen, with the k that scored best there
     (ties: the higher control rate). If no budget reaches it, the largest budget and its best
     k are used, and the report says so. --repeat and --steps skip the pilot.
  4. train: both arms (pam, action_only = `--policy.use_sketch=false`) on the chosen data, same
     backbone, optimizer, budget, batch and seed, side by side (--threads torch threads each);
     --checkpoints evenly spaced checkpoints (>= 5, the learning curve). Interrupted runs resume
     from their last checkpoint.
  5. eval: `lerobot-eval --env.type=aloha_state --env.task=<task> --env.action_repeat=k
     --env.action_interpolation=<interpolation>` (its videos of the first 10 episodes at 240x320
     without shadows, the cheap render) on the
     final checkpoint, --eval-episodes episodes with env seeds --eval-seed.. (100000..100049),
     and on every earlier checkpoint with the first --curve-episodes of those seeds.
Results go to --results (benchmarks/results/aloha_state_<task>.json) after every stage;
`--report` prints the table (success with a 95% Wilson interval, episodes per furthest reward
stage) and writes the stage histogram and learning curves next to the results.

    nohup .venv/bin/python benchmarks/bench_aloha_state.py > bench_runs/aloha_state.log 2>&1 &   # the real run
    .venv/bin/python benchmarks/bench_aloha_state.py --report
    .venv/bin/python benchmarks/bench_aloha_state.py --ship      # final checkpoints -> benchmarks/checkpoints/
    .venv/bin/python benchmarks/bench_aloha_state.py --smoke --work-dir /tmp/aloha_state_smoke     # minutes
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from harness import (
    as_typed,
    checkpoint_steps,
    load_results,
    make_parser,
    markdown_table,
    run_logged,
    say,
    stage_counts,
    update_results,
    wilson,
)
from harness.aloha import GYM_TASKS, PAPER, STAGES
from harness.runs import resume_command
from harness.ship import export_checkpoint
from harness.train_log import train_seconds

from lerobot_pam.precision import cpu_name, native_bf16

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ARMS: dict[str, list[str]] = {"pam": [], "action_only": ["--policy.use_sketch=false"]}

# ----------------------------------------------------------------------------- data and audit


def heldout_root(args, repeat: int) -> Path:
    return args.work_dir / f"heldout_k{repeat}"


def data_root(args, repeat: int) -> Path:
    return args.work_dir / f"data_k{repeat}"


def repo_id(args, repeat: int) -> str:
    return f"local/aloha_state_{args.task}_k{repeat}"


def ensure_data(args, repeat: int, heldout: bool = False) -> dict:
    """The training demonstrations (env seeds 0..), or with `heldout` the sketch error's (--heldout-seed..)."""
    root = heldout_root(args, repeat) if heldout else data_root(args, repeat)
    episodes, seed = (args.heldout_episodes, args.heldout_seed) if heldout else (args.episodes, 0)
    summary_path = root / "pam_recording.json"
    if summary_path.exists():
        summary = json.loads(summary_path.read_text())
        wanted = {
            "episodes": episodes,
            "subsample": repeat,
            "obs_type": "state",
            "task": args.task,
            "action_interpolation": args.interpolation,
        }
        if all(summary.get(k) == v for k, v in wanted.items()):
            return summary
        raise SystemExit(f"{root} holds a different recording ({summary}); choose another --work-dir.")
    say(f"recording {episodes} {args.task} demonstrations at {50 // repeat} Hz (k={repeat}) to {root}")
    cmd = [
        str(BIN / "lerobot-pam-record-aloha"),
        "--obs-type=state",
        f"--repo-id={repo_id(args, repeat)}{'_heldout' if heldout else ''}",
        f"--root={root}",
        f"--num-episodes={episodes}",
        f"--task={args.task}",
        f"--seed={seed}",
        f"--subsample={repeat}",
        f"--action-interpolation={args.interpolation}",
        "--overwrite",
    ]
    run_logged(cmd, args.work_dir / f"record_k{repeat}{'_heldout' if heldout else ''}.log", threads=1)
    return json.loads(summary_path.read_text())


def sketch_errors(args, repeat: int) -> dict:
    """One- and best-of-8 sketch error (radians, the 12 arm joints) of every PAM checkpoint on the held-out
    demonstrations, cached per checkpoint under <work-dir>/sketch_error/."""
    import torch
    from harness.sketch_error import sketch_errors_of_run

    ensure_data(args, repeat, heldout=True)
    out = args.work_dir / "sketch_error" / "pam"
    torch.set_num_threads(args.threads)
    say(f"sketch error of every PAM checkpoint on {args.heldout_episodes} held-out demonstrations")
    sketch_errors_of_run(
        args.work_dir / "pam",
        out,
        root=heldout_root(args, repeat),
        repo_id=f"{repo_id(args, repeat)}_heldout",
        episodes=list(range(args.heldout_episodes)),
        stride=args.sketch_stride,
        samples=8,
        lead=None,
    )
    return {str(int(p.stem)): json.loads(p.read_text()) for p in sorted(out.glob("*.json"))}


def ensure_audit(args, repeat: int) -> dict:
    path = args.work_dir / f"audit_k{repeat}" / "audit.json"
    if not path.exists():
        say(f"sketch capacity audit (k={repeat})")
        cmd = [
            str(BIN / "lerobot-pam-audit"),
            f"--dataset.root={data_root(args, repeat)}",
            "--num-control-points=4,6,8,10,12,16,20,24",
            f"--output-dir={path.parent}",
        ]
        run_logged(cmd, args.work_dir / f"audit_k{repeat}.log", threads=1)
    return json.loads(path.read_text())


def control_points(args, audit: dict) -> int:
    return args.num_control_points or audit.get("recommended_num_control_points") or 12


# ----------------------------------------------------------------------------- train and eval


def policy_flags(args, num_control_points: int) -> list[str]:
    return [
        "--policy.type=pam",
        "--policy.device=cpu",
        f"--policy.num_control_points={num_control_points}",
        f"--policy.n_layers={args.layers}",
        f"--policy.dim_model={args.dim}",
        f"--policy.n_heads={args.heads}",
        f"--policy.num_inference_steps={args.inference_steps}",
        f"--policy.scheduler_warmup_steps={args.warmup}",
        f"--policy.optimizer_lr={args.lr}",
        f"--policy.use_amp={str(args.amp).lower()}",
    ]


def train(run_dir: Path, arm: str, args, repeat: int, steps: int, num_control_points: int, log: Path) -> Path:
    final = run_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    if final.exists():
        return final
    cmd = resume_command(run_dir, str(BIN / args.train_cli))
    if cmd is not None:
        say(
            f"{run_dir.name}: resuming training from step {(run_dir / 'checkpoints' / 'last').resolve().name}"
        )
    else:
        if (
            run_dir.exists()
        ):  # interrupted before its first checkpoint: lerobot-train refuses an existing output dir
            shutil.rmtree(run_dir)
        say(f"{run_dir.name}: training {steps} steps")
        cmd = [
            str(BIN / args.train_cli),
            f"--dataset.repo_id={repo_id(args, repeat)}",
            f"--dataset.root={data_root(args, repeat)}",
            *policy_flags(args, num_control_points),
            *ARMS[arm],
            f"--steps={steps}",
            f"--batch_size={args.batch_size}",
            f"--save_freq={max(1, steps // args.checkpoints)}",
            "--env_eval_freq=0",
            f"--log_freq={max(1, min(200, steps // 10))}",
            "--num_workers=0",
            f"--seed={args.seed}",
            f"--output_dir={run_dir}",
            "--wandb.enable=false",
        ]
    run_logged(cmd, log, args.threads)
    return final


def eval_command(
    cli: str, checkpoint: Path | str, out: Path | str, args, repeat: int, episodes: int, seed: int
) -> list[str]:
    return [
        cli,
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=aloha_state",
        f"--env.task={GYM_TASKS[args.task]}",
        f"--env.action_repeat={repeat}",
        f"--env.action_interpolation={args.interpolation}",
        "--env.render_shadows=false",
        "--env.visualization_width=320",
        "--env.visualization_height=240",
        f"--env.episode_length={args.episode_seconds * 50 // repeat}",
        f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={min(args.eval_batch, episodes)}",
        "--eval.use_async_envs=false",
        f"--seed={seed}",
        f"--output_dir={out}",
    ]


def evaluate(checkpoint: Path, out: Path, args, repeat: int, episodes: int, seed: int, log: Path) -> dict:
    """`lerobot-eval` of `checkpoint` into `out` (skipped when `out` already holds this evaluation)."""
    info_path = out / "eval_info.json"
    if info_path.exists():
        cached = len(json.loads(info_path.read_text())["per_task"][0]["metrics"]["successes"])
        if cached != episodes:
            raise SystemExit(
                f"{out} holds an evaluation on {cached} episodes, not {episodes}; move it away to re-evaluate."
            )
    else:
        say(
            f"evaluating {out.relative_to(args.work_dir / 'eval')} on {episodes} episodes (env seeds {seed}..{seed + episodes - 1})"
        )
        run_logged(
            eval_command(str(BIN / "lerobot-eval"), checkpoint, out, args, repeat, episodes, seed),
            log,
            args.threads,
        )
    info = json.loads(info_path.read_text())
    metrics = info["per_task"][0]["metrics"]
    successes = [bool(s) for s in metrics["successes"]]
    low, high = wilson(sum(successes), len(successes))
    return {
        "successes": successes,
        "max_rewards": metrics["max_rewards"],
        "n_episodes": len(successes),
        "pc_success": 100.0 * sum(successes) / len(successes),
        "wilson95": [round(low, 4), round(high, 4)],
        "avg_max_reward": sum(metrics["max_rewards"]) / len(successes),
        "first_seed": seed,
    }


def summary_row(result: dict) -> dict:
    return {
        k: result[k]
        for k in ("pc_success", "wilson95", "avg_max_reward", "n_episodes", "successes", "max_rewards")
    }


# ----------------------------------------------------------------------------- pilot


def pilot(args, audits: dict[int, dict]) -> dict:
    """Train action-only per (budget, k) until some k reaches the target; returns the choice."""
    runs: dict[str, dict] = load_results(args.results).get("pilot", {}).get("runs", {})
    chosen = None
    for budget in args.pilot_budgets:

        def one(repeat: int, budget: int = budget) -> tuple[int, dict]:
            name = f"pilot_k{repeat}_s{budget}"
            checkpoint = train(
                args.work_dir / name,
                "action_only",
                args,
                repeat,
                budget,
                control_points(args, audits[repeat]),
                args.work_dir / f"{name}.train.log",
            )
            result = evaluate(
                checkpoint,
                args.work_dir / "eval" / name,
                args,
                repeat,
                args.pilot_episodes,
                args.pilot_seed,
                args.work_dir / f"{name}.eval.log",
            )
            return repeat, result

        with ThreadPoolExecutor(max_workers=min(args.parallel, len(args.repeats))) as pool:
            scored = dict(pool.map(one, args.repeats))
        for repeat, result in scored.items():
            runs[f"k{repeat}_s{budget}"] = {"repeat": repeat, "steps": budget, **summary_row(result)}
            say(
                f"pilot k={repeat} ({50 // repeat} Hz), {budget} steps: action-only {result['pc_success']:.0f}% success"
            )
        update_results(args.results, pilot={"runs": runs})
        best = max(args.repeats, key=lambda k: (scored[k]["pc_success"], -k))
        chosen = {"repeat": best, "steps": budget, "pc_success": scored[best]["pc_success"]}
        if scored[best]["pc_success"] >= 100 * args.target:
            chosen["reached_target"] = True
            break
        chosen["reached_target"] = False
    chosen["rule"] = (
        f"first budget of {args.pilot_budgets} at which action-only reaches {100 * args.target:.0f}% on "
        f"{args.pilot_episodes} pilot episodes (env seeds {args.pilot_seed}..), at the best k of {args.repeats}"
    )
    update_results(args.results, pilot={"runs": runs, "chosen": chosen})
    return chosen


# ----------------------------------------------------------------------------- final arms


def run_arm(arm: str, args, repeat: int, steps: int, num_control_points: int) -> dict:
    run_dir = args.work_dir / arm
    previous = load_results(args.results).get("arms", {}).get(arm, {})
    wall = dict(previous.get("wall_s", {}))
    start = time.time()
    final = train(run_dir, arm, args, repeat, steps, num_control_points, args.work_dir / f"{arm}.train.log")
    if time.time() - start > 5:
        wall["train"] = wall.get("train", 0) + round(time.time() - start)
    start = time.time()
    result = evaluate(
        final,
        args.work_dir / "eval" / arm / "final",
        args,
        repeat,
        args.eval_episodes,
        args.eval_seed,
        args.work_dir / f"{arm}.eval.log",
    )
    curve = {}
    for step in checkpoint_steps(steps, max(1, steps // args.checkpoints))[:-1]:
        checkpoint = run_dir / "checkpoints" / f"{step:06d}" / "pretrained_model"
        curve[str(step)] = summary_row(
            evaluate(
                checkpoint,
                args.work_dir / "eval" / arm / f"{step:06d}_n{args.curve_episodes}",
                args,
                repeat,
                args.curve_episodes,
                args.eval_seed,
                args.work_dir / f"{arm}.eval.log",
            )
        )
    curve[str(steps)] = summary_row(result)
    train_log = args.work_dir / f"{arm}.train.log"
    for step, seconds in train_seconds(train_log, [int(s) for s in curve]).items():
        curve[str(step)]["train_s"] = seconds
    if args.extra_eval_episodes:  # the final checkpoint on further initial conditions, paired between arms
        extra = evaluate(
            final,
            args.work_dir / "eval" / arm / f"final_seed{args.extra_eval_seed}",
            args,
            repeat,
            args.extra_eval_episodes,
            args.extra_eval_seed,
            args.work_dir / f"{arm}.eval.log",
        )
        result["extra_eval"] = extra
    if time.time() - start > 5:
        wall["eval"] = wall.get("eval", 0) + round(time.time() - start)
    result.update(
        curve=curve,
        wall_s=wall,
        checkpoint=str(final.relative_to(REPO) if final.is_relative_to(REPO) else final),
    )
    if arm == "pam" and args.heldout_episodes:
        result["sketch_error"] = sketch_errors(args, repeat)
    update_results(args.results, arms={arm: result})
    say(
        f"{arm}: {result['pc_success']:.1f}% success ({sum(result['successes'])}/{result['n_episodes']}, 95% "
        f"{100 * result['wilson95'][0]:.0f}-{100 * result['wilson95'][1]:.0f}%), avg max reward {result['avg_max_reward']:.2f}"
    )
    return result


# ----------------------------------------------------------------------------- ship


def start_command(log: Path) -> list[str]:
    """The command that started the run a stage log ends with: its last `$ <cmd>` line (run_logged writes
    one before each run) that is not a `--resume=true`. An earlier start whose run was discarded before its
    first checkpoint (the driver then starts afresh) is not it."""
    commands = [line[2:].split(" ") for line in log.read_text().splitlines() if line.startswith("$ ")]
    starts = [cmd for cmd in commands if "--resume=true" not in cmd]
    if not starts:
        raise SystemExit(f"{log} records no command that starts a run; was the stage run by this driver?")
    return starts[-1]


def ship(args) -> None:
    """Each evaluated arm's final checkpoint, exported (EMA only), with its commands and per-episode results."""
    results = load_results(args.results)
    chosen = results.get("pilot", {}).get("chosen") or {"repeat": args.repeat}
    repeat = chosen["repeat"]
    for arm, result in results.get("arms", {}).items():
        dest = REPO / "benchmarks" / "checkpoints" / f"aloha_state_{args.task}" / f"{arm}_k{repeat}"
        out = f"outputs/eval/aloha_state_{args.task}_{arm}"
        export_checkpoint(
            REPO / result["checkpoint"],
            dest,
            {
                "train_command": as_typed(start_command(args.work_dir / f"{arm}.train.log"), REPO),
                "eval_command": as_typed(
                    eval_command(
                        "lerobot-eval", dest, out, args, repeat, result["n_episodes"], result["first_seed"]
                    ),
                    REPO,
                ),
                "expected": {
                    k: result[k]
                    for k in (
                        "pc_success",
                        "wilson95",
                        "n_episodes",
                        "first_seed",
                        "successes",
                        "max_rewards",
                    )
                },
            },
        )
        say(f"{arm}: shipped to {dest.relative_to(REPO)}")


# ----------------------------------------------------------------------------- report


def plot_report(results: dict, stem: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task, arms = results["protocol"]["task_key"], results["arms"]
    stages = STAGES[task]
    fig, ax = plt.subplots(figsize=(7, 3.4))
    width = 0.8 / max(1, len(arms))
    for i, (arm, result) in enumerate(arms.items()):
        xs = [stage + (i - (len(arms) - 1) / 2) * width for stage in range(len(stages))]
        ax.bar(
            xs,
            stage_counts(result["max_rewards"]),
            width,
            label=f"{arm} ({result['pc_success']:.0f}% success)",
        )
    ax.set_xticks(range(len(stages)), [label.replace(" (", "\n(") for label in stages])
    ax.yaxis.get_major_locator().set_params(integer=True)
    ax.set_ylabel("episodes")
    ax.set_title(f"{GYM_TASKS[task]} (object state): furthest stage per evaluation episode")
    ax.legend()
    fig.tight_layout()
    histogram = stem.with_name(stem.name + "_stages.png")
    fig.savefig(histogram, dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3.6))
    for arm, result in arms.items():
        steps = sorted(int(s) for s in result["curve"])
        rates = [result["curve"][str(s)]["pc_success"] for s in steps]
        low = [100 * result["curve"][str(s)]["wilson95"][0] for s in steps]
        high = [100 * result["curve"][str(s)]["wilson95"][1] for s in steps]
        (line,) = ax.plot(steps, rates, marker="o", label=arm)
        ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("training step")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title("Learning curves (band: 95% Wilson; earlier points on fewer episodes)")
    ax.legend()
    fig.tight_layout()
    curves = stem.with_name(stem.name + "_curve.png")
    fig.savefig(curves, dpi=120)
    plt.close(fig)
    return [histogram, curves]


def report(path: Path) -> None:
    results = load_results(path)
    if not results:
        raise SystemExit(f"No results at {path} yet.")
    print(json.dumps(results.get("protocol", {}), indent=2))
    if "pilot" in results:
        print("\npilot (action-only):", json.dumps(results["pilot"].get("chosen", {})))
        for name, run in results["pilot"].get("runs", {}).items():
            print(f"  {name}: {run['pc_success']:.0f}% of {run['n_episodes']}")
    arms = results.get("arms", {})
    if not arms:
        return
    task = results["protocol"]["task_key"]
    header = [
        "arm",
        "success",
        "95% CI (Wilson)",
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
                "lrrrrlrr",
                [
                    [
                        arm,
                        f"{r['pc_success']:.1f}% ({sum(r['successes'])}/{r['n_episodes']})",
                        f"{100 * r['wilson95'][0]:.1f}-{100 * r['wilson95'][1]:.1f}%",
                        r["n_episodes"],
                        f"{r['avg_max_reward']:.2f}",
                        "/".join(map(str, stage_counts(r["max_rewards"]))),
                        f"{r.get('wall_s', {}).get('train', 0) / 60:.0f} min",
                        f"{r.get('wall_s', {}).get('eval', 0) / 60:.0f} min",
                    ]
                    for arm, r in arms.items()
                ],
            )
        )
    )
    print(f"\nstages: {', '.join(f'{i} = {s}' for i, s in enumerate(STAGES[task]))}; paper: {PAPER}")
    steps = sorted({int(s) for r in arms.values() for s in r["curve"]})
    print("\nlearning curves (success %):")
    print(
        "\n".join(
            markdown_table(
                ["arm", *(f"step {s}" for s in steps)],
                "l" + "r" * len(steps),
                [
                    [
                        arm,
                        *(
                            f"{r['curve'][str(s)]['pc_success']:.0f}% of {r['curve'][str(s)]['n_episodes']}"
                            if str(s) in r["curve"]
                            else "-"
                            for s in steps
                        ),
                    ]
                    for arm, r in arms.items()
                ],
            )
        )
    )
    for figure in plot_report(results, path.with_suffix("")):
        print(f"figure: {figure.relative_to(REPO) if figure.is_relative_to(REPO) else figure}")


def protocol(
    args, repeat: int, steps: int, num_control_points: int, data: dict, pilot_choice: dict | None
) -> dict:
    return {
        "task": f"gym_aloha {GYM_TASKS[args.task]} through --env.type=aloha_state (agent_pos 14 + object poses, no camera)",
        "task_key": args.task,
        "seed": args.seed,
        "control": f"action_repeat k={repeat} ({50 // repeat} Hz), action_interpolation={args.interpolation}: each "
        f"action spans {repeat} physics steps; reward = max over them, success = any of them",
        "data": f"{data['episodes']} scripted IK-expert episodes (seeds {data['seeds'][0]}..{data['seeds'][-1]}, "
        f"{data['tried']} tried), recorded through the same env (rate and interpolation)",
        "policy": f"PAM-DP {args.layers} layers x {args.dim}, {args.heads} heads; M = {num_control_points}; DDIM "
        f"K={args.inference_steps}; sketch over the 12 arm joints (grippers excluded)",
        "train": f"{steps} steps, batch {args.batch_size}, lr {args.lr} cosine, warmup {args.warmup}, seed {args.seed}; "
        f"{args.checkpoints} checkpoints",
        "pilot": pilot_choice or "skipped (--repeat and --steps given)",
        "cpu_budget": f"{args.threads} torch thread(s) per run, arms side by side, on a 2-core shared CPU VM",
        "cpu": cpu_name(),
        "trainer": args.train_cli,
        "precision": "bf16 autocast" if args.amp else "fp32",
        "eval": f"final: {args.eval_episodes} episodes, env seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}; "
        f"earlier checkpoints: the first {args.curve_episodes}; {args.episode_seconds} s per episode; success = "
        "the env's reward 4 at any step; 95% Wilson intervals",
        "sketch_error": f"every PAM checkpoint, {args.heldout_episodes} held-out expert demonstrations (env seeds "
        f"{args.heldout_seed}..), every {args.sketch_stride}nd frame; DDIM-16 sketch vs the recorded remaining path "
        "on 64 arc-length phases, RMSE in radians; one sample and the best of 8",
        "date": time.strftime("%Y-%m-%d"),
    }


def parse_ints(text: str) -> list[int]:
    return [int(part) for part in text.split(",") if part.strip()]


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--task", choices=sorted(GYM_TASKS), default="transfer_cube")
    parser.add_argument("--work-dir", type=Path, default=None, help="default bench_runs/aloha_state_<task>")
    parser.add_argument(
        "--results", type=Path, default=None, help="default benchmarks/results/aloha_state_<task>.json"
    )
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument(
        "--repeats", type=parse_ints, default=[5, 10], help="pilot: candidate action repeats k"
    )
    parser.add_argument(
        "--pilot-budgets", type=parse_ints, default=[4000, 8000, 16000], help="pilot: steps, tried in order"
    )
    parser.add_argument("--pilot-episodes", type=int, default=20)
    parser.add_argument("--pilot-seed", type=int, default=200000)
    parser.add_argument("--target", type=float, default=0.5, help="pilot: action-only success to reach")
    parser.add_argument(
        "--interpolation",
        choices=["linear", "hold"],
        default="linear",
        help="--env.action_interpolation, and the recorder's (linear: the expert succeeds on both "
        "tasks at k=5 and 10; hold: 0/8 on Insertion)",
    )
    parser.add_argument("--repeat", type=int, default=None, help="skip the pilot: this k (with --steps)")
    parser.add_argument("--steps", type=int, default=None, help="skip the pilot: this budget (with --repeat)")
    parser.add_argument(
        "--num-control-points", type=int, default=None, help="default: the audit's recommendation"
    )
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--dim", type=int, default=128)
    parser.add_argument("--heads", type=int, default=4)
    parser.add_argument("--inference-steps", type=int, default=16)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument(
        "--checkpoints", type=int, default=5, help="evenly spaced checkpoints per run (learning curve)"
    )
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument(
        "--curve-episodes",
        type=int,
        default=50,
        help="episodes for each earlier checkpoint (the first of --eval-seed..)",
    )
    parser.add_argument(
        "--extra-eval-episodes",
        type=int,
        default=0,
        help="also evaluate the final checkpoint on this many further episodes (the verdict's)",
    )
    parser.add_argument("--extra-eval-seed", type=int, default=300000)
    parser.add_argument(
        "--heldout-episodes",
        type=int,
        default=20,
        help="expert demonstrations recorded apart from the training data (env seeds --heldout-seed..) for "
        "the sketch error of every PAM checkpoint; 0 skips it",
    )
    parser.add_argument("--heldout-seed", type=int, default=5000)
    parser.add_argument(
        "--sketch-stride", type=int, default=2, help="sketch error: every n-th frame an anchor"
    )
    parser.add_argument("--eval-batch", type=int, default=10)
    parser.add_argument("--eval-seed", type=int, default=100000)
    parser.add_argument("--episode-seconds", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument(
        "--amp",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="bf16 autocast in training; default: on only where the CPU has native bf16 (AMX, AVX512-BF16)",
    )
    parser.add_argument(
        "--train-cli", default="lerobot-pam-train", help="lerobot-pam-train, or lerobot-train"
    )
    parser.add_argument("--parallel", type=int, default=2, help="pilot runs side by side")
    parser.add_argument("--arms", default="pam,action_only")
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="tiny: 2 demos, k 5 and 10, pilot budgets 5 and 10 steps, 2 eval episodes of 1 s",
    )
    parser.add_argument("--report", action="store_true")
    parser.add_argument(
        "--ship",
        action="store_true",
        help="export the arms' final checkpoints to benchmarks/checkpoints/ with their commands",
    )
    args = parser.parse_args()
    if args.amp is None:
        args.amp = native_bf16()
    if args.smoke:
        args.episodes, args.repeats, args.pilot_budgets, args.pilot_episodes = 2, [5, 10], [5, 10], 2
        args.warmup, args.checkpoints, args.layers, args.dim, args.heads = 1, 5, 2, 64, 2
        args.inference_steps, args.batch_size, args.eval_episodes, args.curve_episodes = 4, 4, 2, 1
        args.eval_batch, args.episode_seconds, args.heldout_episodes = 2, 1, 2
    suffix = f"{args.task}_smoke" if args.smoke else args.task
    args.work_dir = args.work_dir or REPO / "bench_runs" / f"aloha_state_{suffix}"
    args.results = args.results or REPO / "benchmarks" / "results" / f"aloha_state_{suffix}.json"
    if args.report:
        return report(args.results)
    if args.ship:
        return ship(args)
    arms = args.arms.split(",")
    unknown = [arm for arm in arms if arm not in ARMS]
    if unknown:
        raise SystemExit(f"Unknown arms {unknown}; choose from {list(ARMS)}.")
    if (args.repeat is None) != (args.steps is None):
        raise SystemExit("--repeat and --steps skip the pilot together; give both or neither.")
    if args.checkpoints < 5 and not args.smoke:
        raise SystemExit("--checkpoints must be >= 5 (the learning curve).")
    args.work_dir.mkdir(parents=True, exist_ok=True)
    start = time.time()
    repeats = [args.repeat] if args.repeat is not None else args.repeats
    datas = {k: ensure_data(args, k) for k in repeats}
    audits = {k: ensure_audit(args, k) for k in repeats}
    update_results(
        args.results,
        audit={
            f"k{k}": {
                "delta_step": a["delta_step"],
                "recommended": a["recommended_num_control_points"],
                "rows": {
                    str(r["num_control_points"]): round(r["normalized_error"], 4) for r in a["candidates"]
                },
            }
            for k, a in audits.items()
        },
    )
    choice = None
    if args.repeat is None:
        choice = pilot(args, audits)
        repeat, steps = choice["repeat"], choice["steps"]
    else:
        repeat, steps = args.repeat, args.steps
    num_control_points = control_points(args, audits[repeat])
    update_results(
        args.results, protocol=protocol(args, repeat, steps, num_control_points, datas[repeat], choice)
    )
    with ThreadPoolExecutor(max_workers=len(arms)) as pool:
        futures = [pool.submit(run_arm, arm, args, repeat, steps, num_control_points) for arm in arms]
        for future in futures:
            future.result()
    update_results(args.results, wall_s_last_invocation=round(time.time() - start))
    report(args.results)


if __name__ == "__main__":
    main()
