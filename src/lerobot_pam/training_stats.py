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
from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_pam.fast_dataset import numeric_keys


def episode_stats(dataset: LeRobotDataset, episodes: list[int]) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's aggregated stats of the numeric features over ``episodes`` of ``dataset``'s frames.

    The numeric columns are read once; each episode's frames are then one slice of rows (see
    :func:`episode_rows`), the frames whose ``episode_index`` is that episode, in row order.
    """
    keys = numeric_keys(dataset)
    columns = dataset.hf_dataset.with_format("numpy", columns=sorted({*keys, "episode_index"}))[:]
    features = {key: dataset.meta.features[key] for key in keys}
    episode_index = columns["episode_index"]  # (N,) episode of each loaded row
    frame_counts = np.bincount(episode_index)  # (max episode + 1,) loaded rows per episode
    bounds = episode_bounds(dataset.meta)
    per_episode = []
    for episode in episodes:
        rows = episode_rows(dataset, episode, bounds, episode_index, frame_counts)
        per_episode.append(compute_episode_stats({key: columns[key][rows] for key in keys}, features))
    return aggregate_stats(per_episode)


def episode_bounds(meta) -> dict[int, tuple[int, int]]:
    """Episode -> (``dataset_from_index``, ``dataset_to_index``): its absolute ``index`` range."""
    names = ("episode_index", "dataset_from_index", "dataset_to_index")
    numbers, starts, ends = (np.asarray(meta.episodes[name]).tolist() for name in names)
    return dict(zip(numbers, zip(starts, ends, strict=True), strict=True))


def episode_rows(
    dataset: LeRobotDataset,
    episode: int,
    bounds: dict[int, tuple[int, int]],
    episode_index: np.ndarray,
    frame_counts: np.ndarray,
) -> slice:
    """The ``hf_dataset`` rows of ``episode``: its metadata bounds mapped to rows of the loaded frames.

    Absolute indices are rows unless ``dataset.absolute_to_relative_idx`` maps them (an episode
    subset). The slice is checked against ``episode_index`` (N,) and ``frame_counts`` (its
    bincount): it holds that episode's rows only, and all of them.
    """
    if not 0 <= episode < len(frame_counts) or frame_counts[episode] == 0:
        raise ValueError(f"episode {episode} has no frames in {dataset.repo_id}; check --dataset.episodes.")
    start_index, end_index = bounds.get(episode, (0, 0))
    to_row = dataset.absolute_to_relative_idx
    start = start_index if to_row is None else to_row.get(start_index, -1)
    rows = slice(start, start + end_index - start_index)
    in_rows = episode_index[rows] if start >= 0 else episode_index[:0]  # (frames of the episode,)
    if len(in_rows) != frame_counts[episode] or not (in_rows == episode).all():
        raise ValueError(
            f"episode {episode} of {dataset.repo_id}: its metadata bounds [{start_index}, {end_index}) do "
            f"not hold its {frame_counts[episode]} loaded frames; meta/episodes disagree with the data."
        )
    return rows


def use_training_episode_stats(dataset: LeRobotDataset) -> None:
    """Set ``dataset.meta.training_episodes`` and, for a subset, its numeric ``meta.stats``.

    Paper: App. C.2 (validation episodes excluded from training-normalizer statistics).
    """
    if dataset.episodes is None:
        dataset.meta.training_episodes = None
        return
    loaded = set(
        np.unique(dataset.hf_dataset.with_format("numpy", columns=["episode_index"])[:]["episode_index"])
    )
    episodes = sorted(int(e) for e in set(dataset.episodes) if e in loaded)
    stats = episode_stats(dataset, episodes)
    dataset.meta.stats = {**(dataset.meta.stats or {}), **stats}
    dataset.meta.training_episodes = episodes
    logging.info(
        f"Normalization stats of {sorted(stats)} recomputed over the {len(episodes)} training episodes "
        f"({dataset.num_frames} frames); image stats kept as they are."
    )
