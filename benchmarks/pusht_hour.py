"""Push-T within an hour on a 2-core CPU (issue 25): the shipped recipe, both arms, coverage against wall time.

Each run is the README's command, ``lerobot-pam-train --config_path=src/lerobot_pam/recipes/
pusht_keypoints_cpu_hour.json --policy.use_amp=auto --output_dir=...`` (the action-only arm adds
``--policy.use_sketch=false``), and owns the machine's cores: nothing else runs beside it. A checkpoint's
training wall time runs from the command's start (imports, data load, statistics and compile included)
to the checkpoint on disk. After training, every checkpoint (every 1,000 steps) is evaluated with
``lerobot-eval`` on 200 initial conditions, env seeds 300000-300199, with the recipe's sampler (DDIM-16,
lead 1/8), paired between arms.

Resumable: rerun the same command; finished runs and evaluations are kept. Runs are keyed by CPU kind
and precision, so a session on another CPU adds its rows to the same results file.

    python benchmarks/pusht_hour.py                    # both arms, the precision auto picks here
    python benchmarks/pusht_hour.py --precision fp32   # fp32 on this CPU as well
    python benchmarks/pusht_hour.py --report           # the table and the figure from the results

With ``--budget-minutes 60`` each run is the README command with ``--budget_minutes=60``: lerobot-pam-train
calibrates, then trains the steps that fit the hour on this CPU (its ``budget.json`` says how many); such
runs get rows of their own (recipe tag ``..._budget60``). ``--final-only`` evaluates only the last checkpoint.
"""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

from harness.cli import as_typed, make_parser, parse_list
from harness.evals import cached_eval, eval_record
from harness.machine import auto_precision, cpu_tag
from harness.pusht import ensure_pusht, eval_command, paired_cells
from harness.report import ARM_COLORS, fmt, markdown_table, pyplot, save_figure
from harness.results import load_results, read_json, set_result, update_results
from harness.runs import (
    BIN,
    REPO,
    checkpoint_dir,
    checkpoint_steps,
    lock_out_dir,
    resolve_cli,
    run_wall_times,
    say,
    train_timed,
)
from harness.stats import wilson
from harness.train_log import INTERVAL

from lerobot_pam.precision import cpu_name

RECIPE = Path("src/lerobot_pam/recipes/pusht_keypoints_cpu_hour.json")  # relative to the repository root
DATA_ROOT = REPO / "data" / "pusht_keypoints"  # the recipe's --dataset.root
README_OUTPUT = Path("outputs/pusht_cpu_hour")  # the README command's --output_dir parent
README_BUDGET_MINUTES = 60  # the README command's --budget_minutes
ARM_FLAGS = {"pam": [], "action_only": ["--policy.use_sketch=false"]}
AMP_FLAG = {"auto": "auto", "bf16": "true", "fp32": "false"}
TARGET, HOUR_S = 0.85, 3600.0
RESULTS = REPO / "benchmarks" / "results" / "pusht_hour.json"
PLOT = REPO / "benchmarks" / "results" / "pusht_hour.png"


def recipe() -> dict:
    return read_json(REPO / RECIPE)


def train_command(cli: str, arm: str, precision: str, output_dir: Path, extra: list[str] = ()) -> list[str]:
    """The README command for `arm` (`precision`: auto, bf16 or fp32) writing to `output_dir`."""
    return [
        cli,
        f"--config_path={RECIPE}",
        f"--policy.use_amp={AMP_FLAG[precision]}",
        *ARM_FLAGS[arm],
        f"--output_dir={output_dir}",
        *extra,
    ]


def readme_command(arm: str, budget_minutes: float | None = README_BUDGET_MINUTES) -> str:
    """The command as the README prints it (the test checks the README holds it); `budget_minutes` None: as
    the shipped checkpoint was trained, before ``--budget_minutes`` existed."""
    extra = [f"--budget_minutes={budget_minutes:g}"] if budget_minutes else []
    return as_typed(train_command("lerobot-pam-train", arm, "auto", README_OUTPUT / arm, extra))


def resolved_precision(precision: str) -> str:
    """What `--policy.use_amp=auto` picks on this CPU (the rule lerobot-pam-train applies)."""
    return auto_precision() if precision == "auto" else precision


