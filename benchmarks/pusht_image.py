"""Image Push-T on a CPU (issue 35): the pilot that picks the encoder, and the main runs of the shipped recipe.

Every run is the recipe's command, ``lerobot-pam-train --config_path=src/lerobot_pam/recipes/
pusht_image_cpu.json --policy.use_amp=auto --output_dir=...`` (the action-only arm adds
``--policy.use_sketch=false``), trained from the pixels of all 206 Push-T demonstrations (96 x 96
camera + agent xy; ``lerobot-pam-port-pusht --obs-type pixels_agent_pos``).

- ``--pilot``: each candidate encoder (``--candidates``, flag overrides of the recipe) trains both
  arms for ``--pilot-steps`` (its own warm-up and cosine), and every checkpoint is evaluated with
  ``lerobot-eval`` on 50 initial conditions (env seeds 100000-100049).
- main (default): the recipe as shipped, both arms; every checkpoint on the same 50, the final one
  on 200 paired initial conditions (env seeds 300000-300199).

Runs train ``--parallel`` at a time: in the pilot 2 (both arms side by side, one torch thread
each: more steps an hour in all than one two-thread run after the other), in the main runs 1
(each arm owns both cores, so its wall time is what a user's run takes; one arm fits a 3-hour
session). A checkpoint's training wall time counts from its run's start (imports, data,
statistics, compile) to the checkpoint on disk, with its twin beside it when ``--parallel`` is 2.
A main run (``--parallel`` 1) evaluates each saved checkpoint on the 50 while it trains, the training
paused meanwhile (``harness/pause.py``: the pause is left out of its wall times), and records its curve
so far (``"train_wall_s": null`` until it has trained), so a session that ends mid-run commits it.
Resumable: rerun the same command; finished runs and evaluations are kept (``bench_runs/pusht_image``).

    python benchmarks/pusht_image.py --pilot            # the encoder pilot, both arms per candidate
    python benchmarks/pusht_image.py --arms pam         # a main run (2-3 h on 2 AVX2 cores, its evaluations in)
    python benchmarks/pusht_image.py --arms action_only # its twin; without --arms: both, one after the other
    python benchmarks/pusht_image.py --report           # tables and the figure from the results
    python benchmarks/pusht_image.py --ship             # final checkpoints -> benchmarks/checkpoints/pusht_image/
                                                        # (the recipe's length; an earlier one's: pusht_image_12000steps/)
    python benchmarks/pusht_image.py --arms pam --from-shipped  # its final 200 from the shipped export
    python benchmarks/pusht_image.py --arms pam --candidate w32_96px_obs1 --steps 15000  # another encoder's main
                                                        # run, its own key (main/<candidate>_<steps>...), not shipped
    python benchmarks/pusht_image.py --arms pam --continue-shipped --steps 4000   # train on from the shipped
                                                        # checkpoint, its own cosine (--lr, --warmup); not shipped
    python benchmarks/pusht_image.py --arms pam --continue-shipped --steps 4000 --candidate w32_96px_obs1
                                                        # the same, the encoder fed the candidate's input

A run is recorded in the results file after each evaluation (a main run's from its first saved
checkpoint on), so a session that ends part-way commits what it measured. Ship a run's final checkpoint as soon as it
is trained (the row comes later: ``"expected": null`` until the 200 are measured); a later session on
another machine, where ``bench_runs/`` is gone, measures the 200 on the shipped export with
``--from-shipped`` (the same EMA weights) and ``--ship`` writes the row into its reproduce.json.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from harness.cli import as_typed, make_parser, parse_list
from harness.early import EarlyEvaluations, checkpoint_saved
from harness.evals import cached_eval, eval_record
from harness.machine import auto_precision, cpu_tag
from harness.pause import paused
from harness.pusht import ZARR, paired_cells
from harness.pusht import eval_command as pusht_eval_command
from harness.report import ARM_COLORS, fmt, markdown_table, pyplot, save_figure, signed
from harness.results import load_results, read_json, set_result, update_results, write_json
from harness.runs import (
    BIN,
    REPO,
    checkpoint_dir,
    checkpoint_steps,
    lock_out_dir,
    record_checkpoints,
    resolve_cli,
    run_wall_times,
    say,
    train_timed,
)
from harness.ship import REPRODUCE_FILE, export_checkpoint, measured_on
from harness.stats import stratified_paired_difference

from lerobot_pam.precision import cpu_name

RECIPE = Path("src/lerobot_pam/recipes/pusht_image_cpu.json")  # relative to the repository root
DATA_ROOT = REPO / "data" / "pusht"  # the recipe's --dataset.root
REPO_ID = "local/pusht"
OBS_TYPE = "pixels_agent_pos"
ARM_FLAGS = {"pam": [], "action_only": ["--policy.use_sketch=false"]}
# Candidate encoders of the pilot: flag overrides of the recipe (which ships the one chosen). The
# full-width ResNet18 is not in the default pilot: 2.2x the step and a 52 MB checkpoint (over 25 MB).
CANDIDATES = {
    "w32_64px_obs1": [],
    "w32_64px_obs2": ["--policy.n_obs_steps=2"],
    "r18_64px_obs1": ["--policy.vision_backbone_width=64"],
    # the native 96 x 96 frames, 84 x 84 crops (the paper's input; the camera ALOHA recipe's kind)
    "w32_96px_obs1": ["--policy.resize_shape=null", "--policy.crop_shape=[84,84]"],
}
PILOT_CANDIDATES = ["w32_64px_obs1", "w32_64px_obs2"]
TARGETS = (0.6, 0.7)
CURVE_SEED, CURVE_EPISODES = 100000, 50
FINAL_SEED, FINAL_EPISODES = 300000, 200
RESULTS = REPO / "benchmarks" / "results" / "pusht_image.json"
SHIP_DIR = REPO / "benchmarks" / "checkpoints" / "pusht_image"
SHIPPED_KEYS = ("avg_max_reward", "pc_success", "n", "first_env_seed", "max_rewards", "successes")


def recipe() -> dict:
    return read_json(REPO / RECIPE)


def train_command(cli: str, arm: str, output_dir: Path, extra: list[str] = ()) -> list[str]:
    """The recipe's command for `arm`, writing to `output_dir`, with `extra` flags (a candidate, a length)."""
    return [
        cli,
        f"--config_path={RECIPE}",
        "--policy.use_amp=auto",
        *ARM_FLAGS[arm],
        f"--output_dir={output_dir}",
        *extra,
    ]


