"""Normalization statistics from the episodes a policy is trained on.

LeRobot normalizes with ``meta.stats``, the statistics of the *whole* dataset, even when training
uses only some episodes (``--dataset.episodes``, ``--dataset.eval_split``): the held-out episodes
leak into the normalizer. :func:`use_training_episode_stats` recomputes the numeric features'
stats over the training episodes with LeRobot's own code, the way ``DatasetWriter`` made them
(``compute_episode_stats`` per episode, then ``aggregate_stats``), keeps image/video stats as they
are, and records the episodes in ``meta.training_episodes`` (None: all episodes).
"""

from __future__ import annotations

import logging

import numpy as np
from lerobot.configs import parser
from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_pam.fast_dataset import numeric_keys


def episode_stats(dataset: LeRobotDataset, episodes: list[int]) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's aggregated stats of the numeric features over ``episodes`` of ``dataset``'s frames."""
    keys = numeric_keys(dataset)
    columns = dataset.hf_dataset.with_format("numpy", columns=sorted({*keys, "episode_index"}))[:]
    features = {key: dataset.meta.features[key] for key in keys}
    per_episode = []
    for episode in episodes:
        in_episode = columns["episode_index"] == episode  # (N,)
        if not in_episode.any():
            raise ValueError(f"episode {episode} has no frames in {dataset.repo_id}; check --dataset.episodes.")
        per_episode.append(compute_episode_stats({key: columns[key][in_episode] for key in keys}, features))
    return aggregate_stats(per_episode)


def use_training_episode_stats(dataset: LeRobotDataset) -> None:
    """Set ``dataset.meta.training_episodes`` and, for a subset, its numeric ``meta.stats``."""
    if dataset.episodes is None:
        dataset.meta.training_episodes = None
        return
    loaded = set(np.unique(dataset.hf_dataset.with_format("numpy", columns=["episode_index"])[:]["episode_index"]))
    episodes = sorted(int(e) for e in set(dataset.episodes) if e in loaded)
    stats = episode_stats(dataset, episodes)
    dataset.meta.stats = {**(dataset.meta.stats or {}), **stats}
    dataset.meta.training_episodes = episodes
    logging.info(
        f"Normalization stats of {sorted(stats)} recomputed over the {len(episodes)} training episodes "
        f"({dataset.num_frames} frames); image stats kept as they are."
    )


def require_known_training_episodes(meta) -> None:
    """Refuse a plain ``lerobot-train`` run on an episode subset, whose split no plugin can see.

    ``lerobot-train`` passes the policy factory only ``dataset.meta``, which does not say which
    episodes it trains on, so the normalizers would silently include the held-out episodes.
    ``lerobot-pam-train`` records them (``meta.training_episodes``, even when None).
    """
    if hasattr(meta, "training_episodes"):
        return
    subset = {flag: parser.parse_arg(flag) for flag in ("dataset.episodes", "dataset.eval_split")}
    subset = {flag: value for flag, value in subset.items() if value not in (None, "null", "0", "0.0")}
    if subset:
        flags = " ".join(f"--{flag}={value}" for flag, value in subset.items())
        raise ValueError(
            f"{flags}: plain lerobot-train does not tell the policy which episodes it trains on, so PAM's "
            "sketch statistics and LeRobot's normalizer would include the held-out episodes. Run "
            "lerobot-pam-train with the same flags: it is lerobot-train with the training episodes recorded."
        )
