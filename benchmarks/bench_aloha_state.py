"""Bimanual benchmark with object state (issue #13) or from the top camera (issue #36): PAM vs the
action-only switch on gym_aloha.

The policy observes the 14 joint positions and the object poses (``--env.type=aloha_state``,
no camera), so the comparison isolates what the sketch adds at CPU cost. With ``--obs-type camera``
it observes the joints and the top camera instead, no object pose (``--env.obs_type=pixels_agent_pos``,
rendered at --image-size, recorded with ``lerobot-pam-record-aloha --obs-type camera``), through the
image encoder of --crop and --encoder-width with one observation frame; its work dir and results are
``aloha_camera_<task>``. The sketch covers the 12 arm joints; both grippers are excluded by name and
stay in the action stream.

Stages (each skipped when its output exists, so rerunning the same command resumes):
  1. data: per control rate k (``--repeats``), `lerobot-pam-record-aloha --obs-type state
     --subsample k` records --episodes scripted demonstrations (IK expert, seeds 0..; every k-th
     command sent, spread over k physics steps with --interpolation, as the eval env does; only
     successful episodes kept).
  2. audit: `lerobot-pam-audit` on each recording; M = --num-control-points, else the audit's
     recommendation (else 12).
  3. pilot (sizes the budget and picks k): for each budget of --pilot-budgets in turn, train the
     --pilot-arms (default the action-only arm; camera: both) at every k for that many steps and evaluate it on --pilot-episodes episodes
     with env seeds --pilot-seed.. (disjoint from the final evaluation's seeds). The first
     budget where some k (and some pilot arm) reaches --target success is chosen, with the k that scored best there
     (ties: the higher control rate). If no budget reaches it, the largest budget and its best
     k are used, and the report says so. --repeat and --steps skip the pilot. A pilot run of an arm at
     the chosen k and budget, started with the final run's command, is that arm's final run (not
     trained again: the camera pilot trains both arms).
  4. train: both arms (pam, action_only = `--policy.use_sketch=false`) on the chosen data, same
     backbone, optimizer, budget, batch and seed, side by side (--threads torch threads each);
     --checkpoints evenly spaced checkpoints (>= 5, the learning curve). Interrupted runs resume
     from their last checkpoint.
  5. eval: `lerobot-eval --env.type=aloha_state --env.task=<task> --env.action_repeat=k
     --env.action_interpolation=<interpolation>` (its videos of the first 10 episodes at 240x320
     without shadows, the cheap render) on the
     final checkpoint, --eval-episodes episodes with env seeds --eval-seed.. (100000..100049),
     and on every earlier checkpoint with the first --curve-episodes of those seeds. Each training and
     each evaluation holds one core of as many as arms side by side: once an arm has finished, the
     other's saved checkpoints are evaluated while it trains, and what is left after training runs on
     every free core (each evaluation logged to <work-dir>/eval/<arm>/<checkpoint>.log).
Results go to --results (benchmarks/results/aloha_state_<task>.json) after every stage;
`--report` prints the table (success with a 95% Wilson interval, episodes per furthest reward
stage) and writes the stage histogram and learning curves next to the results.

    nohup .venv/bin/python benchmarks/bench_aloha_state.py > bench_runs/aloha_state.log 2>&1 &   # the real run
    nohup .venv/bin/python benchmarks/bench_aloha_state.py --obs-type camera > bench_runs/aloha_camera.log 2>&1 &
    .venv/bin/python benchmarks/bench_aloha_state.py --report
    .venv/bin/python benchmarks/bench_aloha_state.py --ship      # final checkpoints -> benchmarks/checkpoints/
    .venv/bin/python benchmarks/bench_aloha_state.py --smoke --work-dir /tmp/aloha_state_smoke     # minutes

On a GPU machine, `--device cuda` trains and evaluates there (bf16 autocast by default), `--jobs` runs that
many trainings and evaluations at once and `--num-workers` feeds each training; the device calls that carry
the wheels and the recording are in BENCHMARKS.md ("Bimanual from cameras", the GPU command).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from harness import (
    add_flags,
    as_typed,
    checkpoint_steps,
    load_results,
    make_parser,
    parse_ints,
    run_logged,
    say,
    set_result,
    update_results,
)
from harness.aloha import GYM_TASKS, ensure_audit, ensure_recording
from harness.aloha_report import report_state
from harness.early import POLL_S, EarlyEvaluations, checkpoint_saved, free_core
from harness.evals import finished_eval, success_record, success_summary
from harness.results import add_stage_wall
from harness.runs import checkpoint_dir, lock_out_dir, resolve_cli, start_command, train_resumable
from harness.ship import export_checkpoint, measured_on
from harness.train_log import train_seconds

from lerobot_pam.precision import autocast_pays, cpu_name

REPO = Path(__file__).resolve().parents[1]
ARMS: dict[str, list[str]] = {"pam": [], "action_only": ["--policy.use_sketch=false"]}
SHIPPED_KEYS = ("pc_success", "wilson95", "n_episodes", "first_seed", "successes", "max_rewards")

# ----------------------------------------------------------------------------- data and audit


def heldout_root(args, repeat: int) -> Path:
    return args.work_dir / f"heldout_k{repeat}"


def data_root(args, repeat: int) -> Path:
    return args.work_dir / f"data_k{repeat}"


def repo_id(args, repeat: int) -> str:
    return f"local/aloha_{args.obs_type}_{args.task}_k{repeat}"


def size_flag(size: tuple[int, int]) -> str:
    return f"{size[0]}x{size[1]}"


def ensure_data(args, repeat: int, heldout: bool = False) -> dict:
    """The training demonstrations (env seeds 0..), or with `heldout` the sketch error's (--heldout-seed..)."""
    root = heldout_root(args, repeat) if heldout else data_root(args, repeat)
    episodes, seed = (args.heldout_episodes, args.heldout_seed) if heldout else (args.episodes, 0)
    tag = "_heldout" if heldout else ""
    wanted = {
        "episodes": episodes,
        "subsample": repeat,
        "obs_type": args.obs_type,
        "task": args.task,
        "action_interpolation": args.interpolation,
    }
    camera = []
    if args.obs_type == "camera":
        wanted["image_size"] = list(args.image_size)
        camera = [f"--image-size={size_flag(args.image_size)}"]
    cmd = [
        resolve_cli("lerobot-pam-record-aloha"),
        f"--obs-type={args.obs_type}",
        *camera,
        f"--repo-id={repo_id(args, repeat)}{tag}",
        f"--root={root}",
        f"--num-episodes={episodes}",
        f"--task={args.task}",
        f"--seed={seed}",
        f"--subsample={repeat}",
        f"--action-interpolation={args.interpolation}",
        "--overwrite",
    ]
    message = f"recording {episodes} {args.task} demonstrations at {50 // repeat} Hz (k={repeat}) to {root}"
    return ensure_recording(root, wanted, cmd, message, args.work_dir / f"record_k{repeat}{tag}.log", 1)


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


