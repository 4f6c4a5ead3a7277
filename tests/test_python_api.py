"""PAM from Python, as LeRobot users load policies: the correct few lines act in the robot's units, and
processors built without the checkpoint's statistics are refused with the fix, never a blind policy."""

from __future__ import annotations

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_ENV_STATE
from test_policy import tiny_config

from lerobot_pam.checkpoints import shipped_checkpoint
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root
from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.processor_pam import PamSketchTargetStep, make_pam_pre_post_processors

FIX = r"make_pre_post_processors\(policy.config, pretrained_path=<checkpoint>\)"


@pytest.fixture(scope="module")
def raw_observation() -> dict[str, torch.Tensor]:
    """One unbatched keypoint Push-T observation in the robot's units (pixels, 0..512)."""
    dataset = LeRobotDataset(EMBEDDED_REPO_IDS[KEYPOINTS], root=embedded_dataset_root(KEYPOINTS))
    frame = dataset[10]
    return {key: frame[key] for key in ("observation.state", "observation.environment_state")}


def test_the_few_correct_lines_act_in_the_robots_units(raw_observation):
    path = shipped_checkpoint()
    policy = PamPolicy.from_pretrained(path)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(path))
    torch.manual_seed(0)
    action = postprocessor(policy.select_action(preprocessor(raw_observation)))
    assert action.shape == (1, 2)
    state = raw_observation["observation.state"]
    assert (action.abs() > 2).all() and ((action >= 0) & (action <= 512)).all()  # pixels, not the clip range
    assert (action[0] - state).abs().max() < 100  # a converged pusher moves a short way per 10 Hz step
    torch.testing.assert_close(policy.last_sketch_path[0, 0], state)  # the sketch starts where the pusher is


def test_processors_without_the_checkpoint_are_refused_with_the_fix():
    policy = PamPolicy.from_pretrained(shipped_checkpoint())
    missing = r"no normalization statistics for \['action', 'observation.environment_state', "
    with pytest.raises(ValueError, match=missing):
        make_pre_post_processors(policy.config)  # the trap: no pretrained_path
    with pytest.raises(ValueError, match=FIX):
        make_pre_post_processors(policy.config)


def test_the_action_only_policy_is_refused_too_and_training_is_not():
    config = tiny_config(use_sketch=False)
    with pytest.raises(ValueError, match=FIX):
        make_pam_pre_post_processors(config)
    bounds = {"min": torch.zeros(2), "max": torch.ones(2)}
    env_bounds = {"min": torch.zeros(4), "max": torch.ones(4)}
    stats = {"observation.state": bounds, "action": bounds, OBS_ENV_STATE: env_bounds}
    preprocessor, _ = make_pam_pre_post_processors(config, dataset_stats=stats)  # what training passes
    observation = {"observation.state": torch.tensor([0.5, 1.0]), OBS_ENV_STATE: torch.ones(4)}
    torch.testing.assert_close(preprocessor(observation)["observation.state"], torch.tensor([[0.0, 1.0]]))


def test_a_sketch_step_without_statistics_refuses_inference_batches():
    step = PamSketchTargetStep()  # neither fitted on a dataset nor loaded from a checkpoint
    inference = {"observation": {"observation.state": torch.zeros(1, 2)}, "complementary_data": {}}
    with pytest.raises(ValueError, match="sketch step has no statistics.*" + FIX):
        step(inference)
    step.load_state_dict({"sketch_min": -torch.ones(11, 2), "sketch_max": torch.ones(11, 2)})
    assert step(inference)["complementary_data"]["pam.sketch_min"].shape == (11, 2)
