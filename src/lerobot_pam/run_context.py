"""What the LeRobot command running this process is doing, where LeRobot hands a plugin nothing.

LeRobot 0.6.1 gives a policy plugin its own config and the dataset's metadata, and nothing
else. Three of PAM's checks need more:

- the training run's parsed ``TrainPipelineConfig`` (episodes, eval split, streaming, resume),
  whether it came from flags or a ``--config_path`` file: ``lerobot_train.train(cfg)`` holds it;
- the control rate a checkpoint is about to run at: the env's ``fps`` in ``lerobot-eval``
  (``make_policy(cfg, env_cfg=...)``) and ``--fps`` in ``lerobot-rollout``
  (``build_rollout_context(cfg, ...)``).

Each lives in a caller's frame, so these functions look it up on the call stack: a read of
LeRobot's own arguments, no patching. The frames are those of the supported LeRobot versions
(:mod:`lerobot_pam.compatibility` checks the version at start-up); outside such a call they
return None and the checks that need them are skipped.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

TRAIN_FRAME = ("lerobot.scripts.lerobot_train", "train", "cfg")
MAKE_POLICY_FRAME = ("lerobot.policies.factory", "make_policy", "env_cfg")
ROLLOUT_FRAME = ("lerobot.rollout.context", "build_rollout_context", "cfg")


def caller_local(module: str, function: str, name: str) -> Any | None:
    """The local `name` of the innermost active call of `module.function`, or None."""
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code.co_name == function and frame.f_globals.get("__name__") == module:
            return frame.f_locals.get(name)
        frame = frame.f_back
    return None


def training_config() -> Any | None:
    """The ``TrainPipelineConfig`` of the ``lerobot-train`` / ``lerobot-pam-train`` run calling us."""
    return caller_local(*TRAIN_FRAME)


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
    env_cfg = caller_local(*MAKE_POLICY_FRAME)
    if env_cfg is not None and getattr(env_cfg, "fps", None):
        env_type = getattr(env_cfg, "type", "?")
        flag = "an env that runs at the trained rate"
        if training_fps and env_type == "aloha_state" and (50 / training_fps).is_integer():
            flag = f"--env.action_repeat={int(50 / training_fps)}"
        elif training_fps and hasattr(env_cfg, "action_repeat"):
            flag = "--env.action_repeat"
        return ControlRate(float(env_cfg.fps), f"lerobot-eval --env.type={env_type}", flag)
    rollout_cfg = caller_local(*ROLLOUT_FRAME)
    if rollout_cfg is not None and getattr(rollout_cfg, "fps", None):
        flag = f"--fps={training_fps:g}" if training_fps else "--fps"
        return ControlRate(float(rollout_cfg.fps), "lerobot-rollout", flag)
    return None
