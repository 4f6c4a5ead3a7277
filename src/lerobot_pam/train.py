"""``lerobot-pam-train``: ``lerobot-train`` reading its data through :class:`FastLeRobotDataset`.

Same flags, same ``main()``, same training loop: this runs ``lerobot.scripts.lerobot_train.main``
with two names bound differently for the duration of the call:

* ``lerobot_train.make_train_eval_datasets`` -> :func:`make_train_eval_datasets` below, which
* calls LeRobot's own ``lerobot.datasets.factory.make_train_eval_datasets`` with the factory's
  ``LeRobotDataset`` bound to :class:`FastLeRobotDataset`, then gives the training dataset
  normalization stats over its own episodes (:func:`use_training_episode_stats`).

Why this is the cleanest mechanism LeRobot 0.6.1 allows: its dataset config
(``DatasetConfig``) is a plain dataclass, not a plugin registry like ``--policy.type``, and
``train()`` builds its datasets inside itself with no parameter to pass one in, so the only seam
is the module-level name ``train()`` looks up at call time. Swapping that name (rather than copying
``train()``, ~400 lines) keeps every flag, ``--resume``/``--config_path``, checkpointing, the
``EpisodeAwareSampler`` and ``accelerate launch`` (each process runs this ``main()``) exactly
LeRobot's; and constructing the dataset through LeRobot's factory (rather than re-implementing it)
keeps its delta-timestamp resolution, eval split, ImageNet stats and constructor arguments
(``return_uint8``, ``tolerance_s``, video backend, ...) exactly LeRobot's too. Both bindings are
seams of :mod:`lerobot_pam.seams` (``TRAIN_MAKE_DATASETS``, ``FACTORY_DATASET_CLASS``), scoped to
the call and restored on exit; a later LeRobot without those names is an error naming them. A streaming dataset
(``--dataset.streaming=true``) is refused before anything is read, with the reason
(:data:`lerobot_pam.training_checks.STREAMING_REFUSAL`); plain ``lerobot-train`` refuses it the same way.
The LeRobot version is checked first: the reader uses internals of the supported versions. The
parsed ``TrainPipelineConfig`` that LeRobot passes ``make_train_eval_datasets`` is handed to PAM's
checks (:func:`lerobot_pam.run_context.hand_over`) for the rest of the run: the subset and streaming
refusals and the fine-tune refit read it directly, whatever launched this process.

Run it like ``lerobot-train``: ``lerobot-pam-train --policy.type=pam --dataset.repo_id=... ...``,
or under accelerate: ``accelerate launch -m lerobot_pam.train ...`` (README, "More than one GPU").

One flag value is added: ``--policy.use_amp=auto`` becomes ``true`` where autocast pays (a CUDA device,
or a CPU with native bf16: AMX or AVX512-BF16) and ``false`` elsewhere (an AVX2-only CPU, where bf16 is
emulated and a step about 10x slower), before LeRobot parses the command line; ``"use_amp": "auto"`` in
a ``--config_path`` file or a ``--policy.path`` checkpoint's config.json is resolved the same way. The shipped CPU recipes (``lerobot_pam/recipes``) are
meant to run with it.

One flag is PAM's own, taken off the command line before LeRobot parses it: ``--budget_minutes=N`` fits the
run into N minutes of wall clock from the command's start. The run's first steps, timed, measure the step
here; the rest of the run resumes from their checkpoint with ``--steps`` (the schedule's length) set to what
the budget buys, at most the command's own, and keeps the deadline as it runs: where the machine slows down,
it ends the run earlier at a checkpoint, its lr decayed over the steps left (:mod:`lerobot_pam.budget`;
``budget.json`` in the output directory).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import statistics
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path

import psutil
from lerobot.configs.train import TrainPipelineConfig
from lerobot.scripts import lerobot_train

from lerobot_pam import budget
from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.fast_dataset import FastLeRobotDataset
from lerobot_pam.precision import autocast_pays, cpu_name, native_bf16
from lerobot_pam.run_context import hand_over, release
from lerobot_pam.seams import (
    FACTORY_DATASET_CLASS,
    FACTORY_MAKE_DATASETS,
    TRAIN_MAKE_DATASETS,
    TRAIN_SAVE_CHECKPOINT,
    TRAIN_SHOULD_SAVE,
    TRAIN_UPDATE_POLICY,
    require_supported_lerobot,
)
from lerobot_pam.training_checks import refuse_streaming
from lerobot_pam.training_stats import use_training_episode_stats


def make_train_eval_datasets(cfg: TrainPipelineConfig):
    """LeRobot's ``make_train_eval_datasets`` building :class:`FastLeRobotDataset` s, with training stats.

    The first call of the run (before the policy and its processors are made): ``cfg`` is handed to
    PAM's checks here, so they read this run's config directly, not from LeRobot's frames.
    """
    hand_over(cfg)
    refuse_streaming(cfg)
    with FACTORY_DATASET_CLASS.patched(FastLeRobotDataset):
        train_dataset, eval_dataset = FACTORY_MAKE_DATASETS.resolve()(cfg)
    train_dataset.load_tensors()  # once here, not per DataLoader worker (the eval split's datasets stay lazy)
    use_training_episode_stats(train_dataset)
    logging.info(f"lerobot-pam-train: reading {train_dataset.num_frames} frames with FastLeRobotDataset.")
    return train_dataset, eval_dataset


def _flag_value(argv: list[str], flag: str) -> tuple[int, str] | None:
    """(index, value) of the last ``--flag=value`` or ``--flag value`` in `argv`; None when absent."""
    for i in range(len(argv) - 1, -1, -1):
        if argv[i].startswith(f"{flag}="):
            return i, argv[i].split("=", 1)[1]
        if argv[i] == flag and i + 1 < len(argv):
            return i, argv[i + 1]
    return None


def _without_flag(argv: list[str], index: int) -> list[str]:
    """`argv` without the flag at `index` (``--flag=value``, or ``--flag value``: two items)."""
    return [*argv[:index], *argv[index + (1 if "=" in argv[index] else 2) :]]


def _config_file(argv: list[str]) -> dict:
    """The ``--config_path`` file's contents; {} without one."""
    config = _flag_value(argv, "--config_path")
    if config is not None and Path(config[1]).is_file():
        return json.loads(Path(config[1]).read_text())
    return {}