def audit(args, repeat: int) -> dict:
    """The sketch capacity audit of the k=`repeat` recording."""
    out, log = args.work_dir / f"audit_k{repeat}", args.work_dir / f"audit_k{repeat}.log"
    return ensure_audit(data_root(args, repeat), out, f"sketch capacity audit (k={repeat})", log, 1)


def control_points(args, audit: dict) -> int:
    return args.num_control_points or audit.get("recommended_num_control_points") or 12


# ----------------------------------------------------------------------------- train and eval


def policy_flags(args, num_control_points: int) -> list[str]:
    camera = []
    if args.obs_type == "camera":  # the image Push-T recipe's encoder: one frame, ResNet18 narrowed
        crop = f"[{args.crop[0]},{args.crop[1]}]"
        camera = ["--policy.n_obs_steps=1", f"--policy.crop_shape={crop}"]
        camera.append(f"--policy.vision_backbone_width={args.encoder_width}")
    return [
        "--policy.type=pam",
        f"--policy.device={args.device}",
        f"--policy.num_control_points={num_control_points}",
        f"--policy.n_layers={args.layers}",
        f"--policy.dim_model={args.dim}",
        f"--policy.n_heads={args.heads}",
        f"--policy.num_inference_steps={args.inference_steps}",
        f"--policy.scheduler_warmup_steps={args.warmup}",
        f"--policy.optimizer_lr={args.lr}",
        f"--policy.use_amp={str(args.amp).lower()}",
        *(["--policy.amp_dtype=bfloat16"] if args.amp and args.device != "cpu" else []),  # not CUDA's fp16
        *camera,
    ]


