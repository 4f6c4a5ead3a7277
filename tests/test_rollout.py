"""Deployment rehearsal: the simulated robots, lerobot-rollout (sync, RTC, recording), RTC guidance
and the sketch videos (Push-T in pixel space, ALOHA through forward kinematics)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from clis import BIN, run
from test_e2e import train
from test_policy import fake_batch, inference_obs, tiny_config

from lerobot_pam.datasets import PIXELS
from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.rtc import push_new_observation

ROLLOUT_FLAGS = [
    "--policy.device=cpu",
    "--robot.type=pusht_sim",
    "--fps=10",
    "--play_sounds=false",
    '--rename_map={"observation.images.top": "observation.image"}',
    "--return_to_initial_position=false",
]


@pytest.fixture(scope="module")
def pixel_checkpoint(tmp_path_factory) -> Path:
    """A tiny PAM (diffusion, DDIM) trained 2 steps on the embedded Push-T images."""
    return train(PIXELS, tmp_path_factory.mktemp("rollout") / "train", steps=2)


def pusht_robot(tmp_path: Path, **overrides):
    from lerobot_robot_pam_sim import PushTSim, PushTSimConfig

    return PushTSim(PushTSimConfig(calibration_dir=tmp_path / "calibration", **overrides))


# ---------------------------------------------------------------------------------- robots


def test_sim_robots_are_discovered_as_a_lerobot_plugin(tmp_path):
    code = (
        "from pathlib import Path\n"
        "from lerobot.robots.config import RobotConfig\n"
        "from lerobot.robots import make_robot_from_config\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "choices = RobotConfig.get_known_choices()\n"
        "assert 'pusht_sim' in choices and 'aloha_sim' in choices, sorted(choices)\n"
        f"config = RobotConfig.get_choice_class('pusht_sim')(calibration_dir=Path({str(tmp_path)!r}))\n"
        "print(type(make_robot_from_config(config)).__name__)\n"
    )
    assert run([sys.executable, "-c", code]).stdout.strip().endswith("PushTSim")


def test_pusht_sim_follows_the_robot_contract(tmp_path):
    from lerobot.utils.errors import DeviceNotConnectedError
    from lerobot.utils.feature_utils import hw_to_dataset_features

    robot = pusht_robot(tmp_path, episode_length=3, summary_path=str(tmp_path / "summary.json"))
    assert robot.observation_features == {"x.pos": float, "y.pos": float, "top": (96, 96, 3)}
    assert robot.action_features == {"x.pos": float, "y.pos": float}
    # what lerobot-rollout builds from them: observation.state from the .pos scalars, the camera image
    features = hw_to_dataset_features(robot.observation_features, "observation")
    assert features["observation.state"]["names"] == ["x.pos", "y.pos"]
    assert features["observation.images.top"]["shape"] == (96, 96, 3)
    with pytest.raises(DeviceNotConnectedError):
        robot.get_observation()
    robot.connect()
    observation = robot.get_observation()
    image = observation["top"]
    assert (
        image.dtype == np.uint8
        and image.shape == (96, 96, 3)
        and image.flags.c_contiguous
        and image.flags.owndata
    )
    torch.from_numpy(image)  # would fail on a negative-stride view
    assert 0 <= observation["x.pos"] <= 512 and robot.block_keypoints().shape == (16,)
    sent = robot.send_action({"x.pos": 1000.0, "y.pos": -5.0})
    assert sent == {"x.pos": 512.0, "y.pos": 0.0}  # clipped to the workspace
    robot.send_action(sent)
    assert not (tmp_path / "summary.json").exists()
    robot.send_action(sent)  # 3 steps = episode_length: the episode is done, its summary written
    written = json.loads((tmp_path / "summary.json").read_text())
    assert [(e["seed"], e["steps"], e["done"]) for e in written["episodes"]] == [(100000, 3, True)]
    robot.get_observation()  # the simulator resets with the next seed
    assert [(e.seed, e.steps) for e in robot.episodes] == [(100000, 3), (100001, 0)]
    robot.disconnect()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["actions"] == 3 and len(summary["episodes"]) == 2 and summary["achieved_hz"] > 0
    assert [e["done"] for e in summary["episodes"]] == [True, False]


def test_a_ctrl_c_inside_the_simulator_is_raised_when_its_step_returns(tmp_path):
    """cffi prints and drops an exception raised in a callback (pymunk draws Push-T through them): a
    Ctrl-C landing there must still stop the robot, raised once the step returns, and the robot's
    state is the step's (nothing half-done)."""
    import contextlib
    import signal

    robot = pusht_robot(tmp_path)
    robot.connect()
    step = robot.env.step

    def step_with_ctrl_c_in_a_callback(action):
        with contextlib.suppress(BaseException):  # what cffi does with an exception in a callback
            signal.raise_signal(signal.SIGINT)  # the handler runs here, as inside pymunk's callback
        return step(action)

    robot.env.step = step_with_ctrl_c_in_a_callback
    # Python's Ctrl-C handler, as in a terminal (a worker started by `cmd &` inherits SIGINT ignored)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            robot.send_action({"x.pos": 100.0, "y.pos": 100.0})
        assert robot.episodes[-1].steps == 1 and len(robot.action_times) == 1
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # Python's own, back in place
        robot.env.step = step
        robot.send_action({"x.pos": 100.0, "y.pos": 100.0})  # no interrupt left pending
    finally:
        signal.signal(signal.SIGINT, inherited)
    robot.disconnect()