def recipe_tag() -> str:
    """The recipe's data and length, e.g. "allep_7000steps" (all episodes): a changed recipe gets new run
    dirs and rows."""
    spec = recipe()
    episodes = len(spec["dataset"].get("episodes") or []) or "all"
    return f"{episodes}ep_{spec['steps']}steps"


def seconds_per_step(run_dir: Path) -> float:
    """Median seconds per step over the run's log intervals after the first (which holds the compile).
    The recipe sets --log_freq in its file, not on the command line, so the intervals are read directly."""
    log = (run_dir.parent / f"{run_dir.name}.log").read_text(errors="replace").replace("\r", "\n")
    per_step = [float(u) + float(d) for u, d in INTERVAL.findall(log)]
    if len(per_step) < 2:
        raise SystemExit(f"{run_dir.name}.log holds fewer than two step lines; was the run trained?")
    return statistics.median(per_step[1:])


def train_within_budget(run_dir: Path, ceiling: int, command: list[str], cli: str, threads: int) -> int:
    """Train a ``--budget_minutes`` run (resuming one killed partway, to the steps its plan chose); return the
    steps it ran (``budget.json``: the plan's, written before the first step, or fewer where the run was
    shortened to keep the budget)."""
    plan = read_json(run_dir / "budget.json") or {}
    train_timed(run_dir, plan.get("steps_run", plan.get("steps", ceiling)), command, cli, threads)
    plan = read_json(run_dir / "budget.json")
    if plan is None or "steps" not in plan:
        raise SystemExit(f"{run_dir} has no budget.json after its run: was --budget_minutes passed on?")
    return plan.get("steps_run", plan["steps"])


def run_arm(arm: str, args, cli: str) -> None:
    """Train one arm with the README command (resuming), evaluate each checkpoint, record the run."""
    precision = resolved_precision(args.precision)
    tag = recipe_tag() + (f"_budget{args.budget_minutes:g}" if args.budget_minutes else "") + args.suffix
    key = f"{tag}/{cpu_tag()}/{precision}/{arm}"
    run_dir = args.out / f"{tag}_{cpu_tag()}_{precision}_{arm}"
    steps, save_freq = args.steps or recipe()["steps"], args.save_freq or recipe()["save_freq"]
    extra = [f"--steps={steps}", f"--save_freq={save_freq}", "--log_freq=1"] if args.steps else []
    extra += [f"--budget_minutes={args.budget_minutes:g}"] if args.budget_minutes else []
    command = train_command(cli, arm, args.precision, run_dir, extra)
    say(f"{key}: training ({as_typed(command)})")
    if args.budget_minutes:
        steps = train_within_budget(run_dir, steps, command, cli, args.threads)
    else:
        train_timed(run_dir, steps, command, cli, args.threads)
    walls = run_wall_times(run_dir)
    config = read_json(checkpoint_dir(run_dir, steps) / "pretrained_model" / "train_config.json")
    record = {
        "arm": arm,
        "precision": "bf16" if config["policy"]["use_amp"] else "fp32",
        "cpu": cpu_name(),
        "cpu_tag": cpu_tag(),
        "threads": args.threads,
        "command": as_typed(command),
        "recipe": str(RECIPE),
        "recipe_tag": tag,
        "recipe_spec": recipe(),
        "budget": read_json(run_dir / "budget.json") if args.budget_minutes else None,
        "train_wall_s": round(walls[steps], 1),
        "s_per_step": round(seconds_per_step(run_dir), 4),
        "checkpoints": {},
    }
    for step in [steps] if args.final_only else checkpoint_steps(steps, save_freq):
        checkpoint = checkpoint_dir(run_dir, step) / "pretrained_model"
        out = args.out / "evals" / run_dir.name / f"{step:06d}_n{args.eval_episodes}_s{args.eval_seed}"
        say(f"{key}: evaluating step {step} on {args.eval_episodes} episodes")
        info, wall = cached_eval(
            eval_command(
                str(BIN / "lerobot-eval"),
                checkpoint,
                out,
                args.eval_episodes,
                args.eval_batch,
                args.eval_seed,
            ),
            out,
            out.parent / "eval.log",
            args.threads,
        )
        record["checkpoints"][str(step)] = {
            "train_wall_s": round(walls[step], 1),
            **eval_record(info, wall, args.eval_seed),
        }
    set_result(args.results, ["runs", key], record)
    final = record["checkpoints"][str(steps)]
    say(
        f"{key}: coverage {final['avg_max_reward']:.3f}, success {final['pc_success']:.1f}% after {walls[steps] / 60:.1f} min"
    )


