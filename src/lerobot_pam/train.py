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
run into N minutes of wall clock from the command's start. A short calibration run of the same command
measures the step time here, and the run's ``--steps`` (the schedule's length) becomes what the budget buys,
at most the command's own (:mod:`lerobot_pam.budget`; ``budget.json`` in the output directory).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import sys
import tempfile
import time
from dataclasses import fields
from pathlib import Path

import psutil
from lerobot.configs.train import TrainPipelineConfig
from lerobot.scripts import lerobot_train

from lerobot_pam import budget
from lerobot_pam.fast_dataset import FastLeRobotDataset
from lerobot_pam.precision import autocast_pays, cpu_name, native_bf16
from lerobot_pam.run_context import HELD, hand_over, release
from lerobot_pam.seams import (
    FACTORY_DATASET_CLASS,
    FACTORY_MAKE_DATASETS,
    TRAIN_MAKE_DATASETS,
    TRAIN_SAVE_CHECKPOINT,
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


def _config_file_policy(argv: list[str]) -> dict:
    """The policy config a file gives this run: the ``--config_path`` file's ``policy`` section, else the
    ``--policy.path`` checkpoint's config.json; {} without either."""
    config = _flag_value(argv, "--config_path")
    if config is not None and Path(config[1]).is_file():
        return json.loads(Path(config[1]).read_text()).get("policy", {}) or {}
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
    resolved = [*argv[:index], f"--policy.use_amp={str(use_amp).lower()}"]
    return resolved + argv[index + (1 if "=" in argv[index] else 2) :]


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
    rest = [*argv[:index], *argv[index + (1 if "=" in argv[index] else 2) :]]
    return pop_budget(rest)[0], minutes  # a repeated flag: the last one counts, none reaches LeRobot


def _run_value(argv: list[str], name: str):
    """A TrainPipelineConfig field for this command: ``--name`` on the command line, else the ``--config_path``
    file's, else LeRobot's default."""
    found = _flag_value(argv, f"--{name}")
    if found is not None:
        return found[1]
    config = _flag_value(argv, "--config_path")
    if config is not None and Path(config[1]).is_file():
        value = json.loads(Path(config[1]).read_text()).get(name)
        if value is not None:
            return value
    return {field.name: field.default for field in fields(TrainPipelineConfig)}[name]


def _refuse_what_a_budget_cannot_plan(argv: list[str]) -> None:
    """Before the calibration: a budget applies to one fresh run on one process, nothing else."""
    if str(_run_value(argv, "resume")).lower() == "true":
        raise budget.BudgetError(
            f"{budget.FLAG} sets a new run's schedule; a resumed run keeps the schedule it started with. "
            f"Leave {budget.FLAG} out to resume."
        )
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise budget.BudgetError(
            f"{budget.FLAG} calibrates one process; under a {os.environ['WORLD_SIZE']}-process launch each "
            "would choose its own step count. Give --steps instead."
        )
    output_dir = _run_value(argv, "output_dir")
    if output_dir is not None and Path(output_dir).is_dir():
        raise budget.BudgetError(
            f"--output_dir {output_dir} exists, and lerobot-train would refuse it after the calibration. "
            "Choose a new --output_dir, or --resume=true without the budget."
        )


def _refuse_evaluations(cfg: TrainPipelineConfig) -> None:
    """The calibration times training alone: evaluations during the run would fall outside the budget."""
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


def calibrate(argv: list[str], steps: int) -> budget.Calibration:
    """Run `argv` for `steps` steps in a temporary directory (no wandb, no hub, one checkpoint), timed by
    LeRobot's own loop (:mod:`lerobot_pam.budget`, step 1)."""
    call_times: list[float] = []  # perf_counter at each update_policy call
    save_times: list[float] = []  # seconds of each save_checkpoint call
    update_policy, save_checkpoint = TRAIN_UPDATE_POLICY.resolve(), TRAIN_SAVE_CHECKPOINT.resolve()

    def timed_update(*args, **kwargs):
        call_times.append(time.perf_counter())
        return update_policy(*args, **kwargs)

    def timed_save(*args, **kwargs):
        start = time.perf_counter()
        result = save_checkpoint(*args, **kwargs)
        save_times.append(time.perf_counter() - start)
        return result

    def checked_datasets(cfg: TrainPipelineConfig):
        _refuse_evaluations(cfg)
        return make_train_eval_datasets(cfg)

    with tempfile.TemporaryDirectory(prefix="lerobot-pam-budget-") as folder:
        sys.argv = [
            *argv,
            f"--steps={steps}",
            f"--save_freq={steps}",
            "--save_checkpoint=true",
            "--save_checkpoint_to_hub=false",
            "--policy.push_to_hub=false",
            "--wandb.enable=false",
            f"--output_dir={Path(folder) / 'calibration'}",
        ]
        logging.getLogger("lerobot_pam").warning(
            f"{budget.FLAG}: calibrating, {steps} steps of this command in a temporary directory."
        )
        start = time.perf_counter()
        try:
            with (
                TRAIN_MAKE_DATASETS.patched(checked_datasets),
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
            f"the calibration saved {len(save_times)} checkpoints, not 1: LeRobot's loop changed."
        )
    return budget.Calibration(
        steps=steps, wall_s=wall_s, step_s=budget.steady_step_s(call_times), save_s=save_times[0]
    )


def seconds_since_start() -> float:
    """Wall-clock seconds since this process started (imports included): a budget counts from the command."""
    return time.time() - psutil.Process().create_time()


def plan_within_budget(argv: list[str], minutes: float) -> tuple[list[str], dict]:
    """Calibrate, choose the steps that fit `minutes` (:mod:`lerobot_pam.budget`), and return the command with
    that ``--steps`` and the plan (what ``budget.json`` records)."""
    _refuse_what_a_budget_cannot_plan(argv)
    ceiling, save_freq = int(_run_value(argv, "steps")), int(_run_value(argv, "save_freq"))
    calibration = calibrate(argv, min(budget.CALIBRATION_STEPS, ceiling))
    spent_s = seconds_since_start()
    steps = budget.steps_within(minutes * 60, spent_s, calibration, save_freq, ceiling)
    end_s = spent_s + budget.predicted_s(calibration, steps, save_freq)
    fit = f"all {ceiling:,} steps fit" if steps == ceiling else f"{steps:,} of the {ceiling:,} steps fit"
    logging.getLogger("lerobot_pam").warning(
        f"{budget.FLAG}={minutes:g} on {cpu_name()}: a step costs {calibration.step_s:.3f} s here, a checkpoint "
        f"{calibration.save_s:.1f} s, start-up {calibration.wall_s - calibration.steps * calibration.step_s:.0f} s; "
        f"{fit}: the run should end {end_s / 60:.1f} min after the command started."
    )
    plan = {
        "budget_minutes": minutes,
        "cpu": cpu_name(),
        "calibration": calibration.as_dict(),
        "margin": budget.MARGIN,
        "steps_asked": ceiling,
        "steps": steps,
        "save_freq": save_freq,
        "calibrated_by_s": round(spent_s, 1),
        "predicted_end_s": round(end_s, 1),
    }
    return [*argv, f"--steps={steps}"], plan


def budget_path(output_dir: Path) -> Path:
    return Path(output_dir) / "budget.json"


def record_plan(plan: dict, cfg: TrainPipelineConfig):
    """The run's datasets, with its plan written first to ``budget.json`` (a run killed partway keeps it)."""
    budget_path(cfg.output_dir).parent.mkdir(parents=True, exist_ok=True)
    budget_path(cfg.output_dir).write_text(json.dumps(plan, indent=2) + "\n")
    return make_train_eval_datasets(cfg)


def record_end(plan: dict, output_dir: Path) -> None:
    """Add when the run really ended to ``budget.json``."""
    ended_s = seconds_since_start()
    record = {**plan, "ended_s": round(ended_s, 1), "within_budget": ended_s <= plan["budget_minutes"] * 60}
    budget_path(output_dir).write_text(json.dumps(record, indent=2) + "\n")
    logging.getLogger("lerobot_pam").warning(
        f"{budget.FLAG}={plan['budget_minutes']:g}: the run ended {ended_s / 60:.1f} min after the command "
        f"started (planned {plan['predicted_end_s'] / 60:.1f}); {budget_path(output_dir)}."
    )


def main() -> None:
    require_supported_lerobot()
    try:
        argv, minutes = pop_budget(sys.argv)
        argv = resolve_auto_amp(argv)
        plan = None
        if minutes is not None:
            argv, plan = plan_within_budget(argv, minutes)
    except budget.BudgetError as error:
        raise SystemExit(f"lerobot-pam-train: {error}") from None
    sys.argv = argv
    datasets = make_train_eval_datasets if plan is None else functools.partial(record_plan, plan)
    try:
        with TRAIN_MAKE_DATASETS.patched(datasets):
            lerobot_train.main()
        if plan is not None and HELD.config is not None:
            record_end(plan, HELD.config.output_dir)
    finally:
        release()  # the run's config is not this process's after its run


if __name__ == "__main__":
    main()
