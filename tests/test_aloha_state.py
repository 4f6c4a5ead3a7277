"""ALOHA with object state: the `aloha_state` env plugin, the state recorder, LeRobot's CLIs on both.

The env contract (observations, features, action repeat, success) runs without rendering; the
`render()` check and the lerobot-eval / visualizer runs (which render videos) skip when MuJoCo
cannot render headless here.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from clis import BIN, aloha_eval_command, pretrained, record_aloha, run, train_command

pytest.importorskip("gym_aloha", reason="gym_aloha is not installed (pip install 'lerobot[aloha]')")

from lerobot_pam.aloha import rendering  # noqa: E402  (sets MUJOCO_GL before mujoco loads)
from lerobot_pam.aloha.expert import STATE_NAMES  # noqa: E402
from lerobot_pam.aloha.state_env import ENV_STATE_NAMES, GYM_TASKS, AlohaStateEnv  # noqa: E402

REPEAT = 5  # the test recording and evaluation: 10 Hz control
RENDER_PROBLEM = rendering.rendering_problem()
needs_rendering = pytest.mark.skipif(
    RENDER_PROBLEM is not None, reason=f"no headless MuJoCo rendering: {RENDER_PROBLEM}"
)
START_POSE = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])  # gym_aloha's START_ARM_POSE, per arm


def hold_command(env) -> np.ndarray:
    """A 14-d command: the arms' start pose, nudged, grippers half open."""
    arm = START_POSE + np.array([0.2, 0.1, -0.1, 0.0, 0.1, 0.0])
    return np.r_[arm, 0.5, arm, 0.5].astype(np.float32)


# ----------------------------------------------------------------------------- the plugin's config


def test_plugin_is_discovered_and_maps_features_for_both_tasks():
    import gymnasium as gym
    from lerobot.configs.types import FeatureType
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # what lerobot-eval and lerobot-train do first
    config_class = EnvConfig.get_choice_class("aloha_state")
    for task, env_dim in (("AlohaTransferCube-v0", 7), ("AlohaInsertion-v0", 14)):
        config = config_class(task=task)
        assert config.type == "aloha_state" and config.fps == 50 and config.episode_length == 400
        features = env_to_policy_features(config)
        assert set(features) == {"action", "observation.state", "observation.environment_state"}
        assert features["observation.state"].type is FeatureType.STATE and features[
            "observation.state"
        ].shape == (14,)
        assert features["observation.environment_state"].type is FeatureType.ENV
        assert (
            features["observation.environment_state"].shape
            == (env_dim,)
            == (len(ENV_STATE_NAMES[GYM_TASKS[task]]),)
        )
        assert features["action"].type is FeatureType.ACTION and features["action"].shape == (14,)
        assert config.gym_id == f"lerobot_env_aloha_state/{task}" and config.gym_id in gym.registry
    held = config_class(task="AlohaTransferCube-v0", action_repeat=REPEAT)
    assert held.fps == 10 and held.episode_length == 80  # 8 s at 10 Hz
    assert held.gym_kwargs["action_repeat"] == REPEAT and held.gym_kwargs["max_episode_steps"] == 80
    assert held.gym_kwargs["action_interpolation"] == "linear" and held.gym_kwargs["render_shadows"] is None


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"task": "AlohaPegInHole-v0"}, "not an aloha_state task"),
        ({"action_repeat": 3}, "must divide"),
        ({"action_repeat": 0}, "must divide"),
        ({"action_repeat": 5, "fps": 50}, "contradicts --env.action_repeat=5"),
        ({"episode_length": 0}, "must be >= 1"),
        ({"action_interpolation": "cubic"}, "action_interpolation must be one of"),
    ],
)
def test_plugin_config_names_the_bad_option(kwargs, message):
    from lerobot_env_aloha_state import AlohaStateEnvConfig

    with pytest.raises(ValueError, match=message):
        AlohaStateEnvConfig(**kwargs)


# ----------------------------------------------------------------------------- the env