@pytest.mark.slow
def test_aloha_sim_robot(tmp_path):
    from lerobot_robot_pam_sim import AlohaSim, AlohaSimConfig

    robot = AlohaSim(AlohaSimConfig(calibration_dir=tmp_path / "calibration"))
    try:
        robot.connect()
    except (ImportError, RuntimeError) as error:
        pytest.skip(f"gym_aloha cannot run here: {error}")
    try:
        assert len(robot.action_features) == 14 and all(k.endswith(".pos") for k in robot.action_features)
        observation = robot.get_observation()
        image = observation["top"]
        assert image.shape == (480, 640, 3) and image.flags.c_contiguous and image.flags.owndata
        target = {k: observation[k] for k in robot.action_features}
        assert robot.send_action(target).keys() == target.keys()
    finally:
        robot.disconnect()


# ---------------------------------------------------------------------------------- RTC


def tiny_policy(objective: str) -> PamPolicy:
    torch.manual_seed(0)
    return PamPolicy(tiny_config(objective=objective)).eval()


def test_pam_passes_lerobots_rtc_check():
    from lerobot.rollout.inference.rtc import supports_rtc_inference

    assert supports_rtc_inference(tiny_policy("diffusion")) and supports_rtc_inference(tiny_policy("flow"))


@pytest.mark.parametrize("objective", ["diffusion", "flow"])
def test_rtc_steers_the_chunk_onto_the_leftover_and_leaves_the_sketch_alone(objective):
    policy = tiny_policy(objective)
    config = policy.config
    obs = inference_obs(config, fake_batch(config, num=1))
    noise = torch.randn(1, config.horizon, 2, generator=torch.Generator().manual_seed(1))
    sketch_noise = torch.randn(
        1, config.num_control_points - 1, 2, generator=torch.Generator().manual_seed(2)
    )
    leftover = torch.full((5, 2), 0.5)  # the previous chunk's unexecuted actions (normalized)

    def chunk(prev):
        policy.reset()
        return policy.predict_action_chunk(
            obs,
            noise=noise.clone(),
            sketch_noise=sketch_noise.clone(),
            return_sketch=True,
            inference_delay=2,
            prev_chunk_left_over=prev,
        )

    free, free_sketch = chunk(None)
    guided, guided_sketch = chunk(leftover)
    assert (
        free.shape == guided.shape == (1, config.horizon - config.n_obs_steps + 1, 2)
    )  # to the horizon's end
    error = lambda actions: (actions[0, :2] - 0.5).abs().mean()  # noqa: E731  (the delayed steps, weight 1)
    assert error(guided) < 0.5 * error(free)
    torch.testing.assert_close(guided_sketch, free_sketch)  # the sketch does not read the actions
    # without a leftover an RTC call samples exactly what select_action's path samples (same history)
    policy.reset()
    policy._queues = push_new_observation(policy._queues, policy._with_stacked_images(obs))
    plain = policy.predict_action_chunk(obs, noise=noise.clone(), sketch_noise=sketch_noise.clone())
    torch.testing.assert_close(free[:, : config.n_action_steps], plain)


