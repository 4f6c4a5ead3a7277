"""ALOHA from a camera: `aloha_state` with `obs_type=pixels_agent_pos` (the top camera rendered at a small
size with cheap settings, the joints, no object pose), its recorder mode, and LeRobot's CLIs on both."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from clis import BIN, aloha_eval_command, pretrained, record_aloha, run, train_command

pytest.importorskip("gym_aloha", reason="gym_aloha is not installed (pip install 'lerobot[aloha]')")

from lerobot_pam.aloha import rendering  # noqa: E402  (sets MUJOCO_GL before mujoco loads)
from lerobot_pam.aloha.state_env import AlohaStateEnv  # noqa: E402

REPEAT = 10  # 5 Hz control, where state-based PAM works on TransferCube
SIZE = (96, 128)
RENDER_PROBLEM = rendering.rendering_problem()
needs_rendering = pytest.mark.skipif(
    RENDER_PROBLEM is not None, reason=f"no headless MuJoCo rendering: {RENDER_PROBLEM}"
)


def camera_config(**overrides):
    from lerobot_env_aloha_state import AlohaStateEnvConfig

    settings = {"task": "AlohaTransferCube-v0", "action_repeat": REPEAT, "obs_type": "pixels_agent_pos"}
    return AlohaStateEnvConfig(**(settings | overrides))


def test_the_camera_config_maps_the_top_camera_and_the_joints_and_no_object_pose():
    from lerobot.configs.types import FeatureType
    from lerobot.envs.utils import env_to_policy_features

    config = camera_config()
    features = env_to_policy_features(config)
    assert set(features) == {"action", "observation.state", "observation.images.top"}
    image = features["observation.images.top"]
    assert image.type is FeatureType.VISUAL and image.shape == (3, *SIZE)  # LeRobot's channel-first
    kwargs = config.gym_kwargs
    assert (
        kwargs["obs_type"] == "pixels_agent_pos"
        and (kwargs["observation_height"], kwargs["observation_width"]) == SIZE
    )
    assert kwargs["render_shadows"] is None and kwargs["render_antialias"] is None  # the env decides
    assert "observation.images.top" not in env_to_policy_features(camera_config(obs_type="state"))


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"obs_type": "pixels"}, r"obs_type must be one of \['state', 'pixels_agent_pos'\]"),
        ({"observation_height": 4}, "must be 8..1024 pixels"),
    ],
)
def test_the_camera_config_names_the_bad_option(overrides, message):
    with pytest.raises(ValueError, match=message):
        camera_config(**overrides)


@needs_rendering
def test_camera_observations_are_rendered_at_their_size_with_the_cheap_settings():
    import gymnasium as gym

    config = camera_config()
    env = gym.make(config.gym_id, disable_env_checker=True, **config.gym_kwargs)  # as lerobot-eval does
    observation, _ = env.reset(seed=3)
    assert set(observation) == {"agent_pos", "pixels"} and set(observation["pixels"]) == {"top"}
    frame = observation["pixels"]["top"]
    assert frame.shape == (*SIZE, 3) and frame.dtype == np.uint8 and frame.flags["C_CONTIGUOUS"]
    assert env.observation_space.contains(observation) and frame.std() > 0
    physics = env.unwrapped.physics
    assert (physics.model.vis.quality.shadowsize, physics.model.vis.quality.offsamples) == (0, 0)
    np.testing.assert_array_equal(frame, physics.render(height=SIZE[0], width=SIZE[1], camera_id="top"))
    arm = np.array([0.3, -0.7, 1.0, 0.0, -0.1, 0.0])
    moved, *_ = env.step(np.r_[arm, 0.5, arm, 0.5].astype(np.float32))
    assert np.abs(moved["pixels"]["top"].astype(int) - frame).max() > 50  # the arms moved in the picture
    env.close()
    shaded = AlohaStateEnv("transfer_cube", obs_type="pixels_agent_pos", render_shadows=True)
    assert shaded.physics.model.vis.quality.shadowsize > 0  # asked for: kept
    assert shaded.physics.model.vis.quality.offsamples == 0
    shaded.close()
    videos = AlohaStateEnv("transfer_cube")  # state observations: gym_aloha's own look for the videos
    assert videos.physics.model.vis.quality.shadowsize > 0 and videos.physics.model.vis.quality.offsamples > 0
    videos.close()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("aloha_camera") / "transfer_cube"
    printed = record_aloha(root, "local/aloha_camera_test", "camera", 1, REPEAT)
    assert (
        "--env.obs_type=pixels_agent_pos --env.observation_height=96 --env.observation_width=128 "
        f"--env.action_repeat={REPEAT}"
    ) in printed
    return root


@needs_rendering
def test_a_camera_recording_stores_the_frames_the_env_shows_the_policy(recorded):
    """Replaying the recorded actions from the recorded seed, the env's observation at each step is the
    dataset's frame (up to the video codec) and its joints are the dataset's state, exactly."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((recorded / "meta" / "info.json").read_text())
    features = info["features"]
    assert features["observation.images.top"]["shape"] == [*SIZE, 3]
    assert features["observation.images.top"]["dtype"] == "video" and info["fps"] == 50 // REPEAT
    assert "observation.environment_state" not in features
    summary = json.loads((recorded / "pam_recording.json").read_text())
    assert summary["obs_type"] == "camera" and summary["image_size"] == list(SIZE)
    assert summary["camera_render"] == {"shadowsize": 0, "offsamples": 0}
    dataset = LeRobotDataset("local/aloha_camera_test", root=recorded)
    env = AlohaStateEnv("transfer_cube", action_repeat=REPEAT, obs_type="pixels_agent_pos")
    observation, _ = env.reset(seed=summary["seeds"][0])
    shown = []
    for t in range(len(dataset)):
        item = dataset[t]
        np.testing.assert_array_equal(
            item["observation.state"].numpy(), observation["agent_pos"].astype(np.float32)
        )
        shown.append(observation["pixels"]["top"].astype(float))
        stored = item["observation.images.top"].permute(1, 2, 0).numpy() * 255  # LeRobot's float CHW
        assert np.abs(stored - shown[-1]).mean() < 3, t  # the codec's loss only
        observation, *_ = env.step(item["action"].numpy())
    env.close()
    last = dataset[len(dataset) - 1]["observation.images.top"].permute(1, 2, 0).numpy() * 255
    assert np.abs(last - shown[0]).mean() > 3  # the scene changed over the episode: the check can tell