@pytest.fixture
def count_renders(monkeypatch):
    """Counts every MuJoCo render of the envs built after it is requested."""
    from dm_control.mujoco import engine

    calls = []
    render = engine.Physics.render

    def counting(self, *args, **kwargs):
        calls.append(kwargs.get("camera_id"))
        return render(self, *args, **kwargs)

    monkeypatch.setattr(engine.Physics, "render", counting)
    return calls


@pytest.mark.parametrize(
    "task, objects",
    [
        ("AlohaTransferCube-v0", ("red_box_joint",)),
        ("AlohaInsertion-v0", ("red_peg_joint", "blue_socket_joint")),
    ],
)
def test_observations_are_the_simulators_joints_and_object_poses_and_nothing_is_rendered(
    task, objects, count_renders
):
    import gymnasium as gym
    from gym_aloha.tasks.sim import BimanualViperXTask
    from gym_aloha.utils import sample_box_pose, sample_insertion_pose
    from lerobot_env_aloha_state import AlohaStateEnvConfig

    config = AlohaStateEnvConfig(task=task)
    env = gym.make(
        config.gym_id, disable_env_checker=True, **config.gym_kwargs
    )  # as LeRobot's create_envs does
    observation, info = env.reset(seed=7)
    assert set(observation) == {"agent_pos", "environment_state"} and info["is_success"] is False
    assert observation["agent_pos"].dtype == np.float64 and observation["agent_pos"].shape == (14,)
    assert observation["environment_state"].dtype == np.float64
    assert observation["environment_state"].shape == config.features["environment_state"].shape
    assert env.observation_space.contains(observation)
    physics = env.unwrapped.physics
    np.testing.assert_array_equal(observation["agent_pos"], BimanualViperXTask.get_qpos(physics))
    np.testing.assert_array_equal(
        observation["environment_state"], np.concatenate([physics.named.data.qpos[name] for name in objects])
    )
    sampled = sample_box_pose(7) if len(objects) == 1 else np.concatenate(sample_insertion_pose(7))
    np.testing.assert_allclose(
        observation["environment_state"], sampled, atol=1e-9
    )  # the seed's object poses
    np.testing.assert_allclose(observation["agent_pos"][:6], START_POSE, atol=1e-9)
    for _ in range(3):
        observation, reward, terminated, truncated, info = env.step(hold_command(env))
        assert (
            env.observation_space.contains(observation) and reward == 0 and not terminated and not truncated
        )
    assert not np.allclose(observation["agent_pos"][:6], START_POSE, atol=1e-3)  # the arms moved
    assert count_renders == []  # neither reset nor step rendered a camera
    assert env.unwrapped.task_description and env.unwrapped.metadata["render_fps"] == 50
    env.close()


@needs_rendering
def test_render_draws_the_top_camera_on_demand(count_renders):
    env = AlohaStateEnv(
        "transfer_cube", action_repeat=REPEAT, visualization_width=320, visualization_height=240
    )
    env.reset(seed=0)
    env.step(hold_command(env))
    assert count_renders == []
    frame = env.render()
    assert count_renders == ["top"] and frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.std() > 0 and frame.flags["C_CONTIGUOUS"]
    env.close()
    plain = AlohaStateEnv(
        "transfer_cube",
        action_repeat=REPEAT,
        visualization_width=320,
        visualization_height=240,
        render_shadows=False,
    )
    plain.reset(seed=0)
    plain.step(hold_command(plain))
    unshadowed = plain.render().astype(int)
    assert (
        unshadowed.shape == frame.shape and unshadowed.mean() > frame.mean()
    )  # the shadows are gone, nothing else
    assert np.median(np.abs(unshadowed - frame).sum(-1)) < 10
    plain.close()


