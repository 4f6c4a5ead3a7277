"""Converged Push-T on one CPU (issue #12): PAM vs the action-only switch, trained to convergence.

Keypoint Push-T on Diffusion Policy's training split (seed 42, val_ratio 0.02, 90 of the 202
non-validation episodes; Chi et al.'s `get_val_mask` + `downsample_mask`), trained through
`--dataset.episodes=[...]`. The arms share backbone, optimizer, batch, steps and seed; only the
switch differs. The budget is given in epochs of training anchors (frames a window may start at,
`drop_n_last_frames` left out per episode): steps = ceil(epochs * anchors / batch).

Every checkpoint is evaluated with `lerobot-eval` on 50 episodes (env seeds 100000..100049,
DDIM K=16, lead 1/8) keeping the per-episode max reward and success, so PAM - action-only can
be paired over the 50 initial conditions; the last checkpoint is also evaluated under 100-step
DDPM. Resumable: rerun the same command and it continues (training resumes from
checkpoints/last, evaluated checkpoints are skipped). Runs go `--parallel` at a time, one torch
thread each; jobs are ordered seed by seed, PAM first, so both arms of a seed start side by side
and every training run shares the machine with exactly one other single-threaded process.

    python benchmarks/converged_pusht.py --pilot --seeds 0      # recipe pilot: 40 epochs, lr 1e-4 / 3e-4 / 3e-4 at 4x256
    python benchmarks/converged_pusht.py                         # the four main runs (nohup ... &): 150 epochs
    python benchmarks/converged_pusht.py --arms auxiliary_only,bidirectional,zero_lead --seeds 0   # Table 5
    python benchmarks/converged_pusht.py --jobs bidirectional:0,zero_lead:0 --eval-during-training --from-shipped --no-amp
                                  # each checkpoint evaluated as it lands; zero_lead on the shipped final PAM; fp32
    python benchmarks/converged_pusht.py --jobs pam_rerun:0 --from-shipped --no-ddpm   # zero_lead's reference
    python benchmarks/converged_pusht.py --arms sketch_weight_1 --seeds 0   # lambda_Z = 1 instead of 0.2
    python benchmarks/converged_pusht.py --jobs pam:1,action_only:1,auxiliary_only:0,bidirectional:0,zero_lead:0
                                  # an explicit ARM:SEED queue: a worker freed by a short run takes the next job
    python benchmarks/converged_pusht.py --report                # tables + plots from the results
    python benchmarks/converged_pusht.py --ship                  # final checkpoints -> benchmarks/checkpoints/

Defaults: 4 x 128 decoder, batch 256, lr 3e-4 with 500 warmup steps, 150 epochs, 15 checkpoints;
--amp (bf16 autocast) is on only where the CPU has native bf16 (lerobot_pam.precision.native_bf16).
Outputs: <out>/<arm>_seed<s>/ (lerobot-train runs, timed as harness.runs describes), <out>/evals/,
<out>/sketch_error/, logs beside them; results in benchmarks/results/converged_pusht.json (runs,
pilot, split, stages, summary) and converged_pusht_curve.png / _pilot.png / _ablations.png.

Eval-only arms train nothing: zero_lead evaluates PAM's checkpoints at lead 0, pam_rerun evaluates
them again unchanged (zero_lead's reference on the machine that ran it). --from-shipped lets them
evaluate the shipped final checkpoint of their source run when its directory is gone.
--eval-during-training evaluates each checkpoint as soon as lerobot-train moves checkpoints/last onto
it, beside the trainer. Sketch arms (not in --pilot) also get the sketch error of every checkpoint on
the 4 validation episodes (harness.sketch_error; every 4th anchor, best of 8).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # harness, also when imported by file path (tests)
from harness import (  # noqa: E402
    ARM_COLORS,
    add_flags,
    as_typed,
    make_parser,
    parse_arm_seeds,
    parse_unique,
    read_json,
    require_positive,
    set_result,
)
from harness.converged_report import report  # noqa: E402
from harness.evals import cached_eval, eval_record  # noqa: E402
from harness.pusht import (  # noqa: E402
    DROP_N_LAST_FRAMES,
    OBS_TYPE,
    REPO_ID,
    dp_split,
    ensure_pusht,
    episode_lengths,
)
from harness.pusht import eval_command as pusht_eval_command  # noqa: E402
from harness.recipe import Recipe, parse_grid, steps_for  # noqa: E402
from harness.runs import (  # noqa: E402
    BIN,
    POLL_S,
    REPO,
    check_resumable,
    checkpoint_dir,
    checkpoint_steps,
    lock_out_dir,
    record_checkpoints,
    resolve_cli,
    run_logged,
    run_wall_times,
    timing_path,
    train_timed,
    wait_for_checkpoint,
)
from harness.ship import REPRODUCE_FILE, export_checkpoint, move_into_package  # noqa: E402
from harness.sketch_error import collected, sketch_errors_of_run  # noqa: E402

from lerobot_pam.precision import cpu_name as processor_name  # noqa: E402
from lerobot_pam.precision import native_bf16  # noqa: E402

ARMS: dict[str, list[str]] = {
    "pam": [],
    "action_only": ["--policy.use_sketch=false"],
    "auxiliary_only": ["--policy.attention=auxiliary_only"],
    "bidirectional": ["--policy.attention=bidirectional"],
    "sketch_weight_1": ["--policy.sketch_loss_weight=1.0"],  # lambda_Z = lambda_A: is 0.2 too little sketch?
}
# arm -> (trained arm, eval lead; None: --eval-lead). pam_rerun evaluates PAM's checkpoints again unchanged: run on
# another machine than PAM's own evaluations, it is the same-machine reference for zero_lead (see ablation_rows).
EVAL_ONLY_ARMS: dict[str, tuple[str, float | None]] = {"zero_lead": ("pam", 0.0), "pam_rerun": ("pam", None)}
MAIN_ARMS = ARM_COLORS  # the main arms, in the colours every figure gives them
SAMPLERS = {"ddim16": ("ddim", 16), "ddpm100": ("ddpm", 100)}
SHIP_DIR = REPO / "benchmarks" / "checkpoints" / "pusht_keypoints"
PACKAGED = ("pam", 0)  # the run whose checkpoint ships inside the package (lerobot_pam.checkpoints)


# ── One run: train, then evaluate every checkpoint ──────────────────────────────────────


@dataclass(frozen=True)
class Job:
    arm: str
    seed: int
    recipe: Recipe
    group: tuple[str, ...]  # results keys above the arm: ("runs",) or ("pilot", recipe name)
    run_dir: Path  # the trained run's output dir (the pam run for zero_lead)
    steps: int
    save_freq: int
    ddpm: bool

    @property
    def trained_arm(self) -> str:
        return EVAL_ONLY_ARMS.get(self.arm, (self.arm, None))[0]

    @property
    def lead(self) -> float | None:
        return EVAL_ONLY_ARMS.get(self.arm, (None, None))[1]

    @property
    def timing_path(self) -> Path:
        return timing_path(self.run_dir)


def train_command(job: Job, args, split: dict) -> list[str]:
    r = job.recipe
    return [
        args.train_cli_path,
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={args.data_root}",
        "--dataset.episodes=[" + ",".join(map(str, split["train"])) + "]",
        "--policy.type=pam",
        "--policy.device=cpu",
        f"--policy.n_layers={r.layers}",
        f"--policy.dim_model={r.dim}",
        f"--policy.n_heads={r.heads}",
        f"--policy.optimizer_lr={r.lr}",
        f"--policy.scheduler_warmup_steps={r.warmup}",
        f"--policy.use_amp={str(args.amp).lower()}",
        "--policy.sampler=ddim",
        "--policy.num_inference_steps=16",
        "--policy.push_to_hub=false",
        *ARMS[job.trained_arm],
        f"--steps={job.steps}",
        f"--batch_size={r.batch}",
        f"--save_freq={job.save_freq}",
        "--env_eval_freq=0",
        "--log_freq=100",
        "--num_workers=0",
        f"--seed={job.seed}",
        f"--output_dir={job.run_dir}",
        "--wandb.enable=false",
    ]


def train(job: Job, args, split: dict) -> None:
    train_timed(job.run_dir, job.steps, train_command(job, args, split), args.train_cli_path, args.threads)


def eval_spec(job: Job, args, sampler: str) -> tuple[str, list[str]]:
    name, nfe = SAMPLERS[sampler]
    lead = args.eval_lead if job.lead is None else job.lead
    tag = f"{sampler}_lead{lead:g}_ep{args.eval_episodes}_seed{args.eval_seed}"
    flags = [
        f"--policy.sampler={name}",
        f"--policy.num_inference_steps={nfe}",
        f"--policy.sketch_lead={lead}",
    ]
    if args.eval_episode_length:
        tag += f"_len{args.eval_episode_length}"
        flags.append(f"--env.episode_length={args.eval_episode_length}")
    return tag, flags


def eval_command(cli: str, checkpoint: Path | str, out: Path | str, flags: list[str], args) -> list[str]:
    return [
        *pusht_eval_command(cli, checkpoint, out, args.eval_episodes, args.eval_batch, args.eval_seed),
        *flags,
    ]


def evaluate(checkpoint: Path, out: Path, flags: list[str], args, log: Path) -> dict:
    cmd = eval_command(str(BIN / "lerobot-eval"), checkpoint, out, flags, args)
    return eval_record(*cached_eval(cmd, out, log, args.threads), args.eval_seed)


def shipped_source(job: Job) -> Path:
    """The shipped final checkpoint an eval-only job evaluates in place of its lost source run (--from-shipped)."""
    shipped = SHIP_DIR / f"{job.trained_arm}_seed{job.seed}"
    reproduce = read_json(shipped / REPRODUCE_FILE)
    if reproduce is None:
        raise SystemExit(
            f"--from-shipped: {shipped} is not shipped; train {job.trained_arm} seed {job.seed} instead "
            "(drop --from-shipped)."
        )
    if reproduce["step"] != job.steps or reproduce["recipe"] != asdict(job.recipe):
        raise SystemExit(
            f"--from-shipped: {shipped} is step {reproduce['step']} of {reproduce['recipe']}, not step "
            f"{job.steps} of {asdict(job.recipe)}; pass the recipe it was trained with."
        )
    return shipped


def record_meta(job: Job, args, keys: list[str]) -> None:
    """The run's recipe and its training wall time at each checkpoint written so far."""
    timing = read_json(job.timing_path)
    walls = run_wall_times(job.run_dir)
    set_result(
        args.results,
        [*keys, "meta"],
        {
            "recipe": asdict(job.recipe),
            "steps": job.steps,
            "save_freq": job.save_freq,
            "amp_bf16": args.amp,
            "cpu": cpu_name(),
            "train_segments": timing["segments"],
            "train_wall_s": {str(s): w for s, w in walls.items()},
        },
    )


