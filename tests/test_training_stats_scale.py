"""Statistics at scale: ``episode_stats`` slices episodes by their bounds; FastLeRobotDataset loads lazily.

Groups:
  * ``episode_stats`` over all episodes and over an episode subset (rows in file order, absolute
    indices mapped to rows) equals LeRobot's ``compute_episode_stats`` per episode, on the frames
    whose ``episode_index`` is that episode, then ``aggregate_stats`` - value for value; an episode
    with no frames, or bounds that disagree with the frames, is a ValueError;
  * a ``FastLeRobotDataset`` holds no tensors until its first item, also through what LeRobot's
    factory and ``lerobot-pam-train`` do to a dataset before training; then its items equal
    ``LeRobotDataset``'s.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_pam import training_stats
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root
from lerobot_pam.fast_dataset import FastLeRobotDataset, numeric_keys
from lerobot_pam.training_stats import episode_stats, use_training_episode_stats

REPO_ID = "test/stats_scale"
EPISODE_LENGTHS = (5, 1, 7, 3, 6)  # a one-frame episode takes LeRobot's no-quantile path
DELTA_TIMESTAMPS = {"observation.state": [-0.1, 0.0], "action": [0.0, 0.1, 0.2]}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A 5-episode dataset written by LeRobot: state (3,), action (2,), two tasks."""
    root = tmp_path_factory.mktemp("stats_scale") / "ds"
    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    dataset = LeRobotDataset.create(REPO_ID, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for episode, length in enumerate(EPISODE_LENGTHS):
        for _ in range(length):
            dataset.add_frame(
                {
                    "observation.state": rng.normal(episode, 1.0, size=3).astype(np.float32),
                    "action": rng.uniform(-1, 1, size=2).astype(np.float32),
                    "task": "push" if episode % 2 else "pull",
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def stats_by_hand(dataset: LeRobotDataset, episodes: list[int]) -> dict:
    """``compute_episode_stats`` on each episode's frames (selected by ``episode_index``), aggregated."""
    keys = numeric_keys(dataset)
    features = {key: dataset.meta.features[key] for key in keys}
    frames = dataset.hf_dataset.with_format("numpy")[:]
    per_episode = []
    for episode in episodes:
        in_episode = frames["episode_index"] == episode  # (N,)
        per_episode.append(compute_episode_stats({key: frames[key][in_episode] for key in keys}, features))
    return aggregate_stats(per_episode)


def assert_stats_equal(got: dict, want: dict) -> None:
    assert set(got) == set(want) and {"action", "observation.state", "index"} <= set(want)
    for key, stats in want.items():
        assert set(got[key]) == set(stats), key
        for name, value in stats.items():
            np.testing.assert_array_equal(got[key][name], value, err_msg=f"{key}.{name}")


def assert_items_equal(got: dict, want: dict, where: str) -> None:
    assert list(got) == list(want), where
    for key, expected in want.items():
        if isinstance(expected, torch.Tensor):
            assert got[key].dtype == expected.dtype and torch.equal(got[key], expected), f"{where} {key}"
        else:
            assert got[key] == expected, f"{where} {key}"


# ── episode_stats ──────────────────────────────────────────────────────────────────────────


def test_all_episodes_equal_the_per_episode_hand_computation(root):
    full = LeRobotDataset(REPO_ID, root=root)
    episodes = list(range(len(EPISODE_LENGTHS)))
    stats = episode_stats(full, episodes)
    assert_stats_equal(stats, stats_by_hand(full, episodes))
    assert stats["action"]["count"][0] == sum(EPISODE_LENGTHS)
    assert_stats_equal(episode_stats(full, [3, 1]), stats_by_hand(full, [3, 1]))


@pytest.mark.parametrize("cls", [LeRobotDataset, FastLeRobotDataset])
def test_episode_subset_equals_the_hand_computation_on_the_full_frames(root, cls):
    full = LeRobotDataset(REPO_ID, root=root)
    subset = cls(REPO_ID, root=root, episodes=[4, 1, 2])
    assert subset.absolute_to_relative_idx is not None  # rows are not absolute indices here
    assert subset.hf_dataset.with_format("numpy")[:]["episode_index"][0] == 1  # rows in file order
    stats = episode_stats(subset, [1, 2, 4])
    assert_stats_equal(stats, stats_by_hand(full, [1, 2, 4]))
    assert stats["action"]["count"][0] == 1 + 7 + 6
    use_training_episode_stats(subset)
    assert subset.meta.training_episodes == [1, 2, 4]
    assert_stats_equal({key: subset.meta.stats[key] for key in stats}, stats)


def test_an_episode_without_frames_is_a_clear_error(root):
    subset = LeRobotDataset(REPO_ID, root=root, episodes=[0, 2])
    for missing in (1, 7, -1):
        with pytest.raises(ValueError, match=f"episode {missing} has no frames in {REPO_ID}"):
            episode_stats(subset, [0, missing])


def test_bounds_that_disagree_with_the_frames_are_an_error(root, monkeypatch):
    dataset = LeRobotDataset(REPO_ID, root=root)
    true_bounds = training_stats.episode_bounds(dataset.meta)
    assert true_bounds[2] == (6, 13)
    shifted = {**true_bounds, 2: (7, 14)}  # right length, one frame late
    monkeypatch.setattr(training_stats, "episode_bounds", lambda meta: shifted)
    with pytest.raises(ValueError, match=r"episode 2 of .* bounds \[7, 14\) do not hold its 7 loaded frames"):
        episode_stats(dataset, [0, 2])
    assert_stats_equal(episode_stats(dataset, [0, 1]), stats_by_hand(dataset, [0, 1]))


# ── FastLeRobotDataset: tensors on first use ───────────────────────────────────────────────


def test_fast_dataset_builds_no_tensors_until_its_first_item(root):
    fast = FastLeRobotDataset(REPO_ID, root=root, episodes=[3, 0], delta_timestamps=DELTA_TIMESTAMPS)
    ref = LeRobotDataset(REPO_ID, root=root, episodes=[3, 0], delta_timestamps=DELTA_TIMESTAMPS)
    # What LeRobot's factory, lerobot-train and lerobot-pam-train touch before the first batch:
    assert (len(fast), fast.num_frames, fast.num_episodes, fast.episodes) == (8, 8, 2, [3, 0])
    assert fast.absolute_to_relative_idx == ref.absolute_to_relative_idx
    assert list(fast.meta.episodes["dataset_from_index"]) == [0, 5, 6, 13, 16]
    use_training_episode_stats(fast)
    assert fast._tensors is None and not fast.tensors_loaded

    first = fast[0]
    assert fast.tensors_loaded and fast.load_tensors() is fast._tensors  # built once, then kept
    assert set(fast._tensors.columns) == set(numeric_keys(fast))
    assert first["action"].shape == (3, 2) and first["observation.state_is_pad"].tolist() == [True, False]
    for i in range(len(ref)):
        assert_items_equal(fast[i], ref[i], where=f"index {i}")


def test_eval_split_builds_tensors_for_the_training_dataset_only(monkeypatch):
    """``make_train_eval_datasets`` builds and drops a full dataset: only the training dataset reads its
    columns (once, before any DataLoader worker starts); the dropped one and the eval split read none."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_pam.configuration_pam import PamConfig
    from lerobot_pam.train import make_train_eval_datasets

    built = []
    real_build = FastLeRobotDataset._build_tensors
    monkeypatch.setattr(
        FastLeRobotDataset, "_build_tensors", lambda self: built.append(self) or real_build(self)
    )
    dataset = DatasetConfig(
        repo_id=EMBEDDED_REPO_IDS[KEYPOINTS], root=str(embedded_dataset_root(KEYPOINTS)), eval_split=0.25
    )
    config = TrainPipelineConfig(dataset=dataset, policy=PamConfig(device="cpu"))
    train, held_out = make_train_eval_datasets(config)
    assert isinstance(train, FastLeRobotDataset) and held_out.episodes == [3]
    assert built == [train] and train.tensors_loaded and not held_out.tensors_loaded
    train[0]
    assert built == [train]