def eval_command(checkpoint: Path, out: Path, episodes: int, seed: int, batch: int) -> list[str]:
    """`lerobot-eval` of an image Push-T checkpoint on `episodes` initial conditions from env seed `seed`."""
    return pusht_eval_command(str(BIN / "lerobot-eval"), checkpoint, out, episodes, batch, seed, OBS_TYPE)


def ensure_pixels() -> float | None:
    """Port the pixel Push-T data into DATA_ROOT if absent; the port's wall time (None when already there)."""
    if (DATA_ROOT / "meta" / "info.json").exists():
        return None
    from lerobot_pam.datasets import port_pusht

    if not ZARR.exists():
        raise SystemExit(f"Need the Push-T zarr at {ZARR} (or an already ported dataset at {DATA_ROOT}).")
    start = time.time()
    port_pusht(ZARR, REPO_ID, DATA_ROOT, obs_type=OBS_TYPE)
    return time.time() - start


# ── Runs ─────────────────────────────────────────────────────────────────────────────────


def plan(args) -> list[dict]:
    """The runs to make: (key, arm, run dir, flags, steps, save_freq) per arm and candidate."""
    spec = recipe()
    if args.pilot:
        steps, save_freq = args.pilot_steps, args.pilot_save_freq
        length = [f"--steps={steps}", f"--save_freq={save_freq}"]
        cells = [(f"pilot/{name}_{steps}steps", CANDIDATES[name] + length) for name in args.candidates]
    else:
        steps, save_freq = args.steps or spec["steps"], args.save_freq or spec["save_freq"]
        # another length than the recipe's is its own run (key), its cosine over its own steps
        length = (
            []
            if (steps, save_freq) == (spec["steps"], spec["save_freq"])
            else [f"--steps={steps}", f"--save_freq={save_freq}"]
        )
        # a candidate encoder's main run is its own run (key), beside the recipe's
        name = f"{args.candidate}_{recipe_tag(steps)}" if args.candidate else recipe_tag(steps)
        if args.continue_shipped:  # on from the shipped checkpoint, under a candidate's input if one is named
            name = (
                f"continued_{args.candidate + '_' if args.candidate else ''}{recipe_tag(steps)}_lr{args.lr:g}"
            )
        cells = [(f"main/{name}", (CANDIDATES[args.candidate] if args.candidate else []) + length)]
    runs = []
    for base, flags in cells:
        for arm in args.arms:
            key = f"{base}/{cpu_tag()}_{auto_precision()}/seed{args.seed}/{arm}"
            run_dir = args.out / key.replace("/", "_")
            seed = [] if args.seed == spec["seed"] else [f"--seed={args.seed}"]
            start, continues = continue_flags(arm, args) if args.continue_shipped else ([], None)
            runs.append(
                dict(
                    key=key,
                    arm=arm,
                    run_dir=run_dir,
                    flags=flags + start + seed,
                    steps=steps,
                    save_freq=save_freq,
                    continues=continues,
                )
            )
    return runs