def _config_file_policy(argv: list[str]) -> dict:
    """The policy config a file gives this run: the ``--config_path`` file's ``policy`` section, else the
    ``--policy.path`` checkpoint's config.json; {} without either."""
    if _flag_value(argv, "--config_path") is not None and _config_file(argv):
        return _config_file(argv).get("policy", {}) or {}
    checkpoint = _flag_value(argv, "--policy.path")
    if checkpoint is not None and (Path(checkpoint[1]) / "config.json").is_file():
        return json.loads((Path(checkpoint[1]) / "config.json").read_text())
    return {}


def _training_device(argv: list[str]) -> str:
    """The device the run will use: --policy.device, else the --config_path file's, else LeRobot's pick."""
    found = _flag_value(argv, "--policy.device")
    if found is not None:
        return found[1]
    device = _config_file_policy(argv).get("device")
    if device:
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_auto_amp(argv: list[str]) -> list[str]:
    """`argv` with ``--policy.use_amp=auto`` replaced by true (CUDA, or a CPU with native bf16) or false.

    ``"use_amp": "auto"`` in the ``--config_path`` file or the ``--policy.path`` checkpoint's config.json,
    with no flag, gets the resolved flag appended (a flag overrides the file before LeRobot decodes it)."""
    found = _flag_value(argv, "--policy.use_amp")
    if found is None and str(_config_file_policy(argv).get("use_amp")).lower() == "auto":
        argv = [*argv, "--policy.use_amp=auto"]
        found = len(argv) - 1, "auto"
    if found is None or found[1].lower() != "auto":
        return argv
    index, _ = found
    device = _training_device(argv)
    use_amp = autocast_pays(device)
    why = f"{cpu_name()}, native bf16: {native_bf16()}" if device == "cpu" else f"device {device}"
    logging.getLogger("lerobot_pam").warning(f"--policy.use_amp=auto -> {str(use_amp).lower()} ({why}).")
    rest = _without_flag(argv, index)
    return [*rest[:index], f"--policy.use_amp={str(use_amp).lower()}", *rest[index:]]


# ── --budget_minutes ─────────────────────────────────────────────────────────────────────


