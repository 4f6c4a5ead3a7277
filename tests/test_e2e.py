"""End to end through LeRobot's own CLIs, as subprocesses, on the embedded Push-T data."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from clis import BIN, pretrained, run, train_command

from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, PIXELS, embedded_dataset_root


def train(obs_type: str, output_dir: Path, steps: int, extra: list[str] = ()) -> Path:
    """A tiny PAM on the embedded `obs_type` data, checkpoints halfway and at the end; the last one."""
    repo_id, root = EMBEDDED_REPO_IDS[obs_type], embedded_dataset_root(obs_type)
    run(train_command(repo_id, root, output_dir, steps, *extra, save_freq=max(1, steps // 2)))
    return pretrained(output_dir, steps)


def evaluate(checkpoint: Path, obs_type: str, output_dir: Path) -> dict:
    run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--env.type=pusht",
            f"--env.obs_type={obs_type}",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
            "--policy.device=cpu",
            "--env.episode_length=20",
            f"--output_dir={output_dir}",
        ]
    )
    return json.loads((output_dir / "eval_info.json").read_text())


def test_plugin_discovery_in_a_fresh_process():
    code = (
        "import sys\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "assert 'pam' not in PreTrainedConfig.get_known_choices()\n"
        "assert 'lerobot_pam' not in sys.modules\n"
        "register_third_party_plugins()\n"
        "assert 'pam' in PreTrainedConfig.get_known_choices(), PreTrainedConfig.get_known_choices()\n"
        "from lerobot.policies.factory import get_policy_class\n"
        "print(get_policy_class('pam').__name__)\n"
    )
    result = run([sys.executable, "-c", code])
    assert result.stdout.strip().endswith("PamPolicy")


@pytest.fixture(scope="module")
def keypoint_run(tmp_path_factory) -> Path:
    """4 steps on the embedded keypoints, checkpoints at steps 2 and 4 (the resume test adds step 6)."""
    train_dir = tmp_path_factory.mktemp("e2e_keypoints") / "train"
    train(KEYPOINTS, train_dir, steps=4)
    return train_dir


@pytest.mark.slow
def test_train_eval_resume_on_keypoints(keypoint_run, tmp_path):
    checkpoint = pretrained(keypoint_run, 4)
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "pam" and config["num_control_points"] == 12
    assert (checkpoint / "policy_preprocessor_step_3_pam_sketch_targets.safetensors").exists()
    info = evaluate(checkpoint, KEYPOINTS, tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2 and 0.0 <= info["overall"]["avg_max_reward"] <= 1.0
    # resume from the step-2 checkpoint and finish at step 6
    resume_config = pretrained(keypoint_run, 2) / "train_config.json"
    run(
        [
            str(BIN / "lerobot-train"),
            f"--config_path={resume_config}",
            "--resume=true",
            "--steps=6",
            "--policy.device=cpu",
        ]
    )
    step = json.loads((keypoint_run / "checkpoints/000006/training_state/training_step.json").read_text())
    assert step["step"] == 6


@pytest.mark.slow
def test_train_eval_on_pixels(tmp_path):
    checkpoint = train(PIXELS, tmp_path / "train", steps=2)
    info = evaluate(checkpoint, PIXELS, tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2


@pytest.mark.slow
def test_checkpoint_round_trip_with_processors_gives_identical_actions(keypoint_run):
    """Saved policy + processors reload to the same actions for the same seed."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_pam.modeling_pam import PamPolicy
    from lerobot_pam.processor_pam import SKETCH_MIN, SKETCH_TARGET

    checkpoint = pretrained(keypoint_run, 2)
    policy = PamPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    dataset = LeRobotDataset(EMBEDDED_REPO_IDS[KEYPOINTS], root=embedded_dataset_root(KEYPOINTS))
    frame = dataset[10]
    observation = {
        k: v for k, v in frame.items() if k in ("observation.state", "observation.environment_state")
    }
    batch = pre(observation)
    assert SKETCH_TARGET not in batch and SKETCH_MIN in batch  # inference: no target, stats restored
    outputs = []
    for _ in range(2):
        reloaded = PamPolicy.from_pretrained(checkpoint)
        actions, path = reloaded.predict_action_chunk(
            batch, return_sketch=True, generator=torch.Generator().manual_seed(3)
        )
        outputs.append((post(actions), path))
    assert torch.equal(outputs[0][0], outputs[1][0]) and torch.equal(outputs[0][1], outputs[1][1])
    torch.testing.assert_close(outputs[0][1][0, 0], frame["observation.state"].float())