def test_epsilon_guidance_is_flow_guidance_in_flow_coordinates():
    """Diffusion: a leftover equal to the current clean estimate changes nothing; any other pulls x0 toward it."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot.policies.rtc.modeling_rtc import RTCProcessor

    from lerobot_pam.rtc import ActionPrefixGuide

    policy = tiny_policy("diffusion")
    objective = policy.objective
    timestep = objective.inference_levels(4)[1]
    abar = objective.sample_scheduler.alphas_cumprod[timestep]
    gen = torch.Generator().manual_seed(0)
    clean, eps = 0.8 * torch.rand(1, 8, 2, generator=gen) - 0.4, torch.randn(1, 8, 2, generator=gen)
    x = abar.sqrt() * clean + (1 - abar).sqrt() * eps  # a clean estimate inside the clip range
    guide = lambda prefix: ActionPrefixGuide(  # noqa: E731
        objective, RTCProcessor(RTCConfig(execution_horizon=4)), prefix, 2, None, 1
    )
    torch.testing.assert_close(guide(clean[0, 1:5])(x, eps, timestep), eps, atol=1e-5, rtol=1e-5)
    target = torch.zeros(4, 2)
    guided_eps = guide(target)(x, eps, timestep)
    guided_clean = (x - (1 - abar).sqrt() * guided_eps) / abar.sqrt()
    assert (guided_clean[0, 1:3] - target[:2]).abs().mean() < (clean[0, 1:3] - target[:2]).abs().mean()
    assert torch.equal(guided_eps[:, :1], eps[:, :1]) and torch.equal(
        guided_eps[:, 5:], eps[:, 5:]
    )  # unweighted: as is


def test_rtc_observation_history_skips_a_repeated_observation():
    from collections import deque

    queues = {"observation.state": deque(maxlen=2), "action": deque(maxlen=4)}
    first, second = {"observation.state": torch.zeros(1, 2)}, {"observation.state": torch.ones(1, 2)}
    for batch in (first, first, second, second):
        queues = push_new_observation(queues, batch)
    assert [q.sum().item() for q in queues["observation.state"]] == [0.0, 2.0]


# ---------------------------------------------------------------------------------- lerobot-rollout


@pytest.mark.slow
def test_lerobot_rollout_episodic_records_a_dataset_that_loads(pixel_checkpoint, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "rollout_dataset"
    run(
        [
            str(BIN / "lerobot-rollout"),
            "--strategy.type=episodic",
            "--inference.type=sync",
            f"--policy.path={pixel_checkpoint}",
            *ROLLOUT_FLAGS,
            "--robot.episode_length=20",
            f"--robot.summary_path={tmp_path / 'summary.json'}",
            "--strategy.reset_to_initial_position=false",
            "--dataset.repo_id=local/rollout_pam_pusht",
            f"--dataset.root={root}",
            "--dataset.no_stamp=true",
            "--dataset.push_to_hub=false",
            "--dataset.fps=10",
            "--dataset.num_episodes=2",
            "--dataset.episode_time_s=2",
            "--dataset.reset_time_s=0",
            "--dataset.single_task=Push the T onto the target",
        ]
    )
    dataset = LeRobotDataset("local/rollout_pam_pusht", root=root)
    assert dataset.num_episodes == 2 and dataset.num_frames > 0
    assert dataset.features["observation.state"]["names"] == ["x.pos", "y.pos"]
    assert dataset.features["action"]["names"] == ["x.pos", "y.pos"]
    frame = dataset[dataset.num_frames - 1]
    assert frame["observation.images.top"].shape == (3, 96, 96) and frame["action"].shape == (2,)
    assert frame["task"] == "Push the T onto the target"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["actions"] >= dataset.num_frames  # every recorded frame was sent to the robot


@pytest.mark.slow
def test_lerobot_rollout_with_real_time_chunking(pixel_checkpoint, tmp_path):
    result = run(
        [
            str(BIN / "lerobot-rollout"),
            "--strategy.type=base",
            "--inference.type=rtc",
            "--inference.rtc.execution_horizon=8",
            "--inference.queue_threshold=12",
            f"--policy.path={pixel_checkpoint}",
            *ROLLOUT_FLAGS,
            "--duration=4",
            f"--robot.summary_path={tmp_path / 'summary.json'}",
        ]
    )
    assert "RTC inference error" not in result.stdout + result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["actions"] >= 5  # the background thread kept the queue fed


def sync_rollout(checkpoint: Path, *flags: str, instead_of: str) -> list[str]:
    """lerobot-rollout (base strategy, sync) of `checkpoint` on ROLLOUT_FLAGS, those starting with
    `instead_of` replaced by `flags`."""
    kept = [flag for flag in ROLLOUT_FLAGS if not flag.startswith(instead_of)]
    return [
        str(BIN / "lerobot-rollout"),
        "--strategy.type=base",
        "--inference.type=sync",
        f"--policy.path={checkpoint}",
        *kept,
        *flags,
    ]


@pytest.mark.slow
def test_lerobot_rollout_at_another_rate_than_the_training_data_is_refused(pixel_checkpoint, tmp_path):
    """The checkpoint was trained on 10 fps data: --fps=30 is an error naming both rates and the flag,
    raised while the policy loads, before the robot connects."""
    result = run(sync_rollout(pixel_checkpoint, "--fps=30", "--duration=2", instead_of="--fps"), check=False)
    assert result.returncode != 0
    assert "trained on data recorded at 10 fps, and lerobot-rollout runs it at 30 fps" in result.stderr
    assert "(--fps=10)" in result.stderr and "Connecting robot" not in result.stderr


@pytest.mark.slow
def test_lerobot_rollout_on_a_robot_with_another_state_is_refused_naming_the_feature(
    pixel_checkpoint, tmp_path
):
    """A Push-T checkpoint (state: x, y) on the simulated ALOHA (14 joints): the first observation raises,
    naming observation.state, its trained shape and names and the robot's, not a normalizer's broadcast."""
    pytest.importorskip("gym_aloha", reason="gym_aloha is not installed (pip install 'lerobot[aloha]')")
    from lerobot_pam.aloha import rendering

    problem = rendering.rendering_problem()
    if problem is not None:
        pytest.skip(f"no headless MuJoCo rendering: {problem}")
    command = sync_rollout(
        pixel_checkpoint,
        "--robot.type=aloha_sim",
        "--robot.image_height=96",
        "--robot.image_width=96",
        "--duration=2",
        instead_of="--robot.type",
    )
    result = run(command, check=False)
    assert result.returncode != 0
    assert "observation.state: trained on (2,)" in result.stderr and "observed (14,)" in result.stderr, (
        result.stderr[-3000:]
    )


# ---------------------------------------------------------------------------------- sketch videos


def decode_video(path: Path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]


@pytest.mark.slow
def test_visualize_writes_a_playable_video_with_the_sketch_drawn(pixel_checkpoint, tmp_path):
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    from lerobot_pam.viz import draw_prediction

    video, stills = tmp_path / "rollout.mp4", tmp_path / "stills.png"
    result = run(
        [
            str(BIN / "lerobot-pam-visualize"),
            f"--policy.path={pixel_checkpoint}",
            f"--output={video}",
            "--max-steps=6",
            "--size=192",
            f"--stills={stills}",
        ]
    )
    assert "6 steps" in result.stdout
    frames = decode_video(video)
    assert len(frames) == 7 and frames[0].shape == (192, 192, 3)
    sheet = cv2.cvtColor(cv2.imread(str(stills)), cv2.COLOR_BGR2RGB)  # frames 0, 2, 4, 6 side by side
    assert sheet.shape == (192, 4 * 192, 3)
    assert np.abs(sheet[40:, 192:384].astype(int) - frames[2][40:].astype(int)).mean() < 3  # below the label
    # frame 0 is the reset scene (deterministic for the seed) with the first replan drawn on
    env = gym.make(
        "gym_pusht/PushT-v0",
        obs_type="pixels_agent_pos",
        render_mode="rgb_array",
        visualization_width=192,
        visualization_height=192,
    )
    env.reset(seed=100000)
    plain = draw_prediction(env.render(), None, None)
    env.close()
    difference = np.abs(frames[0].astype(int) - plain.astype(int)).sum(axis=-1)
    drawn = difference > 90
    assert drawn.sum() > 20, "no overlay found"
    assert drawn.mean() < 0.25 and np.median(difference) < 15  # elsewhere the frame is the plain scene
    colors = frames[0][drawn].astype(int)
    assert (colors.max(axis=1) - colors.min(axis=1)).mean() > 80  # saturated orange / blue strokes


@pytest.mark.slow
def test_aloha_sketch_is_projected_through_forward_kinematics(tmp_path):
    from lerobot_pam.viz_aloha import (
        GripperProjector,
        draw_aloha_prediction,
        make_aloha_env,
        record_aloha_rollout,
    )

    try:
        env = make_aloha_env("insertion")
        observation, _ = env.reset(seed=0)
    except Exception as error:  # no gym_aloha or no OpenGL backend
        pytest.skip(f"gym_aloha cannot render here: {error}")
    from dm_control.mujoco.engine import Camera

    physics = env.unwrapped._env.physics
    projector = GripperProjector(physics, "top")
    joints = projector.arm_joints(observation["agent_pos"])
    moved = joints + np.r_[0.4, 0.3, 0, 0, 0, 0, -0.4, 0.3, 0, 0, 0, 0]
    tools = projector.tool_positions(np.stack([joints, moved]))  # (2, 2, 3)
    live = np.stack([physics.named.data.site_xpos[name] for name in ("left_cam_focus", "right_cam_focus")])
    np.testing.assert_allclose(tools[0], live, atol=1e-9)  # FK of the current configuration = the simulator
    assert np.linalg.norm(tools[1] - tools[0], axis=-1).min() > 0.05
    camera = np.c_[tools.reshape(-1, 3), np.ones(4)] @ Camera(physics, 480, 640, camera_id="top").matrix.T
    np.testing.assert_allclose(
        projector.project(tools.reshape(-1, 3), 480, 640), camera[:, :2] / camera[:, 2:], atol=1e-6
    )
    frame = observation["pixels"]["top"]
    drawn = (
        np.abs(
            draw_aloha_prediction(frame, projector, np.linspace(joints, moved, 16), moved[None]).astype(int)
            - frame
        ).sum(-1)
        > 0
    )
    end = np.round(projector.pixels(moved[None], 480, 640)[0]).astype(int)  # (2 sides, xy)
    assert all(drawn[y - 2 : y + 3, x - 2 : x + 3].any() for x, y in end) and drawn.mean() < 0.05
    env.close()
    # the whole video path with a tiny untrained ALOHA-shaped PAM (14-d state, one camera)
    policy, pre, post = tiny_aloha_policy()
    result = record_aloha_rollout(
        None, tmp_path / "aloha.mp4", max_steps=3, policy_and_processors=(policy, pre, post)
    )
    frames = decode_video(result.video_path)
    assert result.replans == 1 and len(frames) == 4 and frames[0].shape == (480, 640, 3)


def tiny_aloha_policy():
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_pam.configuration_pam import PamConfig
    from lerobot_pam.processor_pam import PamSketchTargetStep, make_pam_pre_post_processors

    names = [
        f"{side}_arm_{joint}"
        for side in ("left", "right")
        for joint in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
    ]
    config = PamConfig(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (14,)),
            "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 480, 640)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (14,))},
        device="cpu",
        n_layers=1,
        dim_model=32,
        n_heads=2,
        num_inference_steps=2,
        sketch_state_names=names,
    )
    assert config.sketch_dim == 12  # grippers are not in the sketch
    bounds = {"min": -torch.full((14,), 3.2), "max": torch.full((14,), 3.2)}
    stats = {
        "observation.state": bounds,
        "action": bounds,
        "observation.images.top": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
    }
    pre, post = make_pam_pre_post_processors(config, dataset_stats=stats)
    sketch_step = next(step for step in pre.steps if isinstance(step, PamSketchTargetStep))
    sketch_step.load_state_dict({"sketch_min": -torch.ones(11, 12), "sketch_max": torch.ones(11, 12)})
    return PamPolicy(config).eval(), pre, post


def test_visualize_cli_routes_a_14_dof_checkpoint_to_aloha(tmp_path, capsys):
    from lerobot_pam.viz import _env_type_of, main

    (tmp_path / "config.json").write_text(
        json.dumps({"input_features": {"observation.state": {"shape": [14]}}})
    )
    assert _env_type_of(tmp_path) == "aloha"
    (tmp_path / "config.json").write_text(
        json.dumps({"input_features": {"observation.state": {"shape": [2]}}})
    )
    assert _env_type_of(tmp_path) == "pusht"
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "--env.type {pusht,aloha,aloha_state}" in capsys.readouterr().out


def test_contact_sheet_picks_evenly_spaced_frames_and_shrinks_tall_ones(tmp_path):
    from lerobot.utils.io_utils import write_video

    from lerobot_pam.viz import write_contact_sheet

    # 7 flat 480x640 frames, frame i filled with gray level 30 * i: the sheet must hold 0, 2, 4, 6
    frames = [np.full((480, 640, 3), 30 * i, dtype=np.uint8) for i in range(7)]
    write_video(str(tmp_path / "clip.mp4"), frames, fps=10)
    sheet_path = write_contact_sheet(tmp_path / "clip.mp4", tmp_path / "sheet.png", count=4, max_height=240)
    sheet = cv2.imread(str(sheet_path))
    assert sheet.shape == (240, 4 * 320, 3)
    levels = [int(np.median(sheet[60:, k * 320 : (k + 1) * 320])) for k in range(4)]
    assert all(abs(level - 30 * index) <= 4 for level, index in zip(levels, (0, 2, 4, 6))), levels
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(ValueError, match="not a readable video"):
        write_contact_sheet(tmp_path / "empty.mp4", tmp_path / "x.png")