# ── Report ───────────────────────────────────────────────────────────────────────────────


def milestones(run: dict) -> dict:
    """Wall time to the first checkpoint at coverage >= TARGET, and the last checkpoint inside the hour."""
    points = sorted(((int(s), c) for s, c in run["checkpoints"].items()), key=lambda p: p[0])
    reached = [c for _, c in points if c["avg_max_reward"] >= TARGET]
    inside = [c for _, c in points if c["train_wall_s"] <= HOUR_S]
    return {
        "to_target_s": reached[0]["train_wall_s"] if reached else None,
        "at_hour": inside[-1] if inside else None,
        "final": points[-1][1],
    }


def run_table(runs: dict) -> list[str]:
    rows = []
    for run in runs.values():
        m = milestones(run)
        final = m["final"]
        low, high = wilson(sum(final["successes"]), final["n"])
        rows.append(
            [
                run.get("recipe_tag", "-"),
                run["cpu"] + f" ({run['cpu_tag']})",
                run["precision"],
                run["arm"],
                f"{run['s_per_step']:.3f}",
                fmt(None if m["to_target_s"] is None else m["to_target_s"] / 60, ".1f"),
                fmt(m["at_hour"] and m["at_hour"]["avg_max_reward"]),
                fmt(m["at_hour"] and m["at_hour"]["pc_success"], ".1f"),
                f"{run['train_wall_s'] / 60:.1f}",
                f"{final['avg_max_reward']:.3f}",
                f"{final['pc_success']:.1f} [{100 * low:.1f}, {100 * high:.1f}]",
                f"{final['eval_s'] / 60:.1f}",
            ]
        )
    header = [
        "recipe", "CPU", "precision", "arm", "s/step", "min to 0.85", "coverage at 60 min", "success at 60 min (%)",
        "train min", "final coverage", "final success % [95%]", "final eval min",
    ]  # fmt: skip
    return markdown_table(header, "llllrrrrrrrr", rows)


def paired_rows(runs: dict) -> list[str]:
    """PAM - action-only on the final checkpoints' initial conditions, per CPU kind and precision."""
    rows = []
    for key, run in runs.items():
        if run["arm"] != "pam" or (other := runs.get(key.rsplit("/", 1)[0] + "/action_only")) is None:
            continue
        pam, ao = milestones(run)["final"], milestones(other)["final"]
        rows.append([kind_of(run), *paired_cells(pam, ao)])
    header = [
        "recipe, CPU, precision",
        "coverage PAM - AO [95%]",
        "success PAM - AO, points [95%]",
        "McNemar p",
    ]
    return markdown_table(header, "lrrr", rows)


def kind_of(run: dict) -> str:
    """Recipe, CPU kind and precision of a run: one line style each."""
    return f"{run.get('recipe_tag', '-')}, {run['cpu_tag']} {run['precision']}"


