"""The sketch-target step: on-the-fly targets from `index`, normalization, save/load, inference no-op."""

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root
from lerobot_pam.joint_paths import ConfigurationTable, training_anchors
from lerobot_pam.processor_pam import (
    CONFIGURATION,
    SKETCH_MAX,
    SKETCH_MIN,
    SKETCH_TARGET,
    PamSketchTargetStep,
    make_pam_pre_post_processors,
)
from lerobot_pam.sketch import SketchNormalizer, fit_sketch

ROOT = embedded_dataset_root(KEYPOINTS)


@pytest.fixture(scope="module")
def meta():
    return LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[KEYPOINTS], root=ROOT)


def pam_config(meta, **overrides) -> PamConfig:
    features = dataset_to_policy_features(meta.features)
    config = PamConfig(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        device="cpu",
        **overrides,
    )
    config._runtime_dataset_meta = meta
    return config


def test_targets_are_the_normalized_fit_of_the_remaining_path(meta):
    step = PamSketchTargetStep(dataset_root=str(ROOT), drop_n_last_frames=7)
    step.fit_statistics()
    table = ConfigurationTable.from_dataset(ROOT)
    index = torch.tensor([0, 17, 59, 60, 228])  # episode starts/ends included
    out = step(
        {"observation": {"observation.state": torch.zeros(5, 2, 2)}, "complementary_data": {"index": index}}
    )
    targets = out["complementary_data"][SKETCH_TARGET]
    assert targets.shape == (5, 11, 2)
    for row, frame in enumerate(index.tolist()):
        end = table.episode_end[frame]
        expected = fit_sketch(table.configurations[frame:end], 12, eps=table.eps)[1:]
        physical = step.normalizer.unnormalize(targets[row : row + 1])[0].numpy()
        np.testing.assert_allclose(physical, expected, atol=1e-3)
    assert np.allclose(
        targets[-1].numpy(), step.normalizer.normalize(torch.zeros(1, 11, 2))[0].numpy()
    )  # last frame


def test_statistics_cover_the_training_anchors(meta):
    step = PamSketchTargetStep(dataset_root=str(ROOT), drop_n_last_frames=7)
    step.fit_statistics()
    anchors = training_anchors(step.configuration_table(), step.drop_n_last_frames)
    assert len(anchors) == 229 - 4 * 7  # 4 episodes, 7 tail frames each never sampled
    normalized = step.normalizer.normalize(step.fit_anchors(anchors))
    assert normalized.min() >= -1 - 1e-5 and normalized.max() <= 1 + 1e-5
    assert torch.allclose(normalized.amin(0), torch.full((11, 2), -1.0), atol=1e-5)


def test_inference_batches_get_configuration_and_statistics_but_no_target(meta):
    step = PamSketchTargetStep(dataset_root=str(ROOT))
    step.fit_statistics()
    state = torch.tensor([[100.0, 200.0]])
    out = step({"observation": {"observation.state": state}, "complementary_data": {}})
    comp = out["complementary_data"]
    assert SKETCH_TARGET not in comp
    assert torch.equal(comp[CONFIGURATION], state)
    assert comp[SKETCH_MIN].shape == (11, 2) and comp[SKETCH_MAX].shape == (11, 2)


def test_statistics_round_trip_through_save_and_load(tmp_path, meta):
    config = pam_config(meta)
    pre, _ = make_pam_pre_post_processors(config, dataset_stats=meta.stats)
    pre.save_pretrained(tmp_path)
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    [original] = [s for s in pre.steps if isinstance(s, PamSketchTargetStep)]
    [restored] = [s for s in loaded.steps if isinstance(s, PamSketchTargetStep)]
    assert torch.equal(original.normalizer.minimum, restored._normalizer.minimum)
    assert torch.equal(original.normalizer.maximum, restored._normalizer.maximum)
    assert restored._table is None  # the dataset is only read when a training batch asks for it


def test_step_order_puts_sketch_before_device_and_normalizer(meta):
    pre, post = make_pam_pre_post_processors(pam_config(meta), dataset_stats=meta.stats)
    names = [type(s).__name__ for s in pre.steps]
    assert (
        names.index("PamSketchTargetStep")
        < names.index("DeviceProcessorStep")
        < names.index("NormalizerProcessorStep")
    )
    pre_only, _ = make_pam_pre_post_processors(pam_config(meta, use_sketch=False), dataset_stats=meta.stats)
    assert "PamSketchTargetStep" not in [type(s).__name__ for s in pre_only.steps]


def test_training_batch_without_dataset_gives_clear_error():
    step = PamSketchTargetStep(dataset_root=None)
    with pytest.raises(ValueError, match="sketch_dataset_root"):
        step({"observation": {}, "complementary_data": {"index": torch.tensor([0])}})


def test_bad_dataset_root_names_the_fix(tmp_path, meta):
    with pytest.raises(FileNotFoundError, match="sketch_dataset_root"):
        make_pam_pre_post_processors(
            pam_config(meta, sketch_dataset_root=str(tmp_path)), dataset_stats=meta.stats
        )


def test_normalizer_constant_dims_keep_unit_scale():
    targets = torch.stack(
        [torch.tensor([[0.0, 5.0]]), torch.tensor([[2.0, 5.0]])]
    )  # (2, 1, 2): dim 1 constant
    normalizer = SketchNormalizer.from_targets(targets)
    out = normalizer.normalize(targets)
    assert out[:, 0, 0].tolist() == [-1.0, 1.0] and out[:, 0, 1].tolist() == [0.0, 0.0]
    torch.testing.assert_close(normalizer.unnormalize(out), targets)