def pop_budget(argv: list[str]) -> tuple[list[str], float | None]:
    """`argv` without ``--budget_minutes`` (LeRobot does not know it), and its value in minutes (None: absent)."""
    found = _flag_value(argv, budget.FLAG)
    if found is None:
        if budget.FLAG in argv:
            raise budget.BudgetError(f"{budget.FLAG} needs a value in minutes, e.g. {budget.FLAG}=60.")
        return argv, None
    index, text = found
    minutes = budget.parse_minutes(text)
    return pop_budget(_without_flag(argv, index))[
        0
    ], minutes  # a repeated flag: the last one counts, none reaches LeRobot


def _run_value(argv: list[str], name: str):
    """A TrainPipelineConfig field for this command: ``--name`` on the command line, else the ``--config_path``
    file's, else LeRobot's default."""
    found = _flag_value(argv, f"--{name}")
    if found is not None:
        return found[1]
    if _config_file(argv).get(name) is not None:
        return _config_file(argv)[name]
    return {field.name: field.default for field in fields(TrainPipelineConfig)}[name]


def _warmup_steps(argv: list[str]) -> int | None:
    """PAM's lr warm-up for this command (``--policy.scheduler_warmup_steps``, the file's, else PamConfig's);
    None for another policy, whose warm-up the first part's check reads from the parsed config."""
    found = _flag_value(argv, "--policy.scheduler_warmup_steps")
    if found is not None:
        return int(found[1])
    policy = _config_file_policy(argv)
    if "scheduler_warmup_steps" in policy:
        return int(policy["scheduler_warmup_steps"])
    kind = _flag_value(argv, "--policy.type")
    if (kind[1] if kind else policy.get("type")) == "pam":
        return PamConfig.scheduler_warmup_steps
    return None


def _refuse_what_a_budget_cannot_plan(argv: list[str]) -> None:
    """Before anything runs: a budget applies to one fresh run on one process, nothing else."""
    if str(_run_value(argv, "resume")).lower() == "true":
        raise budget.BudgetError(
            f"{budget.FLAG} sets a new run's schedule; a resumed run keeps the schedule it started with. "
            f"Leave {budget.FLAG} out to resume."
        )
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise budget.BudgetError(
            f"{budget.FLAG} times one process; under a {os.environ['WORLD_SIZE']}-process launch each would "
            "choose its own step count. Give --steps instead."
        )
    if str(_run_value(argv, "save_checkpoint")).lower() == "false":
        raise budget.BudgetError(
            f"{budget.FLAG} resumes the run from the checkpoint of its first steps; drop --save_checkpoint=false."
        )
    output_dir = _run_value(argv, "output_dir")
    if output_dir is not None and Path(output_dir).is_dir():
        raise budget.BudgetError(
            f"--output_dir {output_dir} exists, and lerobot-train refuses it for a new run. Choose a new "
            "--output_dir, or --resume=true without the budget."
        )


def _refuse_what_the_first_steps_cannot_time(cfg: TrainPipelineConfig, first: int) -> None:
    """The first steps time training alone, inside a schedule that does not yet depend on the total."""
    if cfg.env is not None and cfg.env_eval_freq > 0:
        raise budget.BudgetError(
            f"{budget.FLAG} times training steps; the env evaluations every {cfg.env_eval_freq} steps are not "
            "in it. Add --env_eval_freq=0 and evaluate the checkpoints with lerobot-eval afterwards."
        )
    if cfg.eval_steps > 0:
        raise budget.BudgetError(
            f"{budget.FLAG} times training steps; the eval-split losses every {cfg.eval_steps} steps are not "
            "in it. Add --eval_steps=0."
        )
    warmup = getattr(cfg.scheduler, "num_warmup_steps", None)
    if cfg.scheduler is not None and (warmup is None or warmup < first):
        raise budget.BudgetError(
            f"{budget.FLAG} runs the first {first} steps before it knows the total, so they must fall inside "
            f"the lr warm-up, where the schedule does not depend on it; this {type(cfg.scheduler).__name__} "
            f"warms up over {warmup} steps. Raise the warm-up (PAM: --policy.scheduler_warmup_steps) to "
            f"{first} or more, or give --steps instead."
        )