def train_command(args, name: str, arm: str, repeat: int, steps: int, num_control_points: int) -> list[str]:
    """The command that trains run <work-dir>/<name> from scratch: `arm` on the k=`repeat` data, `steps` steps."""
    return [
        resolve_cli(args.train_cli),
        f"--dataset.repo_id={repo_id(args, repeat)}",
        f"--dataset.root={data_root(args, repeat)}",
        *policy_flags(args, num_control_points),
        *ARMS[arm],
        f"--steps={steps}",
        f"--batch_size={args.batch_size}",
        f"--save_freq={max(1, steps // args.checkpoints)}",
        "--env_eval_freq=0",
        f"--log_freq={max(1, min(200, steps // 10))}",
        f"--num_workers={args.num_workers}",
        f"--seed={args.seed}",
        f"--output_dir={args.work_dir / name}",
        "--wandb.enable=false",
    ]


def jobs_at_once(args) -> int:
    """Trainings + evaluations run at once: one per arm trained side by side (--threads torch threads
    each), or --jobs where more cores are free."""
    return max(len(args.arms.split(",")), args.jobs)


def train(args, name: str, arm: str, repeat: int, steps: int, num_control_points: int) -> Path:
    """The final checkpoint of run <work-dir>/<name>: `arm` trained on the k=`repeat` data for `steps` steps
    (resumed if interrupted), logged to <work-dir>/<name>.train.log."""
    fresh = train_command(args, name, arm, repeat, steps, num_control_points)
    log = args.work_dir / f"{name}.train.log"
    return train_resumable(args.work_dir / name, steps, resolve_cli(args.train_cli), fresh, log, args.threads)


def adopt_pilot_run(args, arm: str, repeat: int, steps: int, num_control_points: int) -> str | None:
    """The pilot's run of `arm` at the chosen k and budget, taken as the arm's final run when it was started
    with the same command but its output dir (the same data, flags, budget, checkpoints and seed; the pilot
    trains its arms side by side as the final runs do): its checkpoints are hard-linked into <work-dir>/<arm>
    and its log copied, so it is not trained twice. Returns the pilot run's name, None when not adopted."""
    name = f"pilot_{pilot_name(arm, repeat, steps)}"
    pilot_dir, run_dir = args.work_dir / name, args.work_dir / arm
    pilot_log = args.work_dir / f"{name}.train.log"
    final = checkpoint_dir(pilot_dir, steps) / "pretrained_model" / "model.safetensors"
    if run_dir.exists() or not (final.exists() and pilot_log.exists()):
        return None

    def but_output_dir(cmd: list[str]) -> list[str]:
        return [part for part in cmd if not part.startswith("--output_dir=")]

    wanted = train_command(args, arm, arm, repeat, steps, num_control_points)
    if but_output_dir(start_command(pilot_log)) != but_output_dir(wanted):
        return None
    shutil.copytree(pilot_dir, run_dir, symlinks=True, copy_function=os.link)
    shutil.copyfile(pilot_log, args.work_dir / f"{arm}.train.log")
    set_result(args.results, ["adopted_pilot_runs", arm], name)
    say(f"{arm}: the pilot's {name} is this arm's run (the same command); not trained again")
    return name