def episodes_only_root(tmp_path, episodes) -> str:
    """A copy of the embedded dataset's parquet and info.json holding only `episodes` (global indices kept)."""
    import shutil

    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    table = pq.read_table(ROOT / "data" / "chunk-000" / "file-000.parquet")
    subset = table.filter(pc.is_in(table.column("episode_index"), value_set=pa_array(episodes)))
    (tmp_path / "data" / "chunk-000").mkdir(parents=True)
    (tmp_path / "meta").mkdir()
    pq.write_table(subset, tmp_path / "data" / "chunk-000" / "file-000.parquet")
    shutil.copy(ROOT / "meta" / "info.json", tmp_path / "meta" / "info.json")
    return str(tmp_path)


def pa_array(values):
    import pyarrow as pa

    return pa.array(values, type=pa.int64())


@pytest.mark.parametrize("episodes", [[0, 1], [2, 3]])
def test_statistics_and_eps_come_from_the_training_episodes_only(tmp_path, episodes):
    """meta.training_episodes: min/max and eps are those of a dataset of these episodes alone."""
    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[KEYPOINTS], root=ROOT)
    meta.training_episodes = episodes
    pre, _ = make_pam_pre_post_processors(pam_config(meta), dataset_stats=meta.stats, dataset_meta=meta)
    [step] = [s for s in pre.steps if isinstance(s, PamSketchTargetStep)]
    alone = PamSketchTargetStep(dataset_root=episodes_only_root(tmp_path, episodes), drop_n_last_frames=7)
    alone.fit_statistics()
    everything = PamSketchTargetStep(dataset_root=str(ROOT), drop_n_last_frames=7)
    everything.fit_statistics()
    assert torch.equal(step.normalizer.minimum, alone.normalizer.minimum)
    assert torch.equal(step.normalizer.maximum, alone.normalizer.maximum)
    assert step.configuration_table().eps == alone.configuration_table().eps
    assert not torch.equal(step.normalizer.minimum, everything.normalizer.minimum)
    assert not torch.equal(step.normalizer.maximum, everything.normalizer.maximum)
    # eps follows the largest coordinate range: episodes 0-1 span the whole dataset's y range, 2-3 do not
    assert (step.configuration_table().eps != everything.configuration_table().eps) == (episodes == [2, 3])
    assert step.get_config()["training_episodes"] == episodes
    # targets still exist for every frame, held-out episodes included
    out = step({"observation": {}, "complementary_data": {"index": torch.tensor([0, 228])}})
    assert out["complementary_data"][SKETCH_TARGET].shape == (2, 11, 2)


def test_unknown_training_episodes_name_the_problem():
    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[KEYPOINTS], root=ROOT)
    meta.training_episodes = [1, 7]
    with pytest.raises(ValueError, match=r"Training episodes \[7\] are not episodes of this dataset"):
        make_pam_pre_post_processors(pam_config(meta), dataset_stats=meta.stats, dataset_meta=meta)


@pytest.mark.parametrize("subset", [{"episodes": [0, 1]}, {"eval_split": 0.25}])
def test_plain_lerobot_train_on_an_episode_subset_is_refused(monkeypatch, subset):
    """lerobot-train hands plugins no episode split: a subset there would leak held-out stats. The run's
    parsed config is what counts (a flag or a --config_path file alike), not sys.argv."""
    from types import SimpleNamespace

    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[KEYPOINTS], root=ROOT)  # no training_episodes
    parsed = SimpleNamespace(dataset=SimpleNamespace(**{"episodes": None, "eval_split": 0.0, **subset}))
    monkeypatch.setattr("lerobot_pam.training_checks.training_config", lambda: parsed)
    monkeypatch.setattr(
        "sys.argv", ["lerobot-train", "--config_path=cfg.json"]
    )  # nothing on the command line
    with pytest.raises(ValueError, match=r"Run lerobot-pam-train with the same flags"):
        make_pam_pre_post_processors(pam_config(meta), dataset_stats=meta.stats, dataset_meta=meta)
    meta.training_episodes = [0, 1]  # what lerobot-pam-train records
    make_pam_pre_post_processors(pam_config(meta), dataset_stats=meta.stats, dataset_meta=meta)


def test_a_streaming_training_run_is_refused_once_with_the_reason(monkeypatch):
    from types import SimpleNamespace

    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[KEYPOINTS], root=ROOT)
    meta.training_episodes = None
    parsed = SimpleNamespace(dataset=SimpleNamespace(episodes=None, eval_split=0.0, streaming=True))
    monkeypatch.setattr("lerobot_pam.processor_pam.training_config", lambda: parsed)
    with pytest.raises(
        ValueError, match=r"PAM does not train from a streaming dataset.*without --dataset.streaming"
    ):
        make_pam_pre_post_processors(pam_config(meta), dataset_stats=meta.stats, dataset_meta=meta)


def test_lerobot_pam_train_refuses_streaming_before_reading_anything():
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_pam.train import make_train_eval_datasets

    dataset = DatasetConfig(repo_id=EMBEDDED_REPO_IDS[KEYPOINTS], root=str(ROOT), streaming=True)
    config = TrainPipelineConfig(dataset=dataset, policy=PamConfig(device="cpu"))
    with pytest.raises(ValueError, match=r"PAM does not train from a streaming dataset"):
        make_train_eval_datasets(config)