def run_first_steps(argv: list[str], first: int) -> tuple[budget.Calibration, dict, Path]:
    """Train the command's first `first` steps to a checkpoint in its own output directory, timed by LeRobot's
    loop (:mod:`lerobot_pam.budget`, step 1). Returns the timing, the run's own checkpoint and hub settings
    (held back for the first part: one checkpoint, nothing pushed) and its output directory."""
    call_times: list[float] = []  # perf_counter at each update_policy call
    save_times: list[float] = []  # seconds of each save_checkpoint call
    held_back: dict = {}
    update_policy, save_checkpoint = TRAIN_UPDATE_POLICY.resolve(), TRAIN_SAVE_CHECKPOINT.resolve()

    def timed_update(*args, **kwargs):
        call_times.append(time.perf_counter())
        return update_policy(*args, **kwargs)

    def timed_save(*args, **kwargs):
        start = time.perf_counter()
        result = save_checkpoint(*args, **kwargs)
        save_times.append(time.perf_counter() - start)
        return result

    def first_datasets(cfg: TrainPipelineConfig):
        _refuse_what_the_first_steps_cannot_time(cfg, first)
        held_back.update(
            save_freq=cfg.save_freq,
            save_checkpoint_to_hub=cfg.save_checkpoint_to_hub,
            push_to_hub=cfg.policy.push_to_hub,
            output_dir=Path(cfg.output_dir),
        )
        cfg.save_freq, cfg.save_checkpoint_to_hub, cfg.policy.push_to_hub = first, False, False
        return make_train_eval_datasets(cfg)

    sys.argv = [*argv, f"--steps={first}"]
    logging.getLogger("lerobot_pam").warning(f"{budget.FLAG}: timing the run's first {first} steps.")
    launch_s = seconds_since_start()
    start = time.perf_counter()
    try:
        with (
            TRAIN_MAKE_DATASETS.patched(first_datasets),
            TRAIN_UPDATE_POLICY.patched(timed_update),
            TRAIN_SAVE_CHECKPOINT.patched(timed_save),
        ):
            lerobot_train.main()
    finally:
        release()
        sys.argv = argv
    wall_s = time.perf_counter() - start
    if len(save_times) != 1:
        raise budget.BudgetError(
            f"the first part saved {len(save_times)} checkpoints, not 1: LeRobot's loop changed."
        )
    calibration = budget.Calibration(
        steps=first,
        launch_s=launch_s,
        wall_s=wall_s,
        step_s=budget.steady_step_s(call_times),
        save_s=save_times[0],
    )
    return calibration, held_back, held_back.pop("output_dir")


def seconds_since_start() -> float:
    """Wall-clock seconds since this process started (imports included): a budget counts from the command."""
    return time.time() - psutil.Process().create_time()


def budget_path(output_dir: Path) -> Path:
    return Path(output_dir) / "budget.json"


def hand_on(output_dir: Path, first: int, steps: int, held_back: dict) -> Path:
    """Make the first part's checkpoint the one a run of `steps` would have saved there: its configs get the
    total and the run's own checkpoint and hub settings back (a plain ``--resume=true`` from it then
    finishes the run). Returns its ``train_config.json``."""
    folder = output_dir / "checkpoints" / f"{first:06d}" / "pretrained_model"
    train_config, policy_config = folder / "train_config.json", folder / "config.json"
    run, policy = json.loads(train_config.read_text()), json.loads(policy_config.read_text())
    missing = {"steps", "save_freq", "save_checkpoint_to_hub", "policy"} - set(run)
    if missing or "push_to_hub" not in policy:
        raise budget.BudgetError(
            f"{train_config} lacks {sorted(missing) or ['push_to_hub']}: LeRobot's format changed."
        )
    run.update(
        steps=steps,
        save_freq=held_back["save_freq"],
        save_checkpoint_to_hub=held_back["save_checkpoint_to_hub"],
    )
    run["policy"]["push_to_hub"] = policy["push_to_hub"] = held_back["push_to_hub"]
    train_config.write_text(json.dumps(run, indent=4) + "\n")
    policy_config.write_text(json.dumps(policy, indent=4) + "\n")
    return train_config


def resume_command(train_config: Path, output_dir: Path) -> list[str]:
    """The rest of the run: LeRobot's resume from the first part's checkpoint, in a fresh process."""
    return [
        sys.executable,
        "-m",
        "lerobot_pam.train",
        f"--config_path={train_config}",
        "--resume=true",
        f"--output_dir={output_dir}",  # the same; named so that tools reading command lines find the run
    ]