def continue_flags(arm: str, args) -> tuple[list[str], str]:
    """The flags that train on from `arm`'s shipped checkpoint (its EMA weights: LeRobot's fine-tuning path,
    the average restarted from them), under a warm-up and cosine of its own over --steps, peaking at --lr;
    and the run that checkpoint comes from."""
    shipped = ship_dir(arm)
    reproduce = read_json(shipped / REPRODUCE_FILE)
    if reproduce is None:
        raise SystemExit(
            f"--continue-shipped: no shipped {arm} checkpoint at {shipped}; train the recipe first."
        )
    return [
        f"--policy.path={shipped.relative_to(REPO)}",
        "--policy.use_ema=true",
        f"--policy.optimizer_lr={args.lr:g}",
        f"--policy.scheduler_warmup_steps={args.warmup}",
    ], reproduce["run"]


def recipe_tag(steps: int | None = None) -> str:
    """A main run's name: its steps (the recipe's unless given) and batch."""
    spec = recipe()
    return f"{steps or spec['steps']}steps_b{spec['batch_size']}"


def train_and_evaluate(run: dict, args, cli: str, threads: int) -> None:
    """Train one run (resuming), then evaluate each checkpoint, recording the run in the results file after
    training and after each evaluation (a session that ends mid-way keeps what it measured). A main run that
    owns every core (--parallel 1) evaluates each saved checkpoint while it trains, paused meanwhile (the
    pause kept out of its wall times), so its curve is on record as it grows.
    --from-shipped, with the run's directory gone: only the final evaluation, of its shipped checkpoint."""
    if args.from_shipped and not args.pilot and not (run["run_dir"] / "checkpoints").exists():
        evaluate_shipped(run, args, threads)
        return
    command = train_command(cli, run["arm"], run["run_dir"], run["flags"])
    continued = {"continues": run["continues"]} if run.get("continues") else {}  # its steps add to that run's
    record = {
        "arm": run["arm"],
        "cpu": cpu_name(),
        "cpu_tag": cpu_tag(),
        "precision": auto_precision(),
        "threads": threads,
        "parallel": args.parallel,
        "command": as_typed(command),
        "steps": run["steps"],
        "train_wall_s": None,  # until the run has trained
        **continued,
        "checkpoints": load_results(args.results).get("runs", {}).get(run["key"], {}).get("checkpoints", {}),
    }
    steps = checkpoint_steps(run["steps"], run["save_freq"])

    def curve_point(step: int) -> None:
        record_checkpoints(run["run_dir"])  # a checkpoint saved while the driver looks is timed now
        walls = run_wall_times(run["run_dir"])
        record["checkpoints"][str(step)] = {
            "train_wall_s": round(walls[step], 1),
            **evaluate(run, checkpoint_of(run, step), step, args.curve_episodes, CURVE_SEED, args, threads),
        }
        set_result(args.results, ["runs", run["key"]], record)

    def saved(step: int) -> bool:
        return checkpoint_saved(run["run_dir"], step)

    def training_paused():
        return paused(f"pusht_image.py: evaluating a saved checkpoint of {run['key']}", under=run["run_dir"])

    say(f"{run['key']}: training ({as_typed(command)})")
    alone = args.parallel == 1  # a twin side by side would go on training through the evaluation
    with EarlyEvaluations(steps[:-1] if alone else [], saved, curve_point, training_paused):
        train_timed(run["run_dir"], run["steps"], command, cli, threads)
    record["train_wall_s"] = round(run_wall_times(run["run_dir"])[run["steps"]], 1)
    set_result(args.results, ["runs", run["key"]], record)
    for step in steps:
        curve_point(step)
    last = record["checkpoints"][str(run["steps"])]
    say(
        f"{run['key']}: coverage {last['avg_max_reward']:.3f} on the curve ICs after {record['train_wall_s'] / 60:.1f} min"
    )
    if not args.pilot:
        final = checkpoint_of(run, run["steps"])
        record["final"] = evaluate(run, final, run["steps"], FINAL_EPISODES, FINAL_SEED, args, threads)
        set_result(args.results, ["runs", run["key"]], record)