@pytest.mark.parametrize("interpolation", ["hold", "linear"])
def test_action_repeat_spans_k_physics_steps(interpolation):
    every_step = AlohaStateEnv("transfer_cube", action_repeat=1)
    held = AlohaStateEnv("transfer_cube", action_repeat=REPEAT, action_interpolation=interpolation)
    start, _ = every_step.reset(seed=3)
    held.reset(seed=3)
    first, second = hold_command(held), hold_command(held) * np.float32(0.9)
    previous = start["agent_pos"].astype(np.float64)  # at reset the actuators hold the start pose
    for action in (first, second):
        for i in range(1, REPEAT + 1):  # the k physics-step commands, one env step each at k = 1
            fraction = 1.0 if interpolation == "hold" else i / REPEAT
            expected, *_ = every_step.step((previous + fraction * (action - previous)).astype(np.float32))
        observation, *_ = held.step(action)
        np.testing.assert_array_equal(observation["agent_pos"], expected["agent_pos"])
        np.testing.assert_array_equal(observation["environment_state"], expected["environment_state"])
        previous = action.astype(np.float64)
    assert held.metadata["render_fps"] == 10 and every_step.metadata["render_fps"] == 50
    assert type(held).metadata["render_fps"] == 50  # the class's metadata is left alone
    with pytest.raises(ValueError, match="must divide"):
        AlohaStateEnv("transfer_cube", action_repeat=4)
    with pytest.raises(ValueError, match="action_interpolation must be one of"):
        AlohaStateEnv("transfer_cube", action_interpolation="cubic")
    with pytest.raises(ValueError, match="14 joint targets"):
        held.step(first[:7])


def test_the_two_interpolations_differ_and_k1_makes_them_equal():
    from lerobot_pam.aloha.state_env import held_commands

    previous, action = np.zeros(14, np.float32), np.full(14, 1.0, np.float32)
    np.testing.assert_allclose(
        held_commands(previous, action, 5, "linear")[:, 0], [0.2, 0.4, 0.6, 0.8, 1.0], rtol=1e-6
    )
    np.testing.assert_array_equal(held_commands(previous, action, 5, "hold"), np.ones((5, 14), np.float32))
    np.testing.assert_array_equal(
        held_commands(previous, action, 1, "linear"), held_commands(previous, action, 1, "hold")
    )


@pytest.mark.parametrize(
    "rewards, reward, success",
    [
        ([1, 4, 3, 2, 0], 4.0, True),  # success at the 2nd held step counts, though the cube later drops
        ([0, 1, 2, 1, 0], 2.0, False),  # the furthest stage reached over the held steps
    ],
)
def test_held_steps_report_the_highest_reward_and_any_success(monkeypatch, rewards, reward, success):
    env = AlohaStateEnv("transfer_cube", action_repeat=REPEAT)
    env.reset(seed=0)
    inner_step, scripted = env._aloha.step, iter(rewards)
    calls = []

    def step(action):
        observation, *_ = inner_step(action)
        calls.append(action)
        stage = next(scripted)
        return observation, stage, stage == 4, False, {"is_success": stage == 4}

    monkeypatch.setattr(env._aloha, "step", step)
    _, got_reward, terminated, truncated, info = env.step(hold_command(env))
    assert len(calls) == REPEAT  # every held step runs, also after a success
    assert got_reward == reward and info["is_success"] is success and terminated is success and not truncated


def test_diverged_simulation_ends_the_episode_as_a_failure():
    env = AlohaStateEnv("transfer_cube", action_repeat=2)
    env.reset(seed=0)
    observation, reward, terminated, truncated, info = env.step(np.full(14, np.nan, dtype=np.float32))
    assert terminated and not truncated and reward == 0.0
    assert info == {"is_success": False, "physics_error": True} and set(observation) == {
        "agent_pos",
        "environment_state",
    }
    observation, _ = env.reset(seed=0)  # the next episode starts clean
    np.testing.assert_allclose(observation["agent_pos"][:6], START_POSE, atol=1e-6)


# ----------------------------------------------------------------------------- the recorder


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_expert_succeeds_at_10_hz_with_linear_interpolation(task):
    from lerobot_pam.aloha.record import run_state_episode

    _, info = run_state_episode(AlohaStateEnv(task, action_repeat=REPEAT), task, 4)
    assert info["success"] and info["max_reward"] == 4, info