# ── the resumed part: keeping the deadline (budget.py, step 4) ────────────────────────────────────────

PLAN_FLAG = "--budget_plan"  # the resumed part's: the budget.json whose deadline it keeps


class _RunEndedError(Exception):
    """Raised at the first step past a shortened run's end, after its last checkpoint: ends LeRobot's loop."""


def _lambda_scheduler(lr_scheduler):
    """The LambdaLR under accelerate's wrapper (None: a constant lr); raises where the factors cannot be read."""
    inner = getattr(lr_scheduler, "scheduler", lr_scheduler)
    if inner is not None and not hasattr(inner, "lr_lambdas"):
        raise budget.BudgetError(
            f"{budget.FLAG} shortens a run by its lr factors; a {type(inner).__name__} has none. Give --steps "
            "instead."
        )
    return inner


def _replanned(lr_lambdas: list, change: dict) -> list:
    """The scheduler's factors after one re-plan (a ``kept["changes"]`` entry): each spliced at its step."""
    at, total, steps = change["at_step"], change["from"], change["to"]
    return [budget.rest_of_schedule(factor, at, total, max(steps, at + 1)) for factor in lr_lambdas]


@contextmanager
def keep_deadline(plan: dict, first_step: int, clock=time.time, on_change=None):
    """Bind LeRobot's loop so that the resumed part, from `first_step`, keeps `plan`'s deadline: every
    ``check_every`` steps its recent pace (saves taken out) predicts the end (:func:`budget.kept_steps`);
    where the run would end past the budget it is shortened (or, sped up again, lengthened up to the plan's
    total, the loop's end): the lr decays over the steps left (:func:`budget.rest_of_schedule`), the new last
    step saves a checkpoint, and the next step ends the loop (:class:`_RunEndedError`). `clock`: unix seconds
    (the plan's ``started_at`` is one). A plan that already holds ``kept`` (a resumed part that stopped and
    was resumed again) starts from it: its changes are replayed on LeRobot's rebuilt schedule, so the lr goes
    on where it was. `on_change(kept)` is called after each change. Yields the record: the total kept and
    each change."""
    update_policy, save_checkpoint = TRAIN_UPDATE_POLICY.resolve(), TRAIN_SAVE_CHECKPOINT.resolve()
    should_save = TRAIN_SHOULD_SAVE.resolve()
    budget_s, started_at = plan["budget_minutes"] * 60, plan["started_at"]
    save_freq, check_every = plan["save_freq"], plan["check_every"]
    earlier = plan.get("kept") or {"steps": plan["steps"], "changes": []}
    kept = {"steps": earlier["steps"], "changes": list(earlier["changes"])}
    step_seconds: list[float] = []  # each step's seconds after the first few (compile), saves taken out
    save_seconds = [plan["calibration"]["save_s"]]
    run = {"step": first_step, "last": None, "saved": 0.0, "scheduler": None}

    def kept_update(*args, **kwargs):
        if run["step"] >= kept["steps"]:
            raise _RunEndedError
        if run["scheduler"] is None:  # the first update (or a constant lr): replay the recorded changes
            run["scheduler"] = scheduler = _lambda_scheduler(kwargs.get("lr_scheduler"))
            for change in kept["changes"] if scheduler is not None else []:
                scheduler.lr_lambdas = _replanned(scheduler.lr_lambdas, change)
        return update_policy(*args, **kwargs)

    def kept_save(*args, **kwargs):
        start = clock()
        result = save_checkpoint(*args, **kwargs)
        save_seconds.append(clock() - start)
        run["saved"] += save_seconds[-1]
        return result

    def kept_should_save(step: int, freq: int, total: int) -> bool:
        now = clock()
        if run["last"] is not None and step - first_step > budget.MIN_FIRST_STEPS:
            step_seconds.append(now - run["last"] - run["saved"])
        run.update(step=step, last=now, saved=0.0)
        if step % check_every == 0 and len(step_seconds) >= check_every and step < kept["steps"]:
            replan(step)
        return should_save(step, freq, kept["steps"])

    def replan(step: int) -> None:
        step_s, save_s = budget.recent_step_s(step_seconds), statistics.fmean(save_seconds)
        now_s = clock() - started_at
        total = kept["steps"]
        steps = budget.kept_steps(
            budget_s, now_s, step, total, step_s, save_s, save_freq, ceiling=plan["steps"]
        )
        if steps == total:
            return
        verdict = "would end past the budget: ending at" if steps < total else "would end early: going on to"
        logging.getLogger("lerobot_pam").warning(
            f"{budget.FLAG}={plan['budget_minutes']:g}: at step {step:,}, {now_s / 60:.1f} min in, a step costs "
            f"{step_s:.3f} s (planned {plan['calibration']['step_s']:.3f}); {total:,} steps {verdict} step "
            f"{steps:,}, the lr decaying over the steps left."
        )
        change = {
            "at_step": step,
            "at_s": round(now_s, 1),
            "step_s": round(step_s, 4),
            "from": total,
            "to": steps,
        }
        if run["scheduler"] is not None:
            run["scheduler"].lr_lambdas = _replanned(run["scheduler"].lr_lambdas, change)
        kept["changes"].append(change)
        kept["steps"] = steps
        if on_change is not None:
            on_change(kept)

    with (
        TRAIN_UPDATE_POLICY.patched(kept_update),
        TRAIN_SAVE_CHECKPOINT.patched(kept_save),
        TRAIN_SHOULD_SAVE.patched(kept_should_save),
    ):
        yield kept