def checkpoint_of(run: dict, step: int) -> Path:
    return checkpoint_dir(run["run_dir"], step) / "pretrained_model"


def evaluate(run: dict, checkpoint: Path, step: int, episodes: int, seed: int, args, threads: int) -> dict:
    out = args.out / "evals" / run["run_dir"].name / f"{step:06d}_n{episodes}_s{seed}"
    say(f"{run['key']}: evaluating step {step} on {episodes} episodes")
    command = eval_command(checkpoint, out, episodes, seed, args.eval_batch)
    info, wall = cached_eval(command, out, out.parent / "eval.log", threads)
    return eval_record(info, wall, seed)


# ── Shipping ─────────────────────────────────────────────────────────────────────────────


def ship_dir(arm: str) -> Path:
    return SHIP_DIR / arm


def main_records(args) -> dict[str, dict]:
    """The recorded main runs of the shipped recipe for `args.arms` and `args.seed`, whatever CPU trained them."""
    runs = load_results(args.results).get("runs", {})
    base = f"main/{recipe_tag()}/"
    return {
        key: run
        for key, run in runs.items()
        if key.startswith(base)
        and run["arm"] in args.arms
        and key.endswith(f"/seed{args.seed}/{run['arm']}")
        and run["train_wall_s"] is not None  # trained, not a run still training
    }


def evaluate_shipped(run: dict, args, threads: int) -> None:
    """The final evaluation of a main run trained in an earlier session (its directory gone with its machine),
    from its shipped checkpoint: the EMA weights its final checkpoint evaluates with. The shipped folder names
    its run, which may have trained on another CPU kind; the evaluating CPU is recorded with the row."""
    shipped = ship_dir(run["arm"])
    reproduce = read_json(shipped / REPRODUCE_FILE)
    record = None if reproduce is None else main_records(args).get(reproduce["run"])
    if record is None:
        raise SystemExit(
            f"--from-shipped: no shipped {run['arm']} checkpoint of this recipe and seed with a recorded run at "
            f"{shipped}; train it instead (drop --from-shipped)."
        )
    if "final" not in record:
        final = evaluate(run, shipped, run["steps"], FINAL_EPISODES, FINAL_SEED, args, threads)
        record["final"] = {**final, "evaluated_on": f"{cpu_name()} ({cpu_tag()}), shipped checkpoint"}
        set_result(args.results, ["runs", reproduce["run"]], record)