@needs_rendering
@pytest.mark.slow
def test_train_from_the_camera_then_eval_in_the_camera_env(recorded, tmp_path):
    from lerobot_pam.configuration_pam import PamConfig

    train_dir = tmp_path / "train"
    run(
        train_command(
            "local/aloha_camera_test",
            recorded,
            train_dir,
            2,
            "--policy.num_control_points=6",
            "--policy.vision_backbone_width=16",
            "--policy.crop_shape=[88,120]",
            batch_size=2,
        )
    )
    checkpoint = pretrained(train_dir, 2)
    config = PamConfig.from_pretrained(checkpoint)
    assert set(config.image_features) == {"observation.images.top"}
    assert "observation.environment_state" not in config.input_features
    run(
        aloha_eval_command(
            checkpoint, tmp_path / "eval", REPEAT, "--env.obs_type=pixels_agent_pos", "--env.episode_length=3"
        )
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2

    video = tmp_path / "viz.mp4"  # env type, task and rate from the recording's notes
    result = run(
        [
            str(BIN / "lerobot-pam-visualize"),
            f"--policy.path={checkpoint}",
            "--max-steps=2",
            f"--output={video}",
        ]
    )
    assert re.search(r"viz\.mp4: [12] steps, 1 replans", result.stdout), result.stdout
    assert video.stat().st_size > 0


def test_visualize_tells_a_camera_checkpoint_by_its_recording_and_names_the_flag_without_it(tmp_path):
    from lerobot_pam.viz import _env_type_of, _task_of

    checkpoint, data = tmp_path / "pretrained_model", tmp_path / "data"
    checkpoint.mkdir()
    features = {"observation.state": {"shape": [14]}, "observation.images.top": {"shape": [3, *SIZE]}}
    (checkpoint / "config.json").write_text(json.dumps({"input_features": features}))
    (checkpoint / "train_config.json").write_text(json.dumps({"dataset": {"root": str(data)}}))
    assert _env_type_of(checkpoint) == "aloha"  # the data is not here: gym_aloha's own camera env
    with pytest.raises(ValueError, match="pass --env.task=transfer_cube or --env.task=insertion"):
        _task_of(checkpoint, "aloha_state")
    data.mkdir()
    (data / "pam_recording.json").write_text(json.dumps({"obs_type": "camera", "task": "transfer_cube"}))
    assert _env_type_of(checkpoint) == "aloha_state"
    assert _task_of(checkpoint, "aloha_state") == "transfer_cube"