def pop_plan(argv: list[str]) -> tuple[list[str], Path | None]:
    """`argv` without ``--budget_plan`` (the resumed part's own flag), and its path (None: absent)."""
    found = _flag_value(argv, PLAN_FLAG)
    if found is None:
        return argv, None
    return _without_flag(argv, found[0]), Path(found[1])


def finish_within_budget(argv: list[str], plan_path: Path) -> None:
    """The resumed part of a ``--budget_minutes`` run: LeRobot's resume, keeping the plan's deadline. A run it
    shortened ends at its last checkpoint, whose config then says that total; ``budget.json`` gets ``kept``."""
    plan = json.loads(plan_path.read_text())

    def record(kept: dict) -> None:  # each change at once: a part that stops and is resumed replays them
        plan_path.write_text(json.dumps({**plan, "kept": kept}, indent=2) + "\n")

    sys.argv = argv
    try:
        with (
            TRAIN_MAKE_DATASETS.patched(make_train_eval_datasets),
            keep_deadline(plan, resumed_step(argv), on_change=record) as kept,
        ):
            try:
                lerobot_train.main()
            except _RunEndedError:
                ended_early(plan_path.parent, kept["steps"])
    finally:
        release()
    record(kept)


def resumed_step(argv: list[str]) -> int:
    """The step a resume starts from: its checkpoint folder's name (LeRobot's ``checkpoints/NNNNNN``, or
    ``last``, a link to one), read from ``--config_path``."""
    found = _flag_value(argv, "--config_path")
    folder = Path(found[1]).resolve().parent.parent if found is not None else None
    if folder is None or not folder.name.isdigit():
        raise budget.BudgetError(
            f"{PLAN_FLAG} resumes a budgeted run from one of its checkpoints: give --config_path="
            "<output_dir>/checkpoints/last/pretrained_model/train_config.json and --resume=true."
        )
    return int(folder.name)


def ended_early(output_dir: Path, steps: int) -> None:
    """A shortened run's last checkpoint: its config gets the total it ran (a ``--resume=true`` from it has no
    step left); LeRobot's end of run (its hub push) did not run, so say how to push it."""
    folder = output_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    train_config = folder / "train_config.json"
    run = json.loads(train_config.read_text())
    train_config.write_text(json.dumps({**run, "steps": steps}, indent=4) + "\n")
    if run.get("policy", {}).get("push_to_hub"):
        logging.getLogger("lerobot_pam").warning(
            f"{budget.FLAG}: the run ended at step {steps:,} to keep its budget, before LeRobot's end-of-run push "
            f"to the Hub. Push it with: hf upload {run['policy'].get('repo_id')} {folder}"
        )