def ship(args) -> None:
    """Each main run's final checkpoint exported (EMA only) to benchmarks/checkpoints/pusht_image/<arm>, with
    reproduce.json: the train and eval commands, and the final row once it is measured ("expected": null
    before). A run whose directory is gone keeps its export; only its reproduce.json is brought up to date."""
    for key, record in main_records(args).items():
        arm = record["arm"]
        dest = ship_dir(arm)
        pretrained = checkpoint_dir(args.out / key.replace("/", "_"), record["steps"]) / "pretrained_model"
        shipped_run = read_json(dest / REPRODUCE_FILE, {}).get("run")
        if not pretrained.exists() and shipped_run != key:
            say(f"{key}: its final checkpoint is gone and {dest} ships {shipped_run}; skipped")
            continue
        final = record.get("final")
        shown = dest.relative_to(REPO) if dest.is_relative_to(REPO) else dest
        eval_out = Path("outputs") / "eval" / f"pusht_image_{arm}"
        user_out = Path("outputs") / "pusht_image" / arm
        seed = [] if args.seed == recipe()["seed"] else [f"--seed={args.seed}"]
        reproduce = {
            "run": key,
            "step": record["steps"],
            "recipe": str(RECIPE),
            "measured_on": measured_on(
                {"cpu": f"{record['cpu']} ({record['cpu_tag']})", "threads": record["threads"]},
                use_amp=record["precision"] == "bf16",
            ),
            "train_command": as_typed(train_command("lerobot-pam-train", arm, user_out, seed)),
            "train_wall_s": record["train_wall_s"],
            "eval_command": as_typed(
                pusht_eval_command(
                    "lerobot-eval", shown, eval_out, FINAL_EPISODES, args.eval_batch, FINAL_SEED, OBS_TYPE
                )
            ),
            "expected": None if final is None else {k: final[k] for k in SHIPPED_KEYS},
        }
        if pretrained.exists():
            export_checkpoint(pretrained, dest, reproduce)
        else:
            write_json(dest / REPRODUCE_FILE, reproduce)
        size = (dest / "model.safetensors").stat().st_size / 1e6
        replaced = f", in place of {shipped_run}" if shipped_run not in (None, key) else ""
        say(
            f"{key}: shipped to {shown} ({size:.1f} MB{replaced}), final row {'pending' if final is None else 'in'}"
        )


# ── Report ───────────────────────────────────────────────────────────────────────────────


def run_label(key: str) -> str:
    """A run's name in the tables and the figure: its cell (main/20000steps_b64, ...), and its training seed
    where that is not the recipe's (seed 1's run of the recipe is not its seed-0 row)."""
    base, _, seed, _ = key.rsplit("/", 3)
    return base if seed == f"seed{recipe()['seed']}" else f"{base}, {seed.replace('seed', 'seed ')}"


def curve(run: dict) -> list[tuple[int, dict]]:
    return sorted(((int(s), c) for s, c in run["checkpoints"].items()), key=lambda p: p[0])


def time_to(run: dict, target: float) -> float | None:
    """Training minutes to the first checkpoint at coverage >= `target` on the 50."""
    reached = [c for _, c in curve(run) if c["avg_max_reward"] >= target]
    return reached[0]["train_wall_s"] / 60 if reached else None


def run_rows(runs: dict) -> list[list[str]]:
    rows = []
    for key, run in runs.items():
        points = curve(run)
        if not points:  # trained, no checkpoint evaluated yet
            continue
        last = points[-1][1]
        final = run.get("final")
        trained = run["train_wall_s"] is not None  # else still training: its curve so far
        wall, done = (run["train_wall_s"], run["steps"]) if trained else (last["train_wall_s"], points[-1][0])
        rows.append(
            [
                run_label(key),
                "PAM" if run["arm"] == "pam" else "action-only",
                f"{run['cpu']} ({run['cpu_tag']}, {run['precision']}, {run['threads']} thr x {run['parallel']})",
                str(run["steps"]) if trained else f"{done} of {run['steps']} (training)",
                f"{wall / done:.2f}",
                f"{wall / 60:.0f}",
                *(fmt(time_to(run, t), ".0f") for t in TARGETS),
                f"{max(c['avg_max_reward'] for _, c in points):.3f}",
                f"{last['avg_max_reward']:.3f} / {last['pc_success']:.0f}%",
                "-" if final is None else f"{final['avg_max_reward']:.3f} / {final['pc_success']:.1f}%",
            ]
        )
    return rows


