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
LeRobot's own frames hold it, so :func:`caller_local` finds the caller's frame on the call stack: a
read of LeRobot's arguments, no patching. A frame is LeRobot's by its source file (the resolved path
of the file inside the installed ``lerobot`` package) and function name, never by the module's
``__name__``, which is ``__main__`` under ``python -m lerobot.scripts.lerobot_train`` and
``accelerate launch -m``.

A seam that cannot find what it reads raises (:class:`LeRobotSeamError`), naming the LeRobot version
and the seam: the function on the stack without the local (a renamed argument), LeRobot's training
script on the stack without its ``train`` (a renamed function), or another LeRobot version than the
one these seams were written against (:data:`SUPPORTED_LEROBOT`). Outside any LeRobot command
(a Python script, a notebook) the lookups return None: there is no run to read.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, SimpleNamespace
from typing import Any

SUPPORTED_LEROBOT = ("0.6.1",)  # versions whose private API (reader, CLI frames) lerobot-pam is tested on
INSTALL_SUPPORTED = f"pip install 'lerobot=={SUPPORTED_LEROBOT[-1]}'"


@dataclass(frozen=True)
class Seam:
    """A local of a LeRobot function that PAM reads: where it lives and what it is for."""

    path: str  # the source file, relative to the installed lerobot package
    function: str
    local: str
    purpose: str  # what PAM checks with it, for the error message

    @property
    def qualname(self) -> str:
        return f"lerobot.{self.path.removesuffix('.py').replace('/', '.')}.{self.function}"


TRAIN_SEAM = Seam(
    "scripts/lerobot_train.py",
    "train",
    "cfg",
    "the training run's episodes, streaming and resume (subset refusal, fine-tune refit)",
)
MAKE_POLICY_SEAM = Seam(
    "policies/factory.py", "make_policy", "env_cfg", "the env's control rate and features"
)
ROLLOUT_SEAM = Seam("rollout/context.py", "build_rollout_context", "cfg", "lerobot-rollout's --fps")
HELD = SimpleNamespace(config=None)  # the TrainPipelineConfig lerobot-pam-train handed over


class LeRobotSeamError(RuntimeError):
    """A LeRobot internal that PAM reads is not where LeRobot 0.6.1 has it."""


def lerobot_version() -> str:
    import lerobot

    return getattr(lerobot, "__version__", "unknown")


def unsupported_lerobot_message(version: str) -> str | None:
    """Why `version` of LeRobot is not supported, with the version to install; None if it is."""
    if version in SUPPORTED_LEROBOT:
        return None
    return (
        f"lerobot-pam needs LeRobot {' or '.join(SUPPORTED_LEROBOT)} (it uses that version's dataset reader "
        f"and CLI internals); found lerobot {version}. Install a supported one: {INSTALL_SUPPORTED}."
    )


def require_supported_lerobot(version: str | None = None) -> None:
    """Raise if the installed LeRobot is not one lerobot-pam's use of its internals was tested on."""
    message = unsupported_lerobot_message(lerobot_version() if version is None else version)
    if message is not None:
        raise RuntimeError(message)


def warn_if_unsupported_lerobot() -> None:
    """At import: warn (the seams refuse when read) if the installed LeRobot is not a supported one."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        message = unsupported_lerobot_message(version("lerobot"))
    except PackageNotFoundError:
        message = unsupported_lerobot_message("not installed")
    if message is not None:
        logging.getLogger("lerobot_pam").warning(message)


@functools.cache
def lerobot_file(path: str) -> str:
    """The resolved path of `path` (relative) inside the installed lerobot package."""
    spec = importlib.util.find_spec("lerobot")
    if spec is None or not spec.submodule_search_locations:
        raise LeRobotSeamError(
            f"lerobot-pam reads LeRobot internals, but LeRobot is not installed: {INSTALL_SUPPORTED}."
        )
    return os.path.realpath(Path(next(iter(spec.submodule_search_locations))) / path)


@functools.cache
def _resolved(filename: str) -> str:
    return os.path.realpath(filename)


def is_lerobot_frame(frame: FrameType, path: str) -> bool:
    """Whether `frame` runs code of LeRobot's file `path` (by resolved source file, whatever its __name__)."""
    return _resolved(frame.f_code.co_filename) == lerobot_file(path)


def seam_error(seam: Seam, found: str) -> LeRobotSeamError:
    return LeRobotSeamError(
        f"lerobot-pam reads `{seam.local}` of LeRobot's {seam.qualname}() for {seam.purpose}; in the running "
        f"LeRobot {lerobot_version()} {found}, so PAM cannot make that check (it never skips one). lerobot-pam "
        f"was written against LeRobot {' or '.join(SUPPORTED_LEROBOT)}: {INSTALL_SUPPORTED}."
    )


def caller_local(seam: Seam, name: str | None = None) -> Any | None:
    """The local `name` (default: the seam's) of the innermost active call of LeRobot's `seam.function`.

    None when no such call is on the stack. Raises :class:`LeRobotSeamError` when the call is there but
    the local is not (LeRobot renamed it), or when LeRobot is another version than the supported ones.
    """
    name = name or seam.local
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code.co_name == seam.function and is_lerobot_frame(frame, seam.path):
            require_supported_lerobot()
            if name not in frame.f_locals:
                raise seam_error(seam, f"{seam.function}() is running but has no local `{name}`")
            return frame.f_locals[name]
        frame = frame.f_back
    return None


def lerobot_file_on_stack(path: str) -> bool:
    """Whether any active frame runs code of LeRobot's file `path`."""
    frame = sys._getframe(1)
    while frame is not None:
        if is_lerobot_frame(frame, path):
            return True
        frame = frame.f_back
    return False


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
    cfg = caller_local(TRAIN_SEAM)
    if cfg is not None and not all(hasattr(cfg, key) for key in ("dataset", "policy", "resume")):
        raise seam_error(TRAIN_SEAM, f"its `cfg` is a {type(cfg).__name__}, not a TrainPipelineConfig")
    if cfg is None and lerobot_file_on_stack(TRAIN_SEAM.path):
        raise seam_error(TRAIN_SEAM, f"{TRAIN_SEAM.path} is running but no {TRAIN_SEAM.function}(cfg) call")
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
    env_cfg = caller_local(MAKE_POLICY_SEAM)
    if env_cfg is not None and getattr(env_cfg, "fps", None):
        env_type = getattr(env_cfg, "type", "?")
        flag = "an env that runs at the trained rate"
        if training_fps and env_type == "aloha_state" and (50 / training_fps).is_integer():
            flag = f"--env.action_repeat={int(50 / training_fps)}"
        elif training_fps and hasattr(env_cfg, "action_repeat"):
            flag = "--env.action_repeat"
        return ControlRate(float(env_cfg.fps), f"lerobot-eval --env.type={env_type}", flag)
    rollout_cfg = caller_local(ROLLOUT_SEAM)
    if rollout_cfg is not None and getattr(rollout_cfg, "fps", None):
        flag = f"--fps={training_fps:g}" if training_fps else "--fps"
        return ControlRate(float(rollout_cfg.fps), "lerobot-rollout", flag)
    return None