def run_within_budget(argv: list[str], minutes: float) -> None:
    """The whole ``--budget_minutes`` run (:mod:`lerobot_pam.budget`): time the first steps, choose the total,
    resume to it, record the plan and the end in ``budget.json``."""
    _refuse_what_a_budget_cannot_plan(argv)
    ceiling = int(_run_value(argv, "steps"))
    first = budget.first_steps(ceiling, _warmup_steps(argv))
    calibration, held_back, output_dir = run_first_steps(argv, first)
    spent_s = seconds_since_start()
    save_freq = int(held_back["save_freq"])
    steps = budget.steps_within(minutes * 60, spent_s, calibration, save_freq, ceiling)
    end_s = spent_s + budget.predicted_rest_s(calibration, steps, save_freq)
    minutes_for_all = budget.minutes_for(ceiling, spent_s, calibration, save_freq)
    fit = (
        f"all {ceiling:,} steps fit"
        if steps == ceiling
        else f"{steps:,} of the {ceiling:,} steps fit (all {ceiling:,} need {budget.FLAG}={minutes_for_all} here)"
    )
    plan = {
        "budget_minutes": minutes,
        "cpu": cpu_name(),
        "calibration": calibration.as_dict(),
        "margin": budget.MARGIN,
        "steps_asked": ceiling,
        "steps": steps,
        "minutes_for_all": minutes_for_all,  # the budget that would have run all steps_asked
        "save_freq": save_freq,
        "first_part_end_s": round(spent_s, 1),
        "predicted_end_s": round(end_s, 1),
        "started_at": psutil.Process().create_time(),  # the command's start (unix time): the budget's origin
        "check_every": budget.check_every(first),
    }
    budget_path(output_dir).write_text(json.dumps(plan, indent=2) + "\n")
    logging.getLogger("lerobot_pam").warning(
        f"{budget.FLAG}={minutes:g} on {cpu_name()}: a step costs {calibration.step_s:.3f} s here, a checkpoint "
        f"{calibration.save_s:.1f} s, a restart {calibration.restart_s:.0f} s; {fit}: resuming to step "
        f"{steps:,}, to end {end_s / 60:.1f} min after the command started."
    )
    command = resume_command(hand_on(output_dir, first, steps, held_back), output_dir)
    plan_flag = f"{PLAN_FLAG}={budget_path(output_dir)}"
    result = subprocess.run([*command, plan_flag], check=False)
    if result.returncode != 0:
        last = output_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        again = resume_command(last, output_dir)[3:]
        raise SystemExit(
            f"lerobot-pam-train: the resumed part of the budgeted run failed (exit {result.returncode}); its "
            f"checkpoints are in {output_dir / 'checkpoints'}. Resume from the last one, keeping the deadline "
            f"and the lr schedule it had: lerobot-pam-train {' '.join(again)} {plan_flag}"
        )
    first_checkpoint = output_dir / "checkpoints" / f"{first:06d}"
    if save_freq > 0 and first % save_freq and first_checkpoint.is_dir():
        shutil.rmtree(first_checkpoint)  # not one of the run's own checkpoints (every save_freq steps)
    ended_s = seconds_since_start()
    kept = json.loads(budget_path(output_dir).read_text()).get("kept", {"steps": steps, "changes": []})
    record = {
        **plan,
        "kept": kept,
        "steps_run": kept["steps"],
        "ended_s": round(ended_s, 1),
        "within_budget": ended_s <= minutes * 60,
    }
    budget_path(output_dir).write_text(json.dumps(record, indent=2) + "\n")
    shortened = f", shortened to {kept['steps']:,} steps to keep the budget" if kept["steps"] < steps else ""
    logging.getLogger("lerobot_pam").warning(
        f"{budget.FLAG}={minutes:g}: the run ended {ended_s / 60:.1f} min after the command started (planned "
        f"{end_s / 60:.1f}{shortened}); {budget_path(output_dir)}."
    )


def main() -> None:
    require_supported_lerobot()
    try:
        argv, minutes = pop_budget(sys.argv)
        argv, plan = pop_plan(argv)
        argv = resolve_auto_amp(argv)
        if minutes is not None:
            run_within_budget(argv, minutes)
            return
        if plan is not None:
            finish_within_budget(argv, plan)
            return
    except budget.BudgetError as error:
        raise SystemExit(f"lerobot-pam-train: {error}") from None
    sys.argv = argv
    try:
        with TRAIN_MAKE_DATASETS.patched(make_train_eval_datasets):
            lerobot_train.main()
    finally:
        release()  # the run's config is not this process's after its run


if __name__ == "__main__":
    main()
