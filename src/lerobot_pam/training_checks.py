"""Training runs PAM refuses at set-up, each once and with the fix: streaming, and an episode subset
that plain ``lerobot-train`` cannot tell the policy about.

Both read the run's parsed ``TrainPipelineConfig`` (:func:`lerobot_pam.run_context.training_config`),
so a flag and a ``--config_path`` file are treated alike. That config is handed over by
``lerobot-pam-train`` and read from LeRobot's ``train(cfg)`` frame under every other launch form
(``lerobot-train``, ``python -m``, ``accelerate launch``); where LeRobot's training script runs but its
config cannot be found, the lookup raises rather than skip the refusal. Outside a LeRobot training run
(a script calling ``make_pam_pre_post_processors``) there is no run to read: the dataset of the
metadata passed is the one trained on, all its episodes unless ``meta.training_episodes`` says otherwise.
"""

from __future__ import annotations

from typing import Any

from lerobot_pam.run_context import training_config

STREAMING_REFUSAL = (
    "--dataset.streaming=true: PAM does not train from a streaming dataset. Each sketch target is fitted "
    "to the frame's whole remaining path to the end of its episode, and its statistics over every training "
    "frame, so PAM reads the configuration column of every episode up front, which a stream does not give. "
    "Download the dataset and train without --dataset.streaming (lerobot-pam-train keeps only the numeric "
    "columns in memory; videos are still decoded on demand)."
)


def refuse_streaming(cfg: Any | None) -> None:
    """Raise if the training run `cfg` streams its dataset."""
    if cfg is not None and getattr(getattr(cfg, "dataset", None), "streaming", False):
        raise ValueError(STREAMING_REFUSAL)


def requested_subset(cfg: Any | None) -> dict[str, Any]:
    """The run's episode-subset settings that are set: {"dataset.episodes": [...], "dataset.eval_split": x}."""
    dataset = getattr(cfg, "dataset", None)
    subset = {}
    if getattr(dataset, "episodes", None) is not None:
        subset["dataset.episodes"] = list(dataset.episodes)
    if getattr(dataset, "eval_split", 0.0):
        subset["dataset.eval_split"] = dataset.eval_split
    return subset


def require_known_training_episodes(meta: Any, cfg: Any | None = None) -> None:
    """Refuse a plain ``lerobot-train`` run on an episode subset, whose split no plugin can see.

    ``lerobot-train`` passes the policy factory only ``dataset.meta``, which does not say which
    episodes it trains on, so the normalizers would silently include the held-out episodes.
    ``lerobot-pam-train`` records them (``meta.training_episodes``, even when None). `cfg` defaults
    to the parsed config of the training run calling us (flags and ``--config_path`` alike).
    """
    if hasattr(meta, "training_episodes"):
        return
    subset = requested_subset(cfg if cfg is not None else training_config())
    if subset:
        flags = " ".join(f"--{flag}={value}".replace(" ", "") for flag, value in subset.items())
        raise ValueError(
            f"{flags}: plain lerobot-train does not tell the policy which episodes it trains on, so PAM's "
            "sketch statistics and LeRobot's normalizer would include the held-out episodes. Run "
            "lerobot-pam-train with the same flags: it is lerobot-train with the training episodes recorded."
        )
