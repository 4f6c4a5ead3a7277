"""ConfigurationTable: the configuration column and episode ends of a LeRobotDataset."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from lerobot_pam.joint_paths import ConfigurationTable, read_state_names, resolve_excluded_dims
from lerobot_pam.sketch import default_eps

EPISODE_LENGTHS = [4, 1, 6]  # includes a single-frame episode
NAMES = ["x", "y", "left_gripper", "z"]


def make_states(lengths=EPISODE_LENGTHS, dim=4, seed=0):
    """(F, dim) states and episode ids (F,) for consecutive episodes of the given lengths."""
    rng = np.random.default_rng(seed)
    episode = np.repeat(np.arange(len(lengths)), lengths)
    return rng.normal(size=(len(episode), dim)), episode


def write_dataset(root, states, episode, first_index=0, names=NAMES, split=(0, 5), index=None):
    """A minimal LeRobot v3 layout: data/chunk-000/file-00k.parquet (rows shuffled across files) + meta/info.json."""
    index = first_index + np.arange(len(states)) if index is None else np.asarray(index)
    order = np.random.default_rng(1).permutation(len(states))
    bounds = [0, *split[1:], len(states)]
    (root / "data" / "chunk-000").mkdir(parents=True)
    for k, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
        rows = order[lo:hi]
        table = pa.table(
            {
                "observation.state": pa.array(
                    list(states[rows].astype(np.float32)), type=pa.list_(pa.float32(), states.shape[1])
                ),
                "index": pa.array(index[rows], type=pa.int64()),
                "episode_index": pa.array(episode[rows], type=pa.int64()),
            }
        )
        pq.write_table(table, root / "data" / "chunk-000" / f"file-{k:03d}.parquet")
    (root / "meta").mkdir()
    info = {
        "features": {"observation.state": {"dtype": "float32", "shape": [states.shape[1]], "names": names}}
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


# ----------------------------------------------------------------------------- from_arrays


def test_episode_ends_and_lengths():
    states, episode = make_states()
    table = ConfigurationTable.from_arrays(states, episode, first_index=100)
    np.testing.assert_array_equal(table.episode_end, [4, 4, 4, 4, 5, 11, 11, 11, 11, 11, 11])
    assert len(table) == 11 and table.first_index == 100
    assert table.eps == default_eps(states)
    assert [len(p) for p in table.episode_paths()] == EPISODE_LENGTHS
    np.testing.assert_array_equal(np.concatenate(table.episode_paths()), states)


def test_remaining_paths_and_lengths():
    states, episode = make_states()
    table = ConfigurationTable.from_arrays(states, episode, first_index=100)
    paths, lengths = table.remaining_paths(torch.tensor([100, 103, 104, 105, 110]))
    np.testing.assert_array_equal(lengths.numpy(), [4, 1, 1, 6, 1])
    assert paths.shape == (5, 6, 4) and paths.dtype == torch.float64
    for row, (start, length) in enumerate(zip([0, 3, 4, 5, 10], lengths.tolist())):
        np.testing.assert_array_equal(paths[row, :length].numpy(), states[start : start + length])
        np.testing.assert_array_equal(
            paths[row, length:].numpy(), np.broadcast_to(states[start + length - 1], (6 - length, 4))
        )
    paths_np, lengths_np = table.remaining_paths(np.array([101]))
    np.testing.assert_array_equal(lengths_np.numpy(), [3])
    np.testing.assert_array_equal(paths_np[0].numpy(), states[1:4])


def test_remaining_paths_out_of_range():
    table = ConfigurationTable.from_arrays(*make_states(), first_index=100)
    for bad in (99, 111):
        with pytest.raises(IndexError, match="out of range"):
            table.remaining_paths(torch.tensor([100, bad]))


def test_no_exclusion_without_names():
    table = ConfigurationTable.from_arrays(*make_states())
    assert table.sketch_dims == [0, 1, 2, 3]


def test_gripper_excluded_by_default_by_name():
    states, episode = make_states()
    table = ConfigurationTable.from_arrays(states, episode, state_names=["x", "y", "Left_Gripper_pos", "z"])
    assert table.sketch_dims == [0, 1, 3]
    np.testing.assert_array_equal(table.configurations, states[:, [0, 1, 3]])
    assert table.eps == default_eps(states[:, [0, 1, 3]])  # eps over the sketch dims only


@pytest.mark.parametrize(
    "exclude, kept",
    [
        ([1], [0, 2, 3]),
        (["1"], [0, 2, 3]),
        ([-1], [0, 1, 2]),
        (["y", 3], [0, 2]),
        (["z", "-4"], [1, 2]),
        ([], [0, 1, 2, 3]),
    ],
)
def test_exclusion_by_index_and_name(exclude, kept):
    states, episode = make_states()
    table = ConfigurationTable.from_arrays(states, episode, exclude=exclude, state_names=NAMES)
    assert table.sketch_dims == kept
    np.testing.assert_array_equal(table.configurations, states[:, kept])


def test_bad_exclusions_raise_clear_errors():
    states, episode = make_states()
    with pytest.raises(ValueError, match="neither an index nor a state name"):
        ConfigurationTable.from_arrays(states, episode, exclude=["elbow"], state_names=NAMES)
    with pytest.raises(ValueError, match="out of range"):
        ConfigurationTable.from_arrays(states, episode, exclude=[4])
    with pytest.raises(ValueError, match="out of range"):
        ConfigurationTable.from_arrays(states, episode, exclude=["-5"])
    with pytest.raises(ValueError, match="keep at least one"):
        ConfigurationTable.from_arrays(states, episode, exclude=[0, 1, 2, 3])
    assert resolve_excluded_dims(None, None, 3) == []


def test_non_contiguous_or_ungrouped_frames_raise():
    states, episode = make_states()
    gapped = np.r_[np.arange(5), np.arange(6, 12)]
    with pytest.raises(ValueError, match="not contiguous"):
        ConfigurationTable.from_arrays(states, episode, first_index=0, index=gapped)
    with pytest.raises(ValueError, match="grouped by episode"):
        ConfigurationTable.from_arrays(states, episode[::-1])


# ----------------------------------------------------------------------------- from_dataset (parquet on disk)


def test_from_dataset_reads_sorted_parquet_and_names(tmp_path):
    states, episode = make_states()
    root = write_dataset(tmp_path / "ds", states, episode, first_index=7)
    table = ConfigurationTable.from_dataset(root)
    expected = states.astype(np.float32).astype(np.float64)[:, [0, 1, 3]]  # gripper dropped by its name
    assert table.first_index == 7 and table.sketch_dims == [0, 1, 3]
    np.testing.assert_array_equal(table.configurations, expected)
    np.testing.assert_array_equal(table.episode_end, [4, 4, 4, 4, 5, 11, 11, 11, 11, 11, 11])
    assert ConfigurationTable.from_dataset(root, exclude=[]).sketch_dims == [0, 1, 2, 3]
    assert ConfigurationTable.from_dataset(root, exclude=["x", "left_gripper"]).sketch_dims == [1, 3]
    assert ConfigurationTable.from_dataset(root, state_names=["a", "b", "c", "d"]).sketch_dims == [0, 1, 2, 3]


def test_read_state_names_variants(tmp_path):
    states, episode = make_states(dim=2)
    assert read_state_names(tmp_path, "observation.state") is None  # no meta/info.json
    root = write_dataset(tmp_path / "dict", states, episode, names={"motors": ["m0", "gripper"]})
    assert read_state_names(root, "observation.state") == ["m0", "gripper"]
    assert ConfigurationTable.from_dataset(root).sketch_dims == [0]
    root = write_dataset(tmp_path / "none", states, episode, names=None)
    assert read_state_names(root, "observation.state") is None
    assert read_state_names(root, "action") is None


def test_from_dataset_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="No LeRobotDataset data"):
        ConfigurationTable.from_dataset(tmp_path / "missing")
    states, episode = make_states()
    root = write_dataset(tmp_path / "ds", states, episode)
    with pytest.raises(KeyError, match="observation.joints"):
        ConfigurationTable.from_dataset(root, state_key="observation.joints")
    with pytest.raises(ValueError, match="neither an index nor a state name"):
        ConfigurationTable.from_dataset(root, exclude=["wrist"])
    gapped = write_dataset(tmp_path / "gap", states, episode, index=np.r_[np.arange(5), np.arange(6, 12)])
    with pytest.raises(ValueError, match="not contiguous"):
        ConfigurationTable.from_dataset(gapped)