def cpu_name() -> str:
    """The CPU model and core count: runs of one table may come from different machines (bf16 needs AMX)."""
    return f"{processor_name()}, {os.cpu_count()} cores"


def run_job(job: Job, args, split: dict) -> dict:
    """Train (or resume) the job's run, then evaluate every checkpoint; with --eval-during-training each
    checkpoint is evaluated as soon as it is written, beside the trainer."""
    keys = [*job.group, job.arm, str(job.seed)]
    steps = checkpoint_steps(job.steps, job.save_freq)
    if args.from_shipped and job.arm in EVAL_ONLY_ARMS and not (job.run_dir / "checkpoints").exists():
        shipped = shipped_source(
            job
        )  # the source run is gone: its final checkpoint, evaluated, nothing trained
        source = read_json(args.results, {}).get("runs", {}).get(job.trained_arm, {}).get(str(job.seed), {})
        set_result(
            args.results,
            [*keys, "meta"],
            {**source.get("meta", {}), "eval_cpu": cpu_name(), "source": str(shipped.relative_to(REPO))},
        )
        return evaluate_checkpoints(job, args, keys, steps[-1:], lambda step: shipped)
    with ThreadPoolExecutor(max_workers=1) as trainer_pool:
        trainer = trainer_pool.submit(train, job, args, split) if args.eval_during_training else None
        if trainer is None:
            train(job, args, split)

        def written(step: int) -> Path:
            checkpoint = wait_for_checkpoint(job.run_dir, step, trainer, POLL_S)
            if trainer is not None:  # the trainer itself records its checkpoints only when it ends
                record_checkpoints(job.run_dir)
            record_meta(job, args, keys)
            return checkpoint

        curve = evaluate_checkpoints(job, args, keys, steps, written)
        if trainer is not None:
            trainer.result()  # raises if training failed after its last checkpoint
    record_meta(job, args, keys)
    sketch_arm = job.arm in ARMS and "--policy.use_sketch=false" not in ARMS[job.arm]
    if args.sketch_error and sketch_arm and not args.pilot:
        previous = read_json(args.results, {})
        for key in [*keys, "sketch_error"]:
            previous = (previous or {}).get(key)
        set_result(args.results, [*keys, "sketch_error"], sketch_errors(job, args, previous))
    return curve