def eval_command(
    cli: str, checkpoint: Path | str, out: Path | str, args, repeat: int, episodes: int, seed: int
) -> list[str]:
    return [
        cli,
        f"--policy.path={checkpoint}",
        f"--policy.device={args.device}",
        "--env.type=aloha_state",
        f"--env.task={GYM_TASKS[args.task]}",
        f"--env.action_repeat={repeat}",
        f"--env.action_interpolation={args.interpolation}",
        *camera_env_flags(args),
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


def camera_env_flags(args) -> list[str]:
    """The camera env's observation flags (the recorder's size; its render settings are the env's defaults)."""
    if args.obs_type != "camera":
        return []
    return [
        "--env.obs_type=pixels_agent_pos",
        f"--env.observation_height={args.image_size[0]}",
        f"--env.observation_width={args.image_size[1]}",
    ]


def evaluate(args, repeat: int, run: str, checkpoint: Path, out: str, episodes: int, seed: int) -> dict:
    """`lerobot-eval` of `checkpoint` into <work-dir>/eval/<out>, logged to <work-dir>/eval/<out>.log (an
    arm's evaluations may run at once; skipped when the folder already holds this evaluation)."""
    out_dir = args.work_dir / "eval" / out
    info = finished_eval(out_dir, episodes)
    if info is None:
        say(f"evaluating {out} on {episodes} episodes (env seeds {seed}..{seed + episodes - 1})")
        command = eval_command(resolve_cli("lerobot-eval"), checkpoint, out_dir, args, repeat, episodes, seed)
        run_logged(command, out_dir.with_name(out_dir.name + ".log"), args.threads)
        info = json.loads((out_dir / "eval_info.json").read_text())
    return success_record(info, seed)


# ----------------------------------------------------------------------------- pilot


def pilot_name(arm: str, repeat: int, budget: int) -> str:
    """A pilot run's key (action-only keeps the unprefixed name of the first pilots' results)."""
    return f"{'' if arm == 'action_only' else arm + '_'}k{repeat}_s{budget}"


def pilot(args, audits: dict[int, dict]) -> dict:
    """Train the pilot arms per (budget, k) until some k reaches the target; returns the choice."""
    runs: dict[str, dict] = load_results(args.results).get("pilot", {}).get("runs", {})
    chosen = None
    cells = [(repeat, arm) for repeat in args.repeats for arm in args.pilot_arms]
    for budget in args.pilot_budgets:

        def one(cell: tuple[int, str], budget: int = budget) -> tuple[tuple[int, str], dict]:
            repeat, arm = cell
            name = f"pilot_{pilot_name(arm, repeat, budget)}"
            checkpoint = train(args, name, arm, repeat, budget, control_points(args, audits[repeat]))
            return cell, evaluate(args, repeat, name, checkpoint, name, args.pilot_episodes, args.pilot_seed)

        with ThreadPoolExecutor(max_workers=min(args.parallel, len(cells))) as pool:
            scored = dict(pool.map(one, cells))
        for (repeat, arm), result in scored.items():
            runs[pilot_name(arm, repeat, budget)] = {
                "repeat": repeat,
                "steps": budget,
                "arm": arm,
                **success_summary(result),
            }
            say(
                f"pilot k={repeat} ({50 // repeat} Hz), {budget} steps: {arm} {result['pc_success']:.0f}% success"
            )
        update_results(args.results, pilot={"runs": runs})
        best_of = {k: max(scored[(k, arm)]["pc_success"] for arm in args.pilot_arms) for k in args.repeats}
        best = max(args.repeats, key=lambda k: (best_of[k], -k))
        chosen = {"repeat": best, "steps": budget, "pc_success": best_of[best]}
        if best_of[best] >= 100 * args.target:  # scored is keyed by (k, arm)
            chosen["reached_target"] = True
            break
        chosen["reached_target"] = False
    chosen["rule"] = (
        f"first budget of {args.pilot_budgets} at which {' or '.join(args.pilot_arms)} reaches {100 * args.target:.0f}% on "
        f"{args.pilot_episodes} pilot episodes (env seeds {args.pilot_seed}..), at the best k of {args.repeats}"
    )
    update_results(args.results, pilot={"runs": runs, "chosen": chosen})
    return chosen


# ----------------------------------------------------------------------------- final arms


def run_arm(
    arm: str, args, repeat: int, steps: int, num_control_points: int, cores: threading.Semaphore
) -> dict:
    """Train `arm`, evaluate its final and earlier checkpoints (and the extra episodes), record it. It
    trains on one of `cores`; its evaluations run on free ones (early, while it trains, and after it)."""
    run_dir = args.work_dir / arm
    wall = dict(load_results(args.results).get("arms", {}).get(arm, {}).get("wall_s", {}))
    saved_steps = checkpoint_steps(steps, max(1, steps // args.checkpoints))

    def model(step: int) -> Path:
        return checkpoint_dir(run_dir, step) / "pretrained_model"

    def evaluate_arm(checkpoint: Path, out: str, episodes: int, seed: int) -> dict:
        return evaluate(args, repeat, arm, checkpoint, f"{arm}/{out}", episodes, seed)

    def curve_point(step: int) -> dict:
        out = f"{step:06d}_n{args.curve_episodes}"
        return success_summary(evaluate_arm(model(step), out, args.curve_episodes, args.eval_seed))

    def on_a_core(function, *arguments):
        with cores:
            return function(*arguments)

    def saved(step: int) -> bool:
        return checkpoint_saved(run_dir, step)

    adopted = adopt_pilot_run(args, arm, repeat, steps, num_control_points)
    if adopted or model(steps).exists():  # trained by an earlier invocation: its training time is the log's
        wall.setdefault("train", round(train_seconds(args.work_dir / f"{arm}.train.log", [steps])[steps]))
    start = time.time()
    with cores, EarlyEvaluations(saved_steps[:-1], saved, curve_point, free_core(cores), POLL_S):
        final = train(args, arm, arm, repeat, steps, num_control_points)
    add_stage_wall(wall, "train", start)
    start = time.time()  # what is left, each evaluation on a free core, the final ones first
    with ThreadPoolExecutor(max_workers=jobs_at_once(args)) as pool:
        first = pool.submit(on_a_core, evaluate_arm, final, "final", args.eval_episodes, args.eval_seed)
        extra = None
        if (
            args.extra_eval_episodes
        ):  # the final checkpoint on further initial conditions, paired between arms
            out, episodes, seed = (
                f"final_seed{args.extra_eval_seed}",
                args.extra_eval_episodes,
                args.extra_eval_seed,
            )
            extra = pool.submit(on_a_core, evaluate_arm, final, out, episodes, seed)
        points = {step: pool.submit(on_a_core, curve_point, step) for step in saved_steps[:-1]}
        result = first.result()
        curve = {str(step): point.result() for step, point in points.items()}
        if extra is not None:
            result["extra_eval"] = extra.result()
    curve[str(steps)] = success_summary(result)
    train_log = args.work_dir / f"{arm}.train.log"
    for step, seconds in train_seconds(train_log, [int(s) for s in curve]).items():
        curve[str(step)]["train_s"] = seconds
    add_stage_wall(wall, "eval", start)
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


def ship(args) -> None:
    """Each evaluated arm's final checkpoint (of --arms), exported (EMA only) to
    benchmarks/checkpoints/<--ship-name>/<arm>_k<k>, with its commands and per-episode results."""
    results = load_results(args.results)
    chosen = results.get("pilot", {}).get("chosen") or {"repeat": args.repeat}
    repeat = chosen["repeat"]
    if repeat is None:
        raise SystemExit(f"{args.results} records no pilot choice: pass the runs' --repeat with --ship.")
    folder = args.ship_name or f"aloha_{args.obs_type}_{args.task}"
    wanted = args.arms.split(",")
    for arm, result in results.get("arms", {}).items():
        if arm not in wanted:
            continue
        dest = REPO / "benchmarks" / "checkpoints" / folder / f"{arm}_k{repeat}"
        out = f"outputs/eval/aloha_{args.obs_type}_{args.task}_{arm}"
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
                "measured_on": measured_on(results.get("protocol", {}), source_config(result)["use_amp"]),
                "expected": {k: result[k] for k in SHIPPED_KEYS},
            },
        )
        say(f"{arm}: shipped to {dest.relative_to(REPO)}")


def source_config(result: dict) -> dict:
    """The config.json of an arm's evaluated checkpoint."""
    return json.loads((REPO / result["checkpoint"] / "config.json").read_text())


# ----------------------------------------------------------------------------- protocol and command line


def protocol(
    args, repeat: int, steps: int, num_control_points: int, data: dict, pilot_choice: dict | None
) -> dict:
    return {
        "task": f"gym_aloha {GYM_TASKS[args.task]} through --env.type=aloha_state ({observed(args)})",
        "obs_type": args.obs_type,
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
        "cpu_budget": f"{args.threads} torch thread(s) per run, arms side by side, on a 2-core shared CPU VM"
        if args.device == "cpu"
        else f"--device {args.device}, arms side by side, {jobs_at_once(args)} jobs at once",
        "cpu": cpu_name(),
        "threads": args.threads if args.device == "cpu" else None,
        "trainer": args.train_cli,
        "precision": "bf16 autocast" if args.amp else "fp32",
        "eval": f"final: {args.eval_episodes} episodes, env seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}; "
        f"earlier checkpoints: the first {args.curve_episodes}; {args.episode_seconds} s per episode; success = "
        "the env's reward 4 at any step; 95% Wilson intervals",
        "sketch_error": f"every PAM checkpoint, {args.heldout_episodes} held-out expert demonstrations (env seeds "
        f"{args.heldout_seed}..), every {args.sketch_stride}nd frame; DDIM-16 sketch vs the recorded remaining path "
        "on 64 arc-length phases, RMSE in radians; one sample and the best of 8"
        if args.heldout_episodes
        else "not measured (--heldout-episodes 0)",
        "date": time.strftime("%Y-%m-%d"),
    }


def observed(args) -> str:
    if args.obs_type == "camera":
        return (
            f"agent_pos 14 + the top camera at {size_flag(args.image_size)}, no object pose; encoder: 1 frame, "
            f"crop {size_flag(args.crop)}, ResNet18 at width {args.encoder_width}"
        )
    return "agent_pos 14 + object poses, no camera"


def parse_size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(side) for side in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW in pixels, e.g. 96x128, got {text!r}") from None
    return height, width


def parse_args() -> argparse.Namespace:
    """The command line, with --smoke's sizes and the task's default work dir and results file."""
    parser = make_parser(__doc__)
    parser.add_argument("--task", choices=sorted(GYM_TASKS), default="transfer_cube")
    parser.add_argument(
        "--obs-type",
        choices=["state", "camera"],
        default="state",
        help="state: the object poses; camera: the top camera instead (no object pose)",
    )
    parser.add_argument("--image-size", type=parse_size, default=(96, 128), help="camera: HxW rendered")
    parser.add_argument(
        "--crop", type=parse_size, default=(88, 120), help="camera: the encoder's random crop"
    )
    parser.add_argument("--encoder-width", type=int, default=32, help="camera: ResNet18's first-stage width")
    parser.add_argument(
        "--pilot-arms", default=None, help="pilot: arms trained per cell (default action_only; camera: both)"
    )
    parser.add_argument(
        "--work-dir", type=Path, default=None, help="default bench_runs/aloha_<obs-type>_<task>"
    )
    parser.add_argument(
        "--results", type=Path, default=None, help="default benchmarks/results/aloha_<obs-type>_<task>.json"
    )
    add_flags(parser, int, episodes=50)
    parser.add_argument(
        "--repeats",
        type=parse_ints,
        default=None,
        help="pilot: candidate action repeats k (default 5,10; camera: 10)",
    )
    parser.add_argument(
        "--pilot-budgets",
        type=parse_ints,
        default=None,
        help="pilot: steps, tried in order (default 4000,8000,16000; camera: 4000,8000, where a step "
        "costs 1.1-1.3 s and 8,000 fill the 3 h a camera arm may train)",
    )
    add_flags(parser, int, pilot_episodes=20, pilot_seed=200000)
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
    add_flags(parser, int, layers=4, dim=128, heads=4, inference_steps=16, batch_size=64)
    add_flags(parser, float, lr=1e-4)
    add_flags(parser, int, warmup=500, seed=1000)
    parser.add_argument(
        "--checkpoints", type=int, default=5, help="evenly spaced checkpoints per run (learning curve)"
    )
    add_flags(parser, int, eval_episodes=50)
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
    add_flags(parser, int, extra_eval_seed=300000)
    parser.add_argument(
        "--heldout-episodes",
        type=int,
        default=20,
        help="expert demonstrations recorded apart from the training data (env seeds --heldout-seed..) for "
        "the sketch error of every PAM checkpoint; 0 skips it",
    )
    add_flags(parser, int, heldout_seed=5000)
    parser.add_argument(
        "--sketch-stride", type=int, default=2, help="sketch error: every n-th frame an anchor"
    )
    add_flags(parser, int, eval_batch=10, eval_seed=100000, episode_seconds=8)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument(
        "--amp",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="autocast in training; default: on CUDA, and on a CPU only where it has native bf16 (AMX, AVX512-BF16)",
    )
    parser.add_argument(
        "--train-cli", default="lerobot-pam-train", help="lerobot-pam-train, or lerobot-train"
    )
    parser.add_argument("--parallel", type=int, default=2, help="pilot runs side by side")
    parser.add_argument(
        "--device",
        default="cpu",
        help="--policy.device of training and evaluation (cuda: the GPU command, BENCHMARKS.md)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=0,
        help="trainings + evaluations at once (default: one per arm; more where cores are free, a GPU machine's 16)",
    )
    add_flags(parser, int, num_workers=0)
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
        help="export the final checkpoints of --arms to benchmarks/checkpoints/ with their commands",
    )
    parser.add_argument(
        "--ship-name",
        default=None,
        help="--ship: the folder under benchmarks/checkpoints/ (default aloha_<obs-type>_<task>)",
    )
    args = parser.parse_args()
    if args.amp is None:
        args.amp = autocast_pays(args.device)
    camera = args.obs_type == "camera"
    args.repeats = args.repeats or ([10] if camera else [5, 10])
    args.pilot_budgets = args.pilot_budgets or ([4000, 8000] if camera else [4000, 8000, 16000])
    args.pilot_arms = (args.pilot_arms or ("pam,action_only" if camera else "action_only")).split(",")
    unknown = [arm for arm in args.pilot_arms if arm not in ARMS]
    if unknown:
        parser.error(f"unknown --pilot-arms {unknown}; choose from {list(ARMS)}")
    if camera and not (args.crop[0] <= args.image_size[0] and args.crop[1] <= args.image_size[1]):
        parser.error(f"--crop {size_flag(args.crop)} does not fit --image-size {size_flag(args.image_size)}")
    if args.smoke:
        args.episodes, args.repeats, args.pilot_budgets, args.pilot_episodes = 2, [5, 10], [5, 10], 2
        args.warmup, args.checkpoints, args.layers, args.dim, args.heads = 1, 5, 2, 64, 2
        args.inference_steps, args.batch_size, args.eval_episodes, args.curve_episodes = 4, 4, 2, 1
        args.eval_batch, args.episode_seconds, args.heldout_episodes = 2, 1, 2
    suffix = f"{args.obs_type}_{args.task}_smoke" if args.smoke else f"{args.obs_type}_{args.task}"
    args.work_dir = args.work_dir or REPO / "bench_runs" / f"aloha_{suffix}"
    args.results = args.results or REPO / "benchmarks" / "results" / f"aloha_{suffix}.json"
    return args


