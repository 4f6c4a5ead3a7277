"""A checkpoint travels: it holds no machine path, fine-tunes on the data it is given (sketch
statistics and tolerance refitted, as LeRobot refits its normalizer), resumes only on its own data,
and knows the control rate it was trained at."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from clis import BIN, pretrained, run, train_command
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.processor import PolicyProcessorPipeline
from test_processor import pam_config

from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root
from lerobot_pam.processor_pam import (
    CONTENT_KEY,
    SKETCH_TARGET,
    PamSketchTargetStep,
    make_pam_pre_post_processors,
)

ROOT_A = embedded_dataset_root(KEYPOINTS)
REPO_A, REPO_B = EMBEDDED_REPO_IDS[KEYPOINTS], "local/pusht_keypoints_last_two"


@pytest.fixture(scope="module")
def root_b(tmp_path_factory) -> Path:
    """Dataset B: the embedded keypoint dataset without its first two episodes (LeRobot's own tool)."""
    from lerobot.datasets.dataset_tools import delete_episodes

    root = tmp_path_factory.mktemp("b") / "pusht_keypoints_last_two"
    delete_episodes(LeRobotDataset(REPO_A, root=ROOT_A), [0, 1], output_dir=root, repo_id=REPO_B)
    return root


def sketch_step(pretrained: Path) -> PamSketchTargetStep:
    pre = PolicyProcessorPipeline.from_pretrained(pretrained, config_filename="policy_preprocessor.json")
    return next(step for step in pre.steps if isinstance(step, PamSketchTargetStep))


def fresh_step(repo_id: str, root: Path) -> tuple[PamSketchTargetStep, LeRobotDatasetMetadata]:
    """What a fresh training run on (repo_id, root) builds."""
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    meta.training_episodes = None
    pre, _ = make_pam_pre_post_processors(pam_config(meta), dataset_stats=meta.stats, dataset_meta=meta)
    return next(step for step in pre.steps if isinstance(step, PamSketchTargetStep)), meta


@pytest.fixture(scope="module")
def checkpoint_a(tmp_path_factory) -> Path:
    """A tiny PAM trained 2 steps on dataset A (the embedded keypoint Push-T data)."""
    output_dir = tmp_path_factory.mktemp("a") / "train"
    run(train_command(REPO_A, ROOT_A, output_dir, 2, cli="lerobot-pam-train"))
    return pretrained(output_dir, 2)


@pytest.mark.slow
@pytest.mark.parametrize("cli", ["lerobot-pam-train", "lerobot-train"])
def test_fine_tuning_on_another_dataset_refits_the_sketch_statistics(tmp_path, checkpoint_a, root_b, cli):
    run(train_command(REPO_B, root_b, tmp_path / "b", 2, cli=cli, policy=(f"--policy.path={checkpoint_a}",)))
    checkpoint_b = pretrained(tmp_path / "b", 2)
    tuned, original = sketch_step(checkpoint_b), sketch_step(checkpoint_a)
    fresh, meta_b = fresh_step(REPO_B, root_b)
    assert torch.equal(tuned.normalizer.minimum, fresh.normalizer.minimum)
    assert torch.equal(tuned.normalizer.maximum, fresh.normalizer.maximum)
    assert not torch.equal(tuned.normalizer.minimum, original.normalizer.minimum)
    assert tuned._eps == fresh.configuration_table().eps != original._eps
    assert tuned.fitted_on == fresh.fitted_on
    assert tuned.fitted_on == {
        "total_episodes": 2,
        "total_frames": meta_b.total_frames,
        "fps": 10,
        CONTENT_KEY: fresh.configuration_table().digest(),
    }
    # the sketch targets B's frames get are those of a fresh run on B
    tuned.bind_dataset(meta_b, refit=False)
    frames = {"observation": {}, "complementary_data": {"index": torch.arange(meta_b.total_frames)}}
    assert torch.equal(
        tuned(frames)["complementary_data"][SKETCH_TARGET], fresh(frames)["complementary_data"][SKETCH_TARGET]
    )
    # nothing in either checkpoint names a dataset folder of this machine (config.json's pretrained_path is
    # LeRobot's record of the checkpoint fine-tuned from; lerobot-pam-export drops it)
    for checkpoint in (checkpoint_a, checkpoint_b):
        config = json.loads((checkpoint / "config.json").read_text())
        config.pop("pretrained_path")
        texts = [
            (checkpoint / name).read_text()
            for name in ("policy_preprocessor.json", "policy_postprocessor.json")
        ]
        for text in [*texts, json.dumps(config)]:
            assert (
                str(tmp_path.parent) not in text and str(ROOT_A) not in text and '"dataset_root"' not in text
            )
        assert config["training_fps"] == 10


@pytest.mark.slow
def test_resuming_on_another_dataset_is_refused_naming_both(tmp_path, checkpoint_a, root_b):
    resume = tmp_path / "train"  # a copy: resuming writes into the run folder
    shutil.copytree(checkpoint_a.parents[2], resume)
    config = pretrained(resume, 2) / "train_config.json"
    result = run(
        [
            str(BIN / "lerobot-pam-train"),
            f"--config_path={config}",
            "--resume=true",
            "--steps=4",
            f"--dataset.root={root_b}",
            f"--dataset.repo_id={REPO_B}",
            f"--output_dir={resume}",
        ],
        check=False,
    )
    assert result.returncode != 0
    assert "Resuming PAM on a dataset" in result.stderr and "fine-tune on this one" in result.stderr, (
        result.stderr[-3000:]
    )


@pytest.mark.slow
def test_plain_lerobot_train_reads_the_subset_from_a_config_file(tmp_path, checkpoint_a):
    """The subset refusal sees the parsed config: episodes inside a --config_path file count like a flag."""
    config = json.loads((checkpoint_a / "train_config.json").read_text())
    config["dataset"]["episodes"] = [0, 1]
    config["output_dir"], config["resume"] = str(tmp_path / "subset"), False
    path = tmp_path / "subset.json"
    path.write_text(json.dumps(config))
    result = run([str(BIN / "lerobot-train"), f"--config_path={path}"], check=False)
    assert result.returncode != 0
    assert "--dataset.episodes=[0,1]: plain lerobot-train does not tell the policy" in result.stderr, (
        result.stderr[-3000:]
    )


SHIPPED_PAM = Path(__file__).resolve().parents[1] / "benchmarks/checkpoints/pusht_keypoints/pam_seed0"


@pytest.mark.slow
def test_fine_tuning_a_shipped_export_moves_the_saved_weights_from_the_first_steps(tmp_path):
    """The issue-38 probe: 30 steps at lr 1e-3 with EMA on. The average restarts from the shipped
    (EMA-only) weights at step 0, so the saved EMA follows the trained weights instead of staying at the
    old checkpoint (before: 6,285 + 30 steps of warm-up, a saved EMA that moved 8e-4 against 3e-2)."""
    from safetensors.torch import load_file

    steps = 30
    policy = (
        f"--policy.path={SHIPPED_PAM}",
        "--policy.use_ema=true",
        "--policy.optimizer_lr=1e-3",
        "--policy.scheduler_warmup_steps=0",
    )
    run(train_command(REPO_A, ROOT_A, tmp_path / "ft", steps, policy=policy))
    saved = load_file(pretrained(tmp_path / "ft", steps) / "model.safetensors")
    shipped = load_file(SHIPPED_PAM / "model.safetensors")
    assert int(saved["ema_step"]) == steps
    weights = [key.removeprefix("model.") for key in shipped if key.startswith("model.") and "weight" in key]

    def moved(prefix: str) -> float:
        return max((saved[prefix + k] - shipped["model." + k]).abs().max().item() for k in weights)

    trained, averaged = moved("model."), moved("average.")
    assert trained > 5e-3, trained
    assert averaged > 0.2 * trained, (averaged, trained)


def copy_of_a(folder: Path, shift_episode: int | None = None) -> LeRobotDatasetMetadata:
    """Dataset A copied to `folder`; `shift_episode`: that episode's states moved by 0.5 (a re-recording of
    the same size: same episodes, frames and fps)."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    shutil.copytree(ROOT_A, folder)
    if shift_episode is not None:
        for path in (folder / "data").rglob("*.parquet"):
            table = pq.read_table(path)
            states = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False))
            states[table.column("episode_index").to_numpy() == shift_episode] += 0.5
            column = pa.array(list(states), type=table.schema.field("observation.state").type)
            pq.write_table(
                table.set_column(
                    table.schema.get_field_index("observation.state"), "observation.state", column
                ),
                path,
            )
    meta = LeRobotDatasetMetadata(REPO_A, root=folder)
    meta.training_episodes = None
    return meta


def test_resuming_on_a_re_recorded_dataset_of_the_same_size_is_refused(tmp_path):
    """The resume fingerprint holds the configurations' digest, not only the size: a dataset of the same
    episodes, frames and fps with other states is refused; a byte-identical copy elsewhere resumes."""
    step, meta_a = fresh_step(REPO_A, ROOT_A)
    step.bind_dataset(copy_of_a(tmp_path / "copy"), refit=False)  # the same data in another folder
    altered = copy_of_a(tmp_path / "re_recorded", shift_episode=1)
    assert (altered.total_episodes, altered.total_frames, altered.fps) == (
        meta_a.total_episodes,
        meta_a.total_frames,
        meta_a.fps,
    )
    with pytest.raises(ValueError, match="Resuming PAM on a dataset"):
        step.bind_dataset(altered, refit=False)
    step.fitted_on.pop(CONTENT_KEY)  # a step saved before the digest: its size and fps are all it can check
    step.bind_dataset(altered, refit=False)


def test_a_sketch_dataset_root_is_never_saved_and_must_be_the_training_data(tmp_path, root_b):
    """--policy.sketch_dataset_root is this run's folder: config.json holds null, so a fine-tune reads the
    data it is given; and a root that is not the training dataset (or a copy) is refused, naming both."""
    from test_policy import tiny_config

    from lerobot_pam.modeling_pam import PamPolicy

    policy = PamPolicy(tiny_config(sketch_dataset_root=str(ROOT_A)))
    policy.save_pretrained(tmp_path / "saved")
    assert json.loads((tmp_path / "saved" / "config.json").read_text())["sketch_dataset_root"] is None
    assert policy.config.sketch_dataset_root == str(ROOT_A)  # the running policy keeps it
    step, meta_a = fresh_step(REPO_A, ROOT_A)
    config = pam_config(meta_a, sketch_dataset_root=str(root_b))
    with pytest.raises(ValueError, match="is not the dataset this run trains on"):
        step.bind_dataset(meta_a, config, refit=False)
    with pytest.raises(ValueError, match="is not the dataset this run trains on"):
        make_pam_pre_post_processors(config, dataset_stats=meta_a.stats, dataset_meta=meta_a)
    copy = copy_of_a(tmp_path / "copy")
    step.bind_dataset(meta_a, pam_config(meta_a, sketch_dataset_root=str(copy.root)), refit=False)
    assert step.dataset_root == str(copy.root)