def test_state_recording_at_k_sends_the_plans_interval_ends_and_k1_is_the_image_recorders_rollout():
    from lerobot_pam.aloha.env import make_env
    from lerobot_pam.aloha.record import run_episode, run_state_episode

    held, info = run_state_episode(AlohaStateEnv("transfer_cube", action_repeat=REPEAT), "transfer_cube", 4)
    steps = info["env_steps"] // REPEAT
    assert (
        len(held["action"])
        == len(held["observation.state"])
        == len(held["observation.environment_state"])
        == steps
    )
    assert held["observation.environment_state"].shape == (steps, 7) and held["action"].dtype == np.float32
    every_step, _ = run_state_episode(AlohaStateEnv("transfer_cube", action_repeat=1), "transfer_cube", 4)
    env = make_env("transfer_cube", cameras=())
    image_mode, image_info = run_episode(env, "transfer_cube", 4, subsample=1, cameras=())
    env.close()
    assert len(every_step["action"]) == image_info["env_steps"]
    np.testing.assert_array_equal(every_step["observation.state"], image_mode["observation.state"])
    np.testing.assert_array_equal(every_step["action"], image_mode["action"])
    # the held commands are the 50 Hz plan's interval ends: over the first phase (60 steps, aimed at the
    # objects' reset poses) that plan is the smooth run's; later phases aim at where the objects really are
    ends = np.arange(REPEAT - 1, 60, REPEAT)
    np.testing.assert_array_equal(held["action"][: len(ends)], image_mode["action"][ends])
    assert not np.array_equal(
        held["observation.state"][1], image_mode["observation.state"][REPEAT]
    )  # held, not smooth


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("aloha_state") / "transfer_cube"
    printed = record_aloha(root, "local/aloha_state_test", "state", 2, REPEAT)
    assert (
        "--env.type=aloha_state --env.task=AlohaTransferCube-v0 --env.action_repeat=5 "
        "--env.action_interpolation=linear"
    ) in printed
    return root


def test_state_dataset_schema_episodes_and_sketch_dims(recorded):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_pam.aloha.record import run_state_episode
    from lerobot_pam.joint_paths import ConfigurationTable

    info = json.loads((recorded / "meta" / "info.json").read_text())
    assert info["fps"] == 50 // REPEAT and info["robot_type"] == "aloha"
    features = info["features"]
    assert not [key for key in features if "image" in key] and not (recorded / "videos").exists()
    assert features["observation.state"]["names"] == STATE_NAMES == features["action"]["names"]
    assert features["observation.state"]["shape"] == [14] == features["action"]["shape"]
    env_state = features["observation.environment_state"]
    assert (
        env_state["names"]
        == ENV_STATE_NAMES["transfer_cube"]
        == ["cube_x", "cube_y", "cube_z", "cube_qw", "cube_qx", "cube_qy", "cube_qz"]
    )
    assert env_state["shape"] == [7] and env_state["dtype"] == "float32"
    summary = json.loads((recorded / "pam_recording.json").read_text())
    assert summary["seeds"] == [0, 1] and summary["obs_type"] == "state" and summary["subsample"] == REPEAT
    assert summary["action_interpolation"] == "linear"

    dataset = LeRobotDataset("local/aloha_state_test", root=recorded)
    starts, ends = (
        list(dataset.meta.episodes["dataset_from_index"]),
        list(dataset.meta.episodes["dataset_to_index"]),
    )
    env = AlohaStateEnv("transfer_cube", action_repeat=REPEAT)
    for episode, seed in enumerate(summary["seeds"]):  # each episode is exactly that seed's held rollout
        expected, _ = run_state_episode(env, "transfer_cube", seed)
        assert ends[episode] - starts[episode] == len(expected["action"])
        for offset in (0, len(expected["action"]) - 1):
            frame = dataset[starts[episode] + offset]
            for key in ("observation.state", "observation.environment_state", "action"):
                np.testing.assert_allclose(frame[key].numpy(), expected[key][offset], atol=1e-6)
    table = ConfigurationTable.from_dataset(recorded)  # the sketch: 12 arm joints, both grippers excluded
    assert table.sketch_dims == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]