def evaluate_checkpoints(job: Job, args, keys: list[str], steps: list[int], locate) -> dict:
    """DDIM-16 at each step's checkpoint (`locate(step)` -> its pretrained_model dir), then DDPM-100 on the last."""
    run_name = f"{job.arm}_seed{job.seed}"
    log, evals = job.run_dir.parent / f"{run_name}.eval.log", job.run_dir.parent / "evals" / run_name
    tag, flags = eval_spec(job, args, "ddim16")
    curve = {}
    for step in steps:
        checkpoint = locate(step)
        curve[str(step)] = evaluate(checkpoint, evals / tag / f"{step:06d}", flags, args, log)
        set_result(args.results, [*keys, "ddim16"], curve)
    if job.ddpm:
        tag, flags = eval_spec(job, args, "ddpm100")
        record = evaluate(checkpoint, evals / tag / f"{step:06d}", flags, args, log)
        set_result(args.results, [*keys, "ddpm100"], {"step": step, **record})
    return curve


def sketch_errors(job: Job, args, previous: dict | None = None) -> dict:
    """Sketch error of every checkpoint of the job's run, computed in a subprocess of this driver (the
    hidden --sketch-error-run mode), cached per checkpoint; its wall time as harness.sketch_error.collected."""
    out = job.run_dir.parent / "sketch_error" / f"{job.trained_arm}_seed{job.seed}_lead{args.eval_lead:g}"
    cached = {p.name for p in out.glob("*.json")}
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--sketch-error-run",
        str(job.run_dir),
        "--sketch-error-out",
        str(out),
        f"--data-root={args.data_root}",
        f"--sketch-stride={args.sketch_stride}",
        f"--sketch-samples={args.sketch_samples}",
        f"--eval-lead={args.eval_lead}",
        f"--split-seed={args.split_seed}",
        f"--val-ratio={args.val_ratio}",
        f"--max-train-episodes={args.max_train_episodes}",
    ]
    wall = run_logged(cmd, job.run_dir.parent / f"{job.trained_arm}_seed{job.seed}.sketch.log", args.threads)
    return collected(out, cached, wall, previous)