def paired_rows(runs: dict) -> list[list[str]]:
    """PAM - action-only on the final checkpoints' 200 (main) or, before both have one (a pilot, a run still
    training), on the 50 at the last step both arms evaluated: equal steps, never one arm's later checkpoint."""
    rows = []
    for key, run in runs.items():
        twin = runs.get(key.rsplit("/", 1)[0] + "/action_only")
        if run["arm"] != "pam" or twin is None:
            continue
        if "final" in run and "final" in twin:
            pam, ao, which = run["final"], twin["final"], "final"
        else:
            common = sorted(set(run["checkpoints"]) & set(twin["checkpoints"]), key=int)
            if not common:
                continue
            pam, ao = run["checkpoints"][common[-1]], twin["checkpoints"][common[-1]]
            which = f"step {int(common[-1]):,}"
        rows.append([run_label(key), f"{pam['n']} ({which})", *paired_cells(pam, ao)])
    return rows


def continued_rows(runs: dict) -> list[list[str]]:
    """A run trained on from a shipped checkpoint against that checkpoint's own run, on the final 200."""
    rows = []
    for key, run in runs.items():
        base = runs.get(run.get("continues", ""))
        if base is None or "final" not in run or "final" not in base:
            continue
        label = f"{run_label(key)} − {run_label(run['continues'])}"
        rows.append(
            [
                label,
                "PAM" if run["arm"] == "pam" else "action-only",
                *paired_cells(run["final"], base["final"]),
            ]
        )
    return rows


def seed_rows(runs: dict) -> list[list[str]]:
    """Each cell trained with more than one seed, on the final 200: per arm, each seed's coverage and their
    mean (every seed weighs the same); and PAM - action-only pooled over the seeds both arms have (the mean of
    the seeds' paired differences, its interval bootstrapped within each seed: evaluation noise, not the
    spread between seeds)."""
    finals: dict[str, dict[str, dict[tuple[int, str], dict]]] = {}  # cell -> arm -> (seed, cpu) -> final
    for key, run in runs.items():
        if "final" in run and "continues" not in run:
            base, machine, seed, arm = key.rsplit("/", 3)
            finals.setdefault(base, {}).setdefault(arm, {})[(int(seed.removeprefix("seed")), machine)] = run[
                "final"
            ]
    rows = []
    for base, arms in finals.items():
        for arm, seeds in arms.items():
            if len(seeds) < 2:
                continue
            names = sorted(seeds)
            rows.append(
                [
                    base,
                    "PAM" if arm == "pam" else "action-only",
                    ", ".join(str(seed) for seed, _ in names),
                    ", ".join(f"{seeds[s]['avg_max_reward']:.3f}" for s in names),
                    f"{np.mean([seeds[s]['avg_max_reward'] for s in names]):.3f}",
                    f"{np.mean([seeds[s]['pc_success'] for s in names]):.1f}",
                ]
            )
        both = sorted(set(arms.get("pam", {})) & set(arms.get("action_only", {})))
        if len(both) < 2:
            continue
        pam, ao = arms["pam"], arms["action_only"]
        coverage = stratified_paired_difference(
            [(np.asarray(pam[s]["max_rewards"]), np.asarray(ao[s]["max_rewards"])) for s in both]
        )
        success = stratified_paired_difference(  # in points
            [(100.0 * np.asarray(pam[s]["successes"]), 100.0 * np.asarray(ao[s]["successes"])) for s in both]
        )
        rows.append(
            [
                base,
                "PAM − action-only (paired, pooled)",
                ", ".join(str(seed) for seed, _ in both),
                signed(coverage),
                "",
                signed(success, digits=1),
            ]
        )
    return rows


