"""FastLeRobotDataset serves LeRobotDataset's items; training stats come from the training episodes.

Groups:
  * items equal ``LeRobotDataset``'s key by key on the embedded Push-T subsets (keypoints: every
    frame; pixels: a handful of decoded frames, with and without image transforms), on a tiny
    dataset with parquet-stored images, and through a DataLoader batch;
  * ``use_training_episode_stats``: subset stats are LeRobot's ``compute_episode_stats`` +
    ``aggregate_stats`` over just those episodes, image stats untouched;
  * ``lerobot_pam.train``: the factory, and ``lerobot-pam-train`` end to end (``slow``);
  * ``full_data``: the full keypoint port of ``../shared/data/pusht_cchi_v7_replay.zarr``.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch
from clis import BIN, pretrained, run, train_command
from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, PIXELS, embedded_dataset_root, port_pusht
from lerobot_pam.fast_dataset import FastLeRobotDataset, numeric_keys
from lerobot_pam.training_stats import episode_stats, use_training_episode_stats

ZARR_PATH = Path(__file__).resolve().parents[1].parent / "shared/data/pusht_cchi_v7_replay.zarr"
needs_zarr = pytest.mark.skipif(not ZARR_PATH.exists(), reason=f"{ZARR_PATH} not present")


# ── helpers ────────────────────────────────────────────────────────────────────────────────


def pam_delta_timestamps(repo_id: str, root: Path) -> dict[str, list[float]]:
    """PAM's delta windows, resolved as LeRobot's factory does."""
    return resolve_delta_timestamps(PamConfig(device="cpu"), LeRobotDatasetMetadata(repo_id, root=root))


def pair(repo_id: str, root: Path, **kwargs) -> tuple[LeRobotDataset, FastLeRobotDataset]:
    """(LeRobotDataset, FastLeRobotDataset) built with the same arguments (PAM windows, uint8 frames)."""
    windows = pam_delta_timestamps(repo_id, root)
    kwargs = {"delta_timestamps": windows, "return_uint8": True, "video_backend": "pyav", **kwargs}
    return LeRobotDataset(repo_id, root=root, **kwargs), FastLeRobotDataset(repo_id, root=root, **kwargs)


def embedded_pair(obs_type: str, **kwargs):
    return pair(EMBEDDED_REPO_IDS[obs_type], embedded_dataset_root(obs_type), **kwargs)


def assert_items_equal(got: dict, want: dict, where: str = "") -> None:
    assert list(got) == list(want), f"{where}: keys {list(got)} != {list(want)}"
    for key, expected in want.items():
        value = got[key]
        if isinstance(expected, torch.Tensor):
            assert isinstance(value, torch.Tensor), f"{where} {key}: {type(value)}"
            assert value.dtype == expected.dtype, f"{where} {key}: dtype {value.dtype} != {expected.dtype}"
            assert value.shape == expected.shape, f"{where} {key}: shape {value.shape} != {expected.shape}"
            assert torch.equal(value, expected), f"{where} {key}: values differ"
        else:
            assert value == expected, f"{where} {key}: {value!r} != {expected!r}"


def assert_same_items(fast: FastLeRobotDataset, ref: LeRobotDataset, indices) -> None:
    for i in indices:
        assert_items_equal(fast[i], ref[i], where=f"index {i}")


def lerobot_stats_over(ref: LeRobotDataset, episodes: list[int]) -> dict:
    """LeRobot's stats over ``episodes``, from a full LeRobotDataset's own frames."""
    keys = numeric_keys(ref)
    features = {key: ref.meta.features[key] for key in keys}
    frames = ref.hf_dataset.with_format("numpy")[:]
    per_episode = []
    for episode in episodes:
        rows = np.flatnonzero(frames["episode_index"] == episode)
        per_episode.append(compute_episode_stats({key: frames[key][rows] for key in keys}, features))
    return aggregate_stats(per_episode)


# ── items: embedded subsets ────────────────────────────────────────────────────────────────


@pytest.fixture(scope="module")
def keypoints_pair():
    return embedded_pair(KEYPOINTS)


def test_keypoint_items_equal_lerobots_at_every_frame(keypoints_pair):
    ref, fast = keypoints_pair
    assert len(fast) == len(ref) == 229 and fast.absolute_to_relative_idx is None
    item = fast[0]
    assert item["action"].shape == (16, 2) and item["observation.state_is_pad"].tolist() == [True, False]
    assert_same_items(fast, ref, range(len(ref)))
    assert_same_items(fast, ref, [-1, -229])


def test_batch_and_slice_paths_equal_items(keypoints_pair):
    ref, fast = keypoints_pair
    indices = [5, 59, 60, 0, 228, 5]
    for got, i in zip(fast.__getitems__(indices), indices, strict=True):
        assert_items_equal(got, ref[i], where=f"__getitems__ {i}")
    for got, want in zip(fast[55:65], ref[55:65], strict=True):
        assert_items_equal(got, want, where="slice")


def test_dataloader_batches_equal_lerobots(keypoints_pair):
    """Same EpisodeAwareSampler order, same collated batches (as lerobot-train's DataLoader)."""
    from lerobot.datasets import EpisodeAwareSampler

    ref, fast = keypoints_pair
    batches = []
    for dataset in (ref, fast):
        sampler = EpisodeAwareSampler(
            dataset.meta.episodes["dataset_from_index"],
            dataset.meta.episodes["dataset_to_index"],
            episode_indices_to_use=dataset.episodes,
            shuffle=True,
            seed=3,
            absolute_to_relative_idx=dataset.absolute_to_relative_idx,
        )
        loader = torch.utils.data.DataLoader(dataset, batch_size=16, sampler=sampler, num_workers=0)
        batches.append(next(iter(loader)))
    assert_items_equal(batches[1], batches[0], where="batch")


def test_episode_subset_items_and_index_mapping_equal_lerobots():
    ref, fast = embedded_pair(KEYPOINTS, episodes=[3, 1])
    assert fast.episodes == ref.episodes == [3, 1]
    assert (fast.num_frames, fast.num_episodes) == (ref.num_frames, ref.num_episodes) == (113, 2)
    assert fast.absolute_to_relative_idx == ref.absolute_to_relative_idx
    assert_same_items(fast, ref, range(len(ref)))


def test_items_without_delta_windows_equal_lerobots():
    ref, fast = embedded_pair(KEYPOINTS, delta_timestamps=None, episodes=[2])
    assert "action_is_pad" not in fast[0]
    assert_same_items(fast, ref, range(len(ref)))


def test_out_of_range_index_is_an_index_error(keypoints_pair):
    _, fast = keypoints_pair
    with pytest.raises(IndexError, match="out of range"):
        fast[229]
    with pytest.raises(IndexError, match="out of range"):
        fast.__getitems__([0, -230])


@pytest.fixture(scope="module")
def pixels_pair():
    return embedded_pair(PIXELS)


PIXEL_INDICES = [0, 1, 30, 59, 60, 123, 228]  # episode edges (0/59, 60/123, 228) and interiors


def test_pixel_items_decode_the_same_frames(pixels_pair):
    ref, fast = pixels_pair
    assert fast[0]["observation.image"].shape == (2, 3, 96, 96)
    assert_same_items(fast, ref, PIXEL_INDICES)


def test_pixel_frames_are_decoded_once_within_the_budget(pixels_pair):
    _, fast = pixels_pair
    frames = fast.load_tensors().frames["observation.image"]
    assert frames.shape == (fast.num_frames, 3, 96, 96) and frames.dtype == torch.uint8


def test_pixel_items_decoded_per_item_when_over_the_budget(monkeypatch):
    monkeypatch.setenv("LEROBOT_PAM_FRAME_CACHE_GB", "0.001")  # 1 MiB: the 229 frames need 6 MiB
    ref, fast = embedded_pair(PIXELS)
    assert fast.load_tensors().frames == {}
    assert_same_items(fast, ref, PIXEL_INDICES)


@pytest.mark.parametrize("backend", ["torchcodec", "pyav"])
def test_cached_float_frames_and_one_step_windows_equal_lerobots(backend):
    """float32 frames (return_uint8=False) and a one-timestamp window (LeRobot squeezes it), both backends."""
    root = embedded_dataset_root(PIXELS)
    windows = resolve_delta_timestamps(
        PamConfig(device="cpu", n_obs_steps=1), LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[PIXELS], root=root)
    )
    ref, fast = pair(
        EMBEDDED_REPO_IDS[PIXELS], root, delta_timestamps=windows, return_uint8=False, video_backend=backend
    )
    assert fast.load_tensors().frames
    assert fast[5]["observation.image"].shape == (3, 96, 96)
    assert_same_items(fast, ref, PIXEL_INDICES)