# ── Ship: each run's final checkpoint, exported, with the commands behind its row ─────────


def ship_run(job: Job, args, results: dict) -> Path | None:
    """Export `job`'s final checkpoint to SHIP_DIR/<arm>_seed<s> with reproduce.json; None if not evaluated yet."""
    record = results.get("runs", {}).get(job.arm, {}).get(str(job.seed), {})
    final = record.get("ddim16", {}).get(str(job.steps))
    if final is None:
        return None
    dest = SHIP_DIR / f"{job.arm}_seed{job.seed}"
    rows = {"ddim16": final}
    if "ddpm100" in record:
        rows["ddpm100"] = {k: v for k, v in record["ddpm100"].items() if k != "step"}
    shown = dest.relative_to(REPO)
    expected = ("avg_max_reward", "pc_success", "n", "first_env_seed", "max_rewards", "successes")
    reproduce = {
        "run": f"runs/{job.arm}/seed {job.seed}",
        "step": job.steps,
        "recipe": asdict(job.recipe),
        "measured_on": record.get("meta", {}).get(
            "cpu"
        ),  # the expected values replay exactly on this CPU kind
        "train_command": as_typed(read_json(job.timing_path)["command"], REPO),
        "rows": {
            sampler: {
                "eval_command": as_typed(
                    eval_command(
                        "lerobot-eval",
                        shown,
                        f"outputs/eval/{dest.name}_{sampler}",
                        eval_spec(job, args, sampler)[1],
                        args,
                    ),
                    REPO,
                ),
                "expected": {k: row[k] for k in expected},
            }
            for sampler, row in rows.items()
        },
    }
    pretrained = checkpoint_dir(job.run_dir, job.steps) / "pretrained_model"
    return export_checkpoint(pretrained, dest, reproduce)