def plot(runs: dict, path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = ["-", "--", ":", "-."]
    kinds = sorted({kind_of(r) for r in runs.values()})
    for run in runs.values():
        kind = kind_of(run)
        points = sorted(((int(s), c) for s, c in run["checkpoints"].items()), key=lambda p: p[0])
        minutes = [c["train_wall_s"] / 60 for _, c in points]
        label = f"{'PAM' if run['arm'] == 'pam' else 'action-only'}, {kind}"
        style = dict(color=ARM_COLORS[run["arm"]], linestyle=styles[kinds.index(kind) % 4], marker="o", ms=3)
        axes[0].plot(minutes, [c["avg_max_reward"] for _, c in points], label=label, **style)
        axes[1].plot(minutes, [c["pc_success"] for _, c in points], label=label, **style)
    for ax, ylabel in zip(axes, ["coverage (avg max reward)", "success (%)"]):
        ax.axvline(60, color="grey", linewidth=1)
        ax.set_xlabel("training wall time from the command's start (min)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].axhline(TARGET, color="grey", linestyle="--", linewidth=1)
    axes[0].legend(fontsize=8)
    fig.suptitle(
        "Push-T keypoints, the CPU recipe: 200 initial conditions (env seeds 300000-300199) per checkpoint"
    )
    save_figure(fig, path)


def report(path: Path) -> None:
    results = load_results(path)
    runs = results.get("runs", {})
    if not runs:
        raise SystemExit(f"{path} holds no runs yet; run this script without --report first.")
    print("\n".join(run_table(runs)))
    print()
    print("\n".join(paired_rows(runs)))
    for key, run in runs.items():
        cells = ", ".join(
            f"{int(s)}: {c['avg_max_reward']:.3f} @ {c['train_wall_s'] / 60:.1f} min"
            for s, c in sorted(run["checkpoints"].items(), key=lambda p: int(p[0]))
        )
        print(f"\n{key}: {cells}")
    plot(runs, path.with_suffix(".png"))


def parse_args():
    parser = make_parser(__doc__)
    parser.add_argument("--arms", type=parse_list, default=["pam", "action_only"])
    parser.add_argument("--precision", choices=sorted(AMP_FLAG), default="auto")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads (all cores)")
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument("--eval-batch", type=int, default=50)
    parser.add_argument("--eval-seed", type=int, default=300000)
    parser.add_argument("--out", type=Path, default=REPO / "bench_runs" / "pusht_hour")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument(
        "--budget-minutes",
        type=float,
        default=None,
        help="pass --budget_minutes to lerobot-pam-train: the recipe's steps cut to what fits (a run of its own)",
    )
    parser.add_argument("--final-only", action="store_true", help="evaluate only each run's final checkpoint")
    parser.add_argument(
        "--suffix",
        default="",
        help="appended to the run's name: keeps apart two machines of one CPU kind (e.g. _epyc_f23m1)",
    )
    parser.add_argument("--report", action="store_true", help="only print the tables and draw the figure")
    parser.add_argument(
        "--smoke", action="store_true", help="4 steps, 2 episodes, under bench_runs/pusht_hour_smoke"
    )
    args = parser.parse_args()
    args.steps = args.save_freq = None  # the recipe's
    if args.smoke:
        args.steps, args.save_freq, args.eval_episodes, args.eval_batch = 4, 2, 2, 2
        args.out = REPO / "bench_runs" / "pusht_hour_smoke"
        args.results = args.out / "pusht_hour_smoke.json"
    unknown = set(args.arms) - set(ARM_FLAGS)
    if unknown:
        parser.error(f"unknown arms {sorted(unknown)}: choose from {sorted(ARM_FLAGS)}")
    if args.suffix and not args.suffix.replace("_", "").replace("-", "").isalnum():
        parser.error(f"--suffix {args.suffix!r}: letters, digits, '_' and '-' only (it names a directory)")
    return args


def main() -> None:
    args = parse_args()
    if args.report:
        report(args.results)
        return
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    lock = lock_out_dir(args.out, "pusht_hour.py")  # noqa: F841 (held while the driver runs)
    port_s = ensure_pusht(DATA_ROOT)
    update_results(
        args.results,
        protocol={
            "recipe": str(RECIPE),
            "recipe_tag": recipe_tag(),
            "recipe_spec": recipe(),
            "readme_command": readme_command("pam"),
            "eval": f"{args.eval_episodes} episodes, env seeds {args.eval_seed}-{args.eval_seed + args.eval_episodes - 1}, "
            f"batch {args.eval_batch}, the checkpoint's sampler",
            "target": TARGET,
        },
    )
    if port_s is not None:
        say(f"ported Push-T to {DATA_ROOT} in {port_s:.0f} s")
    cli = resolve_cli("lerobot-pam-train")
    start = time.time()
    for arm in args.arms:
        run_arm(arm, args, cli)
    say(f"done in {(time.time() - start) / 60:.1f} min")
    report(args.results)


if __name__ == "__main__":
    main()
