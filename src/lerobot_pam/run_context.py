"""What the LeRobot command running this process is doing, where LeRobot hands a plugin nothing.

LeRobot 0.6.1 gives a policy plugin its own config and the dataset's metadata, and nothing
else. Three of PAM's checks need more:

- the training run's parsed ``TrainPipelineConfig`` (episodes, eval split, streaming, resume),
  whether it came from flags or a ``--config_path`` file;
- the control rate a checkpoint is about to run at: the env's ``fps`` in ``lerobot-eval``
  (``make_policy(cfg, env_cfg=...)``) and ``--fps`` in ``lerobot-rollout``
  (``build_rollout_context(cfg, ...)``).

``lerobot-pam-train`` holds its run's config and hands it over (:func:`hand_over`), so PAM reads it
directly there. Elsewhere (plain ``lerobot-train``, ``lerobot-eval``, ``lerobot-rollout``) only
LeRobot's own frames hold it, read through the frame seams of :mod:`lerobot_pam.seams`
(``TRAIN_SEAM``, ``MAKE_POLICY_SEAM``, ``ROLLOUT_SEAM``), which raise
:class:`~lerobot_pam.seams.LeRobotSeamError` where LeRobot renamed what they read. Outside any
LeRobot command (a Python script, a notebook) the lookups return None: there is no run to read.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from lerobot_pam import seams

HELD = SimpleNamespace(config=None)  # the TrainPipelineConfig lerobot-pam-train handed over


def hand_over(cfg: Any) -> None:
    """lerobot-pam-train hands PAM its parsed ``TrainPipelineConfig`` (held until :func:`release`)."""
    HELD.config = cfg


def release() -> None:
    HELD.config = None


def training_config() -> Any | None:
    """The ``TrainPipelineConfig`` of the training run calling us; None outside a LeRobot training run.

    The one ``lerobot-pam-train`` handed over, else the ``cfg`` of LeRobot's ``train(cfg)`` on the stack
    (``lerobot-train``, ``python -m lerobot.scripts.lerobot_train``, either under ``accelerate launch``).
    LeRobot's training script on the stack without a ``train(cfg)`` frame holding a training config is an
    error naming the seam.
    """
    if HELD.config is not None:
        return HELD.config
    seam = seams.TRAIN_SEAM  # looked up at call time: tests/clis.py's broken_train_seam replaces it
    cfg = seams.caller_local(seam)
    if cfg is not None and not all(hasattr(cfg, key) for key in ("dataset", "policy", "resume")):
        raise seams.seam_error(seam, f"its `cfg` is a {type(cfg).__name__}, not a TrainPipelineConfig")
    if cfg is None and seams.lerobot_file_on_stack(seam.path):
        raise seams.seam_error(seam, f"{seam.path} is running but no {seam.function}(cfg) call")
    return cfg


def entry_point() -> str:
    """How this process was started, for messages: ``python -m <module>`` or the script's name."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name and spec.name != "__main__":
        return f"python -m {spec.name.removesuffix('.__main__')}"
    return Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"


@dataclass(frozen=True)
class ControlRate:
    """The rate a policy is being run at, and the flag that sets it."""

    fps: float
    where: str  # e.g. "lerobot-eval --env.type=aloha_state"
    flag: str  # how to set it, e.g. "--env.action_repeat=10"


def control_rate(training_fps: float | None = None) -> ControlRate | None:
    """The env's (lerobot-eval) or the loop's (lerobot-rollout) control rate, if one is running us.

    `training_fps` only shapes the suggested flag (the one that would give the trained rate).
    """
    env_cfg = seams.caller_local(seams.MAKE_POLICY_SEAM)
    if env_cfg is not None and getattr(env_cfg, "fps", None):
        env_type = getattr(env_cfg, "type", "?")
        flag = "an env that runs at the trained rate"
        if training_fps and env_type == "aloha_state" and (50 / training_fps).is_integer():
            flag = f"--env.action_repeat={int(50 / training_fps)}"
        elif training_fps and hasattr(env_cfg, "action_repeat"):
            flag = "--env.action_repeat"
        return ControlRate(float(env_cfg.fps), f"lerobot-eval --env.type={env_type}", flag)
    rollout_cfg = seams.caller_local(seams.ROLLOUT_SEAM)
    if rollout_cfg is not None and getattr(rollout_cfg, "fps", None):
        flag = f"--fps={training_fps:g}" if training_fps else "--fps"
        return ControlRate(float(rollout_cfg.fps), "lerobot-rollout", flag)
    return None