def plot(runs: dict, path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    styles, markers = ["-", "--", ":", "-."], ["o", "s", "^", "x"]  # one (style, marker) per recipe: 16 apart
    bases = sorted({run_label(key) for key in runs})
    cpus = {run["cpu"] for run in runs.values()}  # minutes are one machine's: name it where they mix
    for key, run in runs.items():
        base = run_label(key)
        points = curve(run)
        if not points or "continues" in run:  # a continued run's minutes start at its base run's end
            continue
        label = f"{'PAM' if run['arm'] == 'pam' else 'action-only'}, {base}"
        if len(cpus) > 1:
            label += f" ({run['cpu']})"
        ax.plot(
            [c["train_wall_s"] / 60 for _, c in points],
            [c["avg_max_reward"] for _, c in points],
            label=label,
            color=ARM_COLORS[run["arm"]],
            linestyle=styles[bases.index(base) % len(styles)],
            marker=markers[bases.index(base) // len(styles) % len(markers)],
            ms=3,
        )
    for target in TARGETS:
        ax.axhline(target, color="grey", linestyle="--", linewidth=1)
    ax.set_xlabel("training wall time from the run's start (min)")
    ax.set_ylabel("coverage (avg max reward), 50 initial conditions")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Image Push-T on a CPU: coverage against training time")
    save_figure(fig, path)


def report(path: Path) -> None:
    runs = load_results(path).get("runs", {})
    if not runs:
        raise SystemExit(f"{path} holds no runs yet; run this script without --report first.")
    header = [
        "run", "arm", "CPU (kind, precision, threads x runs side by side)", "steps", "s/step (wall)",
        "train min", "min to 0.6", "min to 0.7", "best on 50", "last on 50 (cov / success)", "final on 200",
    ]  # fmt: skip
    print("\n".join(markdown_table(header, "lllrrrrrrrr", run_rows(runs))))
    print()
    header = ["run", "ICs", "coverage PAM - AO [95%]", "success PAM - AO, points [95%]", "McNemar p"]
    print("\n".join(markdown_table(header, "lrrrr", paired_rows(runs))))
    continued = continued_rows(runs)
    if continued:
        print()
        header = [
            "continued − its start, on the 200",
            "arm",
            "coverage [95%]",
            "success, points [95%]",
            "McNemar p",
        ]
        print("\n".join(markdown_table(header, "llrrr", continued)))
    seeds = seed_rows(runs)
    if seeds:
        print()
        header = [
            "run, on the 200",
            "arm",
            "seeds",
            "coverage, each seed",
            "coverage, mean of seeds",
            "success % (mean of seeds; paired: points [95%])",
        ]
        print("\n".join(markdown_table(header, "lllrrr", seeds)))
    for key, run in runs.items():
        cells = ", ".join(
            f"{s}: {c['avg_max_reward']:.3f} @ {c['train_wall_s'] / 60:.0f} min" for s, c in curve(run)
        )
        print(f"\n{key}: {cells}")
    plot(runs, path.with_suffix(".png"))


# ── Entry point ──────────────────────────────────────────────────────────────────────────


def parse_args():
    parser = make_parser(__doc__)
    parser.add_argument("--pilot", action="store_true", help="the encoder pilot instead of the main runs")
    parser.add_argument("--candidates", type=parse_list, default=PILOT_CANDIDATES)
    parser.add_argument("--pilot-steps", type=int, default=2000)
    parser.add_argument("--pilot-save-freq", type=int, default=1000)
    parser.add_argument("--arms", type=parse_list, default=["pam", "action_only"])
    parser.add_argument(
        "--candidate",
        default=None,
        help="main runs: a candidate encoder's flags on top of the recipe (its own run, never shipped)",
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="main runs: this many steps (the cosine over them), not the recipe's",
    )
    parser.add_argument(
        "--save-freq",
        type=int,
        default=None,
        help="main runs: a checkpoint (and its curve point) every N steps",
    )
    parser.add_argument(
        "--continue-shipped",
        action="store_true",
        help="main runs: train each arm on from its shipped checkpoint for --steps more (own warm-up and cosine)",
    )
    parser.add_argument("--lr", type=float, default=1e-4, help="--continue-shipped: the cosine's peak")
    parser.add_argument("--warmup", type=int, default=100, help="--continue-shipped: warm-up steps")
    parser.add_argument("--seed", type=int, default=None, help="training seed (default: the recipe's)")
    parser.add_argument(
        "--parallel",
        type=int,
        default=None,
        help="runs trained side by side (default: 2 in the pilot, 1 in main)",
    )
    parser.add_argument("--eval-batch", type=int, default=50)
    parser.add_argument(
        "--curve-episodes", type=int, default=CURVE_EPISODES, help="initial conditions per checkpoint"
    )
    parser.add_argument("--out", type=Path, default=REPO / "bench_runs" / "pusht_image")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--report", action="store_true", help="only print the tables and draw the figure")
    parser.add_argument(
        "--ship",
        action="store_true",
        help="only export the main runs' final checkpoints (with reproduce.json)",
    )
    parser.add_argument(
        "--from-shipped",
        action="store_true",
        help="a main run whose directory is gone (another machine): its final evaluation from its shipped checkpoint",
    )
    args = parser.parse_args()
    if args.seed is None:
        args.seed = recipe()["seed"]
    candidates = set(args.candidates) | ({args.candidate} if args.candidate else set())
    unknown = (set(args.arms) - set(ARM_FLAGS)) | (candidates - set(CANDIDATES))
    if unknown:
        parser.error(
            f"unknown arms or candidates {sorted(unknown)}: arms {list(ARM_FLAGS)}, candidates {list(CANDIDATES)}"
        )
    if args.parallel is None:
        args.parallel = 2 if args.pilot else 1
    if args.parallel < 1:
        parser.error("--parallel must be >= 1")
    if args.pilot and (args.ship or args.from_shipped):
        parser.error("--ship and --from-shipped are for the main runs; drop --pilot")
    if args.candidate and (args.pilot or args.ship or args.from_shipped):
        parser.error(
            "--candidate names a main run's encoder; the pilot's are --candidates, and only the recipe ships"
        )
    if args.continue_shipped and (args.pilot or args.ship or args.from_shipped or not args.steps):
        parser.error(
            "--continue-shipped is a main run of --steps more steps of the recipe (or of a --candidate); "
            "drop the other modes"
        )
    if args.pilot and (args.steps or args.save_freq):
        parser.error(
            "--steps and --save-freq are the main runs'; the pilot's are --pilot-steps, --pilot-save-freq"
        )
    if any(n is not None and n < 1 for n in (args.steps, args.save_freq)):
        parser.error("--steps and --save-freq must be positive")
    if (args.ship or args.from_shipped) and (args.steps or args.save_freq):
        parser.error(
            "--ship and --from-shipped take the shipped recipe's run; to ship a longer one, set its steps in "
            "pusht_image_cpu.json"
        )
    return args


def main() -> None:
    args = parse_args()
    if args.report:
        report(args.results)
        return
    if args.ship:
        ship(args)
        return
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    lock = lock_out_dir(args.out, "pusht_image.py")  # noqa: F841 (held while the driver runs)
    port_s = ensure_pixels()
    if port_s is not None:
        say(f"ported pixel Push-T to {DATA_ROOT} in {port_s:.0f} s")
    update_results(
        args.results,
        protocol={
            "recipe": str(RECIPE),
            "recipe_spec": recipe(),
            "candidates": CANDIDATES,
            "curve_eval": f"{CURVE_EPISODES} episodes, env seeds {CURVE_SEED}-{CURVE_SEED + CURVE_EPISODES - 1}",
            "final_eval": f"{FINAL_EPISODES} episodes, env seeds {FINAL_SEED}-{FINAL_SEED + FINAL_EPISODES - 1}",
        },
    )
    cli = resolve_cli("lerobot-pam-train")
    threads = max(1, (os.cpu_count() or 1) // args.parallel)
    start = time.time()
    with ThreadPoolExecutor(max_workers=args.parallel) as pool:
        futures = [pool.submit(train_and_evaluate, run, args, cli, threads) for run in plan(args)]
        for future in futures:
            future.result()
    say(f"done in {(time.time() - start) / 60:.1f} min")
    report(args.results)


if __name__ == "__main__":
    main()