@pytest.mark.parametrize("value", ["lots", "-1"])
def test_a_bad_frame_budget_is_named(monkeypatch, value):
    monkeypatch.setenv("LEROBOT_PAM_FRAME_CACHE_GB", value)
    _, fast = embedded_pair(PIXELS)
    with pytest.raises(ValueError, match="LEROBOT_PAM_FRAME_CACHE_GB"):
        fast.load_tensors()


def test_pixel_items_with_image_transforms_equal_lerobots(pixels_pair):
    """Transforms applied as LeRobot applies them: same RNG draws, same results."""
    from lerobot.transforms import ImageTransforms, ImageTransformsConfig

    ref, fast = pixels_pair
    transforms = ImageTransforms(ImageTransformsConfig(enable=True, max_num_transforms=3, random_order=True))
    for dataset in (ref, fast):
        dataset.set_image_transforms(transforms)
    try:
        for i in PIXEL_INDICES[:3]:
            torch.manual_seed(i)
            want = ref[i]
            torch.manual_seed(i)
            assert_items_equal(fast[i], want, where=f"transformed {i}")
    finally:
        for dataset in (ref, fast):
            dataset.clear_image_transforms()


def test_parquet_images_are_read_as_lerobot_reads_them(tmp_path):
    """Columns not held as tensors (images stored in the parquet) go through hf_dataset, windows included."""
    features = {
        "observation.image": {"dtype": "image", "shape": (8, 8, 3), "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    dataset = LeRobotDataset.create(
        "test/images", fps=10, features=features, root=tmp_path / "ds", use_videos=False
    )
    rng = np.random.default_rng(0)
    for length in (4, 6):
        for _ in range(length):
            dataset.add_frame(
                {
                    "observation.image": rng.integers(0, 256, (8, 8, 3), dtype=np.uint8),
                    "observation.state": rng.normal(size=2).astype(np.float32),
                    "action": rng.normal(size=2).astype(np.float32),
                    "task": "move",
                }
            )
        dataset.save_episode()
    dataset.finalize()
    ref, fast = pair("test/images", tmp_path / "ds")
    assert "observation.image" not in fast._columns
    assert fast[0]["observation.image"].shape == (2, 3, 8, 8)
    assert_same_items(fast, ref, range(len(ref)))


# ── training stats ─────────────────────────────────────────────────────────────────────────


def test_subset_stats_are_lerobots_over_those_episodes(keypoints_pair):
    ref, _ = keypoints_pair
    _, subset = embedded_pair(KEYPOINTS, episodes=[2, 0])
    full_stats = {key: dict(value) for key, value in subset.meta.stats.items()}
    use_training_episode_stats(subset)
    assert subset.meta.training_episodes == [0, 2]
    expected = lerobot_stats_over(ref, [0, 2])
    assert set(numeric_keys(subset)) == set(expected) and "action" in expected
    for key, stats in expected.items():
        for name, value in stats.items():
            np.testing.assert_allclose(
                subset.meta.stats[key][name], value, rtol=1e-12, err_msg=f"{key}.{name}"
            )
    assert subset.meta.stats["action"]["count"][0] == subset.num_frames == 60 + 56
    assert not np.allclose(subset.meta.stats["action"]["mean"], full_stats["action"]["mean"])


def test_whole_dataset_recompute_matches_lerobots_stored_stats(keypoints_pair):
    """The recompute is the writer's: over all episodes it gives the stats.json LeRobot wrote."""
    ref, _ = keypoints_pair
    stats = episode_stats(ref, list(range(ref.meta.total_episodes)))
    for key, values in stats.items():
        for name, value in values.items():
            np.testing.assert_allclose(
                value, ref.meta.stats[key][name], rtol=1e-6, atol=1e-9, err_msg=f"{key}.{name}"
            )


def test_image_stats_are_kept_and_full_dataset_is_untouched():
    _, subset = embedded_pair(PIXELS, episodes=[1])
    image_stats = {name: value.copy() for name, value in subset.meta.stats["observation.image"].items()}
    use_training_episode_stats(subset)
    assert subset.meta.training_episodes == [1]
    for name, value in image_stats.items():
        np.testing.assert_array_equal(subset.meta.stats["observation.image"][name], value)
    assert subset.meta.stats["action"]["count"][0] == 64

    _, full = embedded_pair(KEYPOINTS)
    before = {key: {n: v.copy() for n, v in s.items()} for key, s in full.meta.stats.items()}
    use_training_episode_stats(full)
    assert full.meta.training_episodes is None
    for key, stats in before.items():
        for name, value in stats.items():
            np.testing.assert_array_equal(full.meta.stats[key][name], value)


# ── lerobot-pam-train ──────────────────────────────────────────────────────────────────────


def train_config(**dataset_kwargs):
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    dataset = DatasetConfig(
        repo_id=EMBEDDED_REPO_IDS[KEYPOINTS], root=str(embedded_dataset_root(KEYPOINTS)), **dataset_kwargs
    )
    return TrainPipelineConfig(dataset=dataset, policy=PamConfig(device="cpu"))


def test_factory_builds_fast_datasets_with_training_stats():
    from lerobot.datasets import factory

    from lerobot_pam.train import make_train_eval_datasets

    train, held_out = make_train_eval_datasets(train_config(episodes=[0, 1]))
    assert isinstance(train, FastLeRobotDataset) and held_out is None
    assert train.meta.training_episodes == [0, 1] and train.meta.stats["action"]["count"][0] == 124
    assert factory.LeRobotDataset is LeRobotDataset  # the swap is scoped to the call

    train, held_out = make_train_eval_datasets(train_config(eval_split=0.25))
    assert isinstance(train, FastLeRobotDataset) and isinstance(held_out, FastLeRobotDataset)
    assert train.meta.training_episodes == [0, 1, 2] and held_out.episodes == [3]
    assert train.meta.stats["action"]["count"][0] == 60 + 64 + 56

    train, _ = make_train_eval_datasets(train_config())
    assert train.meta.training_episodes is None and train.meta.stats["action"]["count"][0] == 229


@pytest.mark.slow
def test_lerobot_pam_train_trains_and_resumes_on_an_episode_subset(tmp_path, keypoints_pair):
    from safetensors.torch import load_file

    repo_id, root = EMBEDDED_REPO_IDS[KEYPOINTS], embedded_dataset_root(KEYPOINTS)
    cmd = train_command(
        repo_id, root, tmp_path / "train", 2, "--dataset.episodes=[0,1]", cli="lerobot-pam-train"
    )
    result = run(cmd)
    assert "FastLeRobotDataset" in result.stdout + result.stderr
    checkpoint = pretrained(tmp_path / "train", 2)
    (normalizer,) = checkpoint.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
    saved = load_file(normalizer)
    ref, _ = keypoints_pair
    expected = lerobot_stats_over(ref, [0, 1])
    for key in ("action", "observation.state", "observation.environment_state"):
        for name in ("mean", "std", "min", "max"):
            want = torch.as_tensor(expected[key][name], dtype=torch.float32)
            torch.testing.assert_close(saved[f"{key}.{name}"], want)
    full_mean = torch.as_tensor(ref.meta.stats["action"]["mean"], dtype=torch.float32)
    assert not torch.allclose(saved["action.mean"], full_mean)

    run(
        [
            str(BIN / "lerobot-pam-train"),
            f"--config_path={checkpoint / 'train_config.json'}",
            "--resume=true",
            "--steps=3",
            "--save_freq=3",
            "--policy.device=cpu",
        ]
    )
    assert (pretrained(tmp_path / "train", 3) / "model.safetensors").exists()


# ── the full keypoint port (full_data) ─────────────────────────────────────────────────────


@pytest.fixture(scope="module")
def full_root(tmp_path_factory):
    if not ZARR_PATH.exists():
        pytest.skip(f"{ZARR_PATH} not present")
    root = tmp_path_factory.mktemp("full") / "pusht_keypoints"
    port_pusht(ZARR_PATH, "test/pusht_keypoints", root, KEYPOINTS, progress=False)
    return root


@pytest.fixture(scope="module")
def full_pair(full_root):
    return pair("test/pusht_keypoints", full_root)


@pytest.mark.full_data
@needs_zarr
def test_full_port_random_items_equal_lerobots(full_pair):
    ref, fast = full_pair
    assert len(fast) == len(ref) == 25650
    indices = random.Random(0).sample(range(len(ref)), 3000)
    for batch_start in range(0, len(indices), 64):
        batch = indices[batch_start : batch_start + 64]
        for got, i in zip(fast.__getitems__(batch), batch, strict=True):
            assert_items_equal(got, ref[i], where=f"index {i}")


@pytest.mark.full_data
@needs_zarr
def test_full_port_episode_edges_equal_lerobots(full_pair):
    ref, fast = full_pair
    starts = np.asarray(ref.meta.episodes["dataset_from_index"])
    ends = np.asarray(ref.meta.episodes["dataset_to_index"])
    assert len(starts) == 206
    edges = sorted({*starts.tolist(), *(ends - 1).tolist(), *(starts + 1).tolist(), *(ends - 2).tolist()})
    assert_same_items(fast, ref, edges)


@pytest.mark.full_data
@needs_zarr
def test_full_port_episode_subset_equal_lerobots(full_root):
    episodes = [0, 5, 17, 100, 205]
    ref, fast = pair("test/pusht_keypoints", full_root, episodes=episodes)
    assert fast.absolute_to_relative_idx == ref.absolute_to_relative_idx
    assert (fast.num_frames, fast.num_episodes) == (ref.num_frames, ref.num_episodes)
    assert_same_items(fast, ref, range(len(ref)))
    use_training_episode_stats(fast)
    assert fast.meta.training_episodes == episodes
    assert fast.meta.stats["action"]["count"][0] == ref.num_frames