def audit_summary(audit: dict) -> dict:
    """The results' record of one audit: its delta step, recommendation and error per M."""
    return {
        "delta_step": audit["delta_step"],
        "recommended": audit["recommended_num_control_points"],
        "rows": {str(r["num_control_points"]): round(r["normalized_error"], 4) for r in audit["candidates"]},
    }


def run(args) -> None:
    """All stages (each resumes where it stopped), then the report."""
    arms = args.arms.split(",")
    unknown = [arm for arm in arms if arm not in ARMS]
    if unknown:
        raise SystemExit(f"Unknown arms {unknown}; choose from {list(ARMS)}.")
    if (args.repeat is None) != (args.steps is None):
        raise SystemExit("--repeat and --steps skip the pilot together; give both or neither.")
    if args.checkpoints < 5 and not args.smoke:
        raise SystemExit("--checkpoints must be >= 5 (the learning curve).")
    args.work_dir.mkdir(parents=True, exist_ok=True)
    lock = lock_out_dir(args.work_dir, "bench_aloha_state.py", "--work-dir")  # noqa: F841 (held until exit)
    start = time.time()
    repeats = [args.repeat] if args.repeat is not None else args.repeats
    datas = {k: ensure_data(args, k) for k in repeats}
    audits = {k: audit(args, k) for k in repeats}
    update_results(args.results, audit={f"k{k}": audit_summary(a) for k, a in audits.items()})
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
    cores = threading.BoundedSemaphore(jobs_at_once(args))
    with ThreadPoolExecutor(max_workers=len(arms)) as pool:
        futures = [pool.submit(run_arm, arm, args, repeat, steps, num_control_points, cores) for arm in arms]
        for future in futures:
            future.result()
    update_results(args.results, wall_s_last_invocation=round(time.time() - start))
    report_state(args.results)


def main() -> None:
    args = parse_args()
    if args.report:
        return report_state(args.results)
    if args.ship:
        return ship(args)
    run(args)


if __name__ == "__main__":
    main()