def test_state_recorder_refuses_camera_options(tmp_path, capsys):
    from lerobot_pam.aloha.record import main

    for option in ("--cameras=top", "--image-size=96x128"):
        with pytest.raises(SystemExit) as exit_info:
            main(["--obs-type=state", option, f"--root={tmp_path / 'x'}", "--num-episodes=1"])
        assert exit_info.value.code == 2
        assert "a state recording renders nothing" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["--action-interpolation=hold", f"--root={tmp_path / 'x'}", "--num-episodes=1"])
    assert exit_info.value.code == 2 and "applies to --obs-type state" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_visualizer_routes_a_state_checkpoint_to_aloha_state(tmp_path):
    from lerobot_pam.viz import _control_of, _env_type_of, _task_of

    for env_dim, task in [(7, "transfer_cube"), (14, "insertion")]:
        features = {
            "observation.state": {"shape": [14]},
            "observation.environment_state": {"shape": [env_dim]},
        }
        (tmp_path / "config.json").write_text(json.dumps({"input_features": features}))
        assert _env_type_of(tmp_path) == "aloha_state" and _task_of(tmp_path, "aloha_state") == task
    features["observation.environment_state"]["shape"] = [9]
    (tmp_path / "config.json").write_text(json.dumps({"input_features": features}))
    with pytest.raises(ValueError, match=r"shape \[9\].*pass --env.task"):
        _task_of(tmp_path, "aloha_state")
    data = tmp_path / "data"
    (data / "meta").mkdir(parents=True)
    (data / "meta" / "info.json").write_text(json.dumps({"fps": 10}))
    assert _control_of(tmp_path) == (1, "linear")  # no train_config.json: unknown
    (tmp_path / "train_config.json").write_text(json.dumps({"dataset": {"root": str(data)}}))
    assert _control_of(tmp_path) == (5, "linear")
    (data / "pam_recording.json").write_text(json.dumps({"action_interpolation": "hold"}))
    assert _control_of(tmp_path) == (5, "hold")


# ----------------------------------------------------------------------------- LeRobot's CLIs


@needs_rendering
@pytest.mark.slow
def test_train_then_eval_and_visualize_in_the_state_env(recorded, tmp_path):
    train_dir = tmp_path / "train"
    run(
        train_command(
            "local/aloha_state_test", recorded, train_dir, 2, "--policy.num_control_points=6", batch_size=2
        )
    )
    checkpoint = pretrained(train_dir, 2)
    from lerobot_pam.configuration_pam import PamConfig

    config = PamConfig.from_pretrained(checkpoint)
    assert config.sketch_dims == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]  # grippers left to the action stream
    assert config.input_features["observation.environment_state"].shape == (7,)
    assert not config.image_features and config.output_features["action"].shape == (14,)

    run(aloha_eval_command(checkpoint, tmp_path / "eval", REPEAT, "--env.episode_length=4"))
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and 0.0 <= info["overall"]["avg_max_reward"] <= 4.0
    assert len(info["per_task"][0]["metrics"]["successes"]) == 2
    assert sorted(
        p.name for p in (tmp_path / "eval" / "videos").rglob("*.mp4")
    )  # render() on demand, for the videos

    video = tmp_path / "viz.mp4"
    result = run(
        [
            str(BIN / "lerobot-pam-visualize"),
            f"--policy.path={checkpoint}",
            "--env.type=aloha_state",
            "--env.task=AlohaTransferCube-v0",
            "--max-steps=3",
            f"--output={video}",
        ]
    )
    # 3 steps, or fewer when the episode ends first (an untrained policy's wild joint targets can fling the
    # cube into the left gripper: gym_aloha then reports success, and the visualizer stops there)
    wrote = re.search(r"(\d+) steps, 1 replans, max reward [\d.]+, success (True|False)", result.stdout)
    assert wrote, result.stdout
    steps, success = int(wrote[1]), wrote[2] == "True"
    assert steps == 3 or (1 <= steps < 3 and success), result.stdout
    import cv2

    capture = cv2.VideoCapture(str(video))
    frames = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    fps = capture.get(cv2.CAP_PROP_FPS)
    capture.release()
    assert (
        frames == steps + 1 and round(fps) == 50 // REPEAT
    )  # action repeat read from the training data's fps