def ship(args, split: dict) -> None:
    import lerobot_pam.checkpoints as packaged

    shipped = {}
    for job in make_jobs(args, split):
        if job.arm in EVAL_ONLY_ARMS:
            continue
        dest = ship_run(job, args, read_json(args.results, {}))
        print(
            f"{job.arm} seed {job.seed}: "
            + (f"shipped to {dest.relative_to(REPO)}" if dest else "not evaluated yet")
        )
        shipped[(job.arm, job.seed)] = dest
    if shipped.get(PACKAGED):  # one copy in the tree: the package's, and a link to it where the commands look
        inside = packaged.HERE / packaged.CONVERGED_PUSHT
        move_into_package(shipped[PACKAGED], inside)
        print(
            f"{PACKAGED[0]} seed {PACKAGED[1]} ships inside the package: {inside.relative_to(REPO)}, linked from "
            f"{shipped[PACKAGED].relative_to(REPO)}"
        )


# ── Jobs, protocol and command line ───────────────────────────────────────────────────────


def parse_arms_and_seeds(args) -> tuple[list[str], list[int]]:
    seeds = parse_unique(args.seeds, "seeds", int)
    arms = parse_unique(args.arms, "arms")
    if getattr(args, "jobs", None):
        if args.pilot:
            raise SystemExit("--jobs is for the main runs and ablations; --pilot takes --arms.")
        pairs = parse_arm_seeds(args.jobs, "jobs")
        arms, seeds = list(dict.fromkeys(a for a, _ in pairs)), list(dict.fromkeys(s for _, s in pairs))
    unknown = [a for a in arms if a not in ARMS and a not in EVAL_ONLY_ARMS]
    if unknown:
        raise SystemExit(f"Unknown arms {unknown}; choose from {list(ARMS) + list(EVAL_ONLY_ARMS)}.")
    if args.pilot and not set(arms) <= set(MAIN_ARMS):
        raise SystemExit(f"--pilot runs only {list(MAIN_ARMS)}; drop the ablation arms from --arms.")
    return arms, seeds


def make_jobs(args, split: dict) -> list[Job]:
    base = Recipe(args.layers, args.dim, args.heads, args.batch_size, args.lr, args.warmup, args.epochs)
    arms, seeds = parse_arms_and_seeds(args)
    if args.pilot:
        recipes = [replace(r, epochs=args.pilot_epochs) for r in parse_grid(args.pilot_grid, base)]
        groups = [(("pilot", r.name), args.out / "pilot" / r.name, r) for r in recipes]
    else:
        groups = [(("runs",), args.out, base)]
    jobs = []
    for group, root, recipe in groups:
        recipe.validate()
        steps = steps_for(recipe.epochs, split["anchors"], recipe.batch)
        n_ckpt = args.pilot_checkpoints if args.pilot else args.checkpoints
        save_freq = args.save_freq or max(1, math.ceil(steps / n_ckpt))
        if not args.pilot and len(checkpoint_steps(steps, save_freq)) < 10:
            count = len(checkpoint_steps(steps, save_freq))
            print(f"warning: {count} checkpoints per run; the protocol asks for >= 10.")
        ordered = sorted(arms, key=lambda a: (a in EVAL_ONLY_ARMS, a != "pam"))  # trainers first, PAM leading
        pairs = (
            parse_arm_seeds(args.jobs, "jobs")
            if args.jobs
            else [(arm, seed) for seed in seeds for arm in ordered]
        )
        for arm, seed in pairs:
            trained = EVAL_ONLY_ARMS.get(arm, (arm, None))[0]
            jobs.append(
                Job(
                    arm,
                    seed,
                    recipe,
                    group,
                    root / f"{trained}_seed{seed}",
                    steps,
                    save_freq,
                    ddpm=args.ddpm and not args.pilot,
                )
            )
    return sorted(jobs, key=lambda j: j.arm in EVAL_ONLY_ARMS)  # eval-only jobs wait for their trainer: last


