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
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from lerobot.configs.train import TrainPipelineConfig
from lerobot.scripts import lerobot_train

from lerobot_pam.fast_dataset import FastLeRobotDataset
from lerobot_pam.precision import autocast_pays, cpu_name, native_bf16
from lerobot_pam.run_context import hand_over, release
from lerobot_pam.seams import (
    FACTORY_DATASET_CLASS,
    FACTORY_MAKE_DATASETS,
    TRAIN_MAKE_DATASETS,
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


def main() -> None:
    require_supported_lerobot()
    sys.argv = resolve_auto_amp(sys.argv)
    try:
        with TRAIN_MAKE_DATASETS.patched(make_train_eval_datasets):
            lerobot_train.main()
    finally:
        release()  # the run's config is not this process's after its run


if __name__ == "__main__":
    main()