def protocol(args, split: dict) -> dict:
    return {
        "data": f"Push-T keypoints ({OBS_TYPE}), Diffusion Policy split: {len(split['train'])} training episodes, "
        f"{split['frames']} frames, {split['anchors']} anchors (drop_n_last_frames {DROP_N_LAST_FRAMES})",
        "train_cli": Path(args.train_cli_path).name,
        "threads_per_run": args.threads,
        "parallel_runs": args.parallel,
        "eval": f"{args.eval_episodes} episodes, env seeds {args.eval_seed}.."
        f"{args.eval_seed + args.eval_episodes - 1}, DDIM K=16 lead {args.eval_lead:g} (zero_lead: 0); last "
        "checkpoint also DDPM K=100; eval precision follows the checkpoint's use_amp",
    }  # precision and machine are per run: runs/<arm>/<seed>/meta


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line; --amp defaults to the CPU's native bf16."""
    parser = make_parser(__doc__)
    parser.add_argument("--arms", default="pam,action_only", help=f"of {list(ARMS) + list(EVAL_ONLY_ARMS)}")
    parser.add_argument("--seeds", default="0,1", help="training seeds")
    parser.add_argument(
        "--jobs",
        default=None,
        help="explicit ARM:SEED list, run in this order (instead of --arms x --seeds), e.g. "
        "pam:1,action_only:1,auxiliary_only:0: a free worker picks up the next one",
    )
    add_flags(parser, int, layers=4, dim=128, heads=4, batch_size=256)
    parser.add_argument(
        "--lr", type=float, default=3e-4, help="--policy.optimizer_lr (3e-4: the pilot's choice)"
    )
    parser.add_argument(
        "--warmup", type=int, default=500, help="--policy.scheduler_warmup_steps (DP uses 500)"
    )
    parser.add_argument("--epochs", type=float, default=150.0, help="budget in epochs of training anchors")
    parser.add_argument("--checkpoints", type=int, default=15, help="evenly spaced checkpoints per run")
    parser.add_argument("--save-freq", type=int, default=None, help="overrides --checkpoints")
    parser.add_argument(
        "--amp",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="bf16 autocast; default: on only where the CPU has native bf16 (AMX, AVX512-BF16)",
    )
    parser.add_argument("--train-cli", default="lerobot-pam-train")
    parser.add_argument(
        "--pilot", action="store_true", help="short runs over --pilot-grid, results under 'pilot'"
    )
    parser.add_argument(
        "--pilot-grid",
        default="lr=1e-4;lr=3e-4;lr=3e-4,dim=256",
        help="';'-separated cells of key=value overrides (lr, warmup, dim, layers, heads, batch)",
    )
    add_flags(parser, float, pilot_epochs=40.0)
    add_flags(parser, int, pilot_checkpoints=4, split_seed=42)
    add_flags(parser, float, val_ratio=0.02)
    add_flags(parser, int, max_train_episodes=90, eval_episodes=50, eval_batch=10, eval_seed=100000)
    add_flags(parser, float, eval_lead=0.125)
    parser.add_argument(
        "--eval-episode-length", type=int, default=None, help="shorter episodes (smoke tests only)"
    )
    parser.add_argument(
        "--ddpm",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also evaluate the last checkpoint with 100-step DDPM (not in --pilot)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--parallel", type=int, default=2, help="runs at a time")
    parser.add_argument(
        "--eval-during-training",
        action="store_true",
        help="evaluate each checkpoint as soon as it is written, beside its trainer (two processes "
        "per run: use with --parallel 1 on 2 cores)",
    )
    parser.add_argument(
        "--from-shipped",
        action="store_true",
        help="an eval-only arm (zero_lead) whose source run is not on disk evaluates that run's shipped "
        "final checkpoint (benchmarks/checkpoints/) instead of retraining it: one checkpoint",
    )
    parser.add_argument("--data-root", type=Path, default=REPO / "bench_runs" / "data" / "pusht_keypoints")
    parser.add_argument("--out", type=Path, default=REPO / "bench_runs" / "converged_pusht")
    parser.add_argument(
        "--results", type=Path, default=REPO / "benchmarks" / "results" / "converged_pusht.json"
    )
    parser.add_argument(
        "--sketch-error",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="sketch error vs the true remaining path on the validation episodes (sketch arms)",
    )
    parser.add_argument(
        "--sketch-stride", type=int, default=4, help="every k-th validation anchor (4: 102 anchors)"
    )
    parser.add_argument("--sketch-samples", type=int, default=8, help="samples per anchor (best-of)")
    parser.add_argument("--sketch-error-run", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--sketch-error-out", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--report", action="store_true")
    parser.add_argument(
        "--ship",
        action="store_true",
        help="export every evaluated run's final checkpoint to benchmarks/checkpoints/ (EMA only) with "
        "its commands and expected numbers; seed-0 PAM also into the package",
    )
    args = parser.parse_args(argv)
    if args.amp is None:
        args.amp = native_bf16()
    return args


def check_args(args) -> None:
    """Exit on flags that cannot run, before any porting or training."""
    if args.eval_batch > args.eval_episodes or args.eval_episodes < 1:
        raise SystemExit("--eval-batch must be <= --eval-episodes, and --eval-episodes >= 1.")
    require_positive(
        args,
        [
            "checkpoints",
            "pilot_checkpoints",
            "sketch_samples",
            "sketch_stride",
            "parallel",
            "threads",
            "save_freq",
        ],
    )
    parse_arms_and_seeds(args)


def split_of(args) -> dict:
    """The --split-seed/--val-ratio/--max-train-episodes split of the port at --data-root."""
    return dp_split(episode_lengths(args.data_root), args.split_seed, args.val_ratio, args.max_train_episodes)


def sketch_error_run(args) -> None:
    """The subprocess of sketch_errors: the sketch error of every checkpoint of --sketch-error-run."""
    split = split_of(args)
    sketch_errors_of_run(
        args.sketch_error_run,
        args.sketch_error_out,
        root=args.data_root,
        repo_id=REPO_ID,
        episodes=split["val"],
        stride=args.sketch_stride,
        samples=args.sketch_samples,
        lead=args.eval_lead,
        training_episodes=split["train"],
    )


def run(args, split: dict, port_s: float | None) -> None:
    """Every job, --parallel at a time (each resumes where it stopped), then the report."""
    jobs = make_jobs(args, split)
    for job in jobs:
        check_resumable(job.run_dir, train_command(job, args, split))
    args.out.mkdir(parents=True, exist_ok=True)
    lock = lock_out_dir(args.out, "converged_pusht.py")  # noqa: F841 (held until exit)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    if port_s is not None:
        set_result(args.results, ["stages", "port_s"], port_s)
    set_result(args.results, ["split"], split)
    set_result(args.results, ["protocol"], protocol(args, split))
    print(
        f"split: val {split['val']}, {len(split['train'])} train episodes, {split['frames']} frames, "
        f"{split['anchors']} anchors; {len(jobs)} jobs, {jobs[0].steps} steps each (save every {jobs[0].save_freq})",
        flush=True,
    )
    with ThreadPoolExecutor(max_workers=args.parallel) as pool:
        futures = [(job, pool.submit(run_job, job, args, split)) for job in jobs]
        for job, future in futures:
            curve = future.result()
            print(
                f"{'/'.join(job.group)} {job.arm} seed {job.seed}: "
                + ", ".join(f"{s}: {v['avg_max_reward']:.3f}" for s, v in curve.items()),
                flush=True,
            )
    report(args.results, MAIN_ARMS, set(EVAL_ONLY_ARMS))


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.report:
        return report(args.results, MAIN_ARMS, set(EVAL_ONLY_ARMS))
    check_args(args)
    if args.sketch_error_run is not None:
        return sketch_error_run(args)
    args.train_cli_path = resolve_cli(args.train_cli)
    args.data_root, args.out = args.data_root.resolve(), args.out.resolve()
    port_s = ensure_pusht(args.data_root)
    split = split_of(args)
    if args.ship:
        return ship(args, split)
    run(args, split, port_s)


if __name__ == "__main__":
    main()
