"""gym_aloha: scripted experts, the recorder, and PAM end to end through LeRobot's CLIs.

Skips with a reason when gym_aloha is missing (the expert tests) or MuJoCo cannot render
headless here (the recording and end-to-end tests).
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest
from clis import BIN, pretrained, run, train_command

pytest.importorskip("gym_aloha", reason="gym_aloha is not installed (pip install 'lerobot[aloha]')")

from lerobot_pam.aloha import rendering  # noqa: E402  (sets MUJOCO_GL before mujoco loads)
from lerobot_pam.aloha.expert import STATE_NAMES, make_expert  # noqa: E402

SUBSAMPLE, IMAGE_SIZE = 5, (96, 128)  # the test recording: 10 fps, small frames (keeps rendering short)
RENDER_PROBLEM = rendering.rendering_problem()
needs_rendering = pytest.mark.skipif(
    RENDER_PROBLEM is not None, reason=f"no headless MuJoCo rendering: {RENDER_PROBLEM}"
)


@pytest.fixture(scope="module")
def state_env():
    from lerobot_pam.aloha.env import make_env

    envs = {}

    def get(task):
        if task not in envs:
            envs[task] = make_env(task, cameras=())
        return envs[task]

    yield get
    for env in envs.values():
        env.close()


def rollout(env, task: str, seed: int) -> tuple[list[float], np.ndarray]:
    env.reset(seed=seed)
    expert = make_expert(task)
    expert.reset(env)
    rewards, commands = [], []
    while not expert.done:
        action = expert.act()
        commands.append(action)
        _, reward, _, _, _ = env.step(action)
        rewards.append(float(reward))
    return rewards, np.stack(commands)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_transfer_cube_expert_succeeds(state_env, seed):
    rewards, commands = rollout(state_env("transfer_cube"), "transfer_cube", seed)
    assert max(rewards) == 4 and rewards[-1] == 4, (
        f"seed {seed}: rewards reached {max(rewards)}, ended at {rewards[-1]}"
    )
    assert commands.shape[1] == 14 and np.all(np.isfinite(commands))
    assert commands[:, [6, 13]].min() >= 0.0 and commands[:, [6, 13]].max() <= 1.0  # normalized grippers


@pytest.mark.parametrize("seed", [0, 1])
def test_insertion_expert_succeeds(state_env, seed):
    rewards, _ = rollout(state_env("insertion"), "insertion", seed)
    assert max(rewards) == 4, f"seed {seed}: rewards reached {max(rewards)}"


def test_subsampling_keeps_interval_start_states_and_end_commands(state_env):
    from lerobot_pam.aloha.record import run_episode

    env = state_env("transfer_cube")
    full, info = run_episode(env, "transfer_cube", 3, subsample=1, cameras=())
    sub, sub_info = run_episode(env, "transfer_cube", 3, subsample=5, cameras=())
    steps = info["env_steps"]
    assert info["success"] and sub_info["success"] and len(full["action"]) == steps
    assert len(sub["action"]) == -(-steps // 5)
    np.testing.assert_array_equal(sub["observation.state"], full["observation.state"][::5])
    ends = np.minimum(np.arange(4, steps + 4, 5), steps - 1)
    np.testing.assert_array_equal(sub["action"], full["action"][ends])


def test_backend_is_picked_in_a_fresh_process_only_when_unset():
    code = "import os, lerobot_pam.aloha; print(os.environ.get('MUJOCO_GL'))"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    picked = run([sys.executable, "-c", code], env=env).stdout.strip().splitlines()[-1]
    expected = "egl" if rendering.egl_works() else ("osmesa" if rendering.osmesa_works() else "None")
    assert picked == expected
    kept = (
        run([sys.executable, "-c", code], env={**env, "MUJOCO_GL": "osmesa"}).stdout.strip().splitlines()[-1]
    )
    assert kept == "osmesa"


def test_eval_entry_point_ends_a_diverged_episode_as_a_failure(monkeypatch):
    from gym_aloha.env import AlohaEnv
    from gym_aloha.tasks.sim import BimanualViperXTask

    from lerobot_pam.aloha.env import make_env
    from lerobot_pam.aloha.eval import patch_physics_errors

    for owner, name in ((AlohaEnv, "step"), (AlohaEnv, "reset"), (BimanualViperXTask, "get_observation")):
        monkeypatch.setattr(owner, name, getattr(owner, name))  # restored after the test
    patch_physics_errors()
    env = make_env("transfer_cube", cameras=())
    env.reset(seed=0)
    _, reward, terminated, _, info = env.step(np.full(14, np.nan, dtype=np.float32))  # MuJoCo diverges
    assert terminated and reward == 0.0 and info == {"is_success": False, "physics_error": True}
    observation, _ = env.reset(seed=0)  # and the next episode starts clean
    np.testing.assert_allclose(observation["agent_pos"][:6], [0.0, -0.96, 1.16, 0.0, -0.3, 0.0], atol=1e-6)
    env.close()


# ----------------------------------------------------------------------------- with rendering


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("aloha") / "transfer_cube"
    result = run(
        [
            str(BIN / "lerobot-pam-record-aloha"),
            "--repo-id=local/aloha_test",
            f"--root={root}",
            "--num-episodes=2",
            "--task=transfer_cube",
            "--seed=0",
            f"--subsample={SUBSAMPLE}",
            f"--image-size={IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}",
        ]
    )
    assert "Kept 2 successful episodes of 2 tried" in result.stdout
    return root


@needs_rendering
def test_probing_egl_after_mujoco_rendered_keeps_rendering_working():
    # the probe once terminated the process's one EGL device display, which MuJoCo was using
    from lerobot_pam.aloha.env import make_env

    env = make_env("transfer_cube", cameras=("top",))
    try:
        first = env.reset(seed=0)[0]["pixels"]["top"].copy()
        if os.environ.get("MUJOCO_GL") == "egl":
            assert rendering.egl_works()
        again = env.reset(seed=0)[0]["pixels"]["top"]
        np.testing.assert_array_equal(first, again)
        assert first.std() > 0
    finally:
        env.close()


@needs_rendering
def test_recorded_dataset_schema_and_episode_boundaries(recorded, state_env):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_pam.aloha.record import run_episode
    from lerobot_pam.joint_paths import ConfigurationTable

    info = json.loads((recorded / "meta" / "info.json").read_text())
    assert info["fps"] == 50 // SUBSAMPLE and info["robot_type"] == "aloha"
    features = info["features"]
    assert features["observation.state"]["names"] == STATE_NAMES == features["action"]["names"]
    assert features["observation.state"]["shape"] == [14] and features["action"]["shape"] == [14]
    assert features["observation.images.top"]["dtype"] == "video"
    assert features["observation.images.top"]["shape"] == [*IMAGE_SIZE, 3]
    summary = json.loads((recorded / "pam_recording.json").read_text())
    assert summary["seeds"] == [0, 1] and summary["tried"] == 2

    dataset = LeRobotDataset("local/aloha_test", root=recorded)
    episodes = dataset.meta.episodes
    assert dataset.num_episodes == 2
    starts, ends = list(episodes["dataset_from_index"]), list(episodes["dataset_to_index"])
    assert starts[0] == 0 and ends[0] == starts[1] and ends[1] == dataset.num_frames
    for episode, seed in enumerate(summary["seeds"]):  # each episode is exactly that seed's rollout
        expected, _ = run_episode(state_env("transfer_cube"), "transfer_cube", seed, SUBSAMPLE, cameras=())
        assert ends[episode] - starts[episode] == len(expected["action"])
        first, last = dataset[starts[episode]], dataset[ends[episode] - 1]
        assert int(first["frame_index"]) == 0 and int(first["episode_index"]) == episode
        np.testing.assert_allclose(
            first["observation.state"].numpy(), expected["observation.state"][0], atol=1e-6
        )
        np.testing.assert_allclose(last["action"].numpy(), expected["action"][-1], atol=1e-6)
    image = dataset[5]["observation.images.top"]
    assert tuple(image.shape) == (3, *IMAGE_SIZE) and 0.05 < float(image.mean()) < 0.9

    table = ConfigurationTable.from_dataset(recorded)  # the sketch: 12 arm joints, both grippers excluded
    assert table.sketch_dims == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]


@needs_rendering
@pytest.mark.slow
def test_train_then_eval_in_the_standard_aloha_env(recorded, tmp_path):
    train_dir = tmp_path / "train"
    shape = (
        "--policy.num_control_points=10",
        f"--policy.resize_shape=[{IMAGE_SIZE[0]},{IMAGE_SIZE[1]}]",
        "--policy.crop_shape=[88,120]",
    )
    run(train_command("local/aloha_test", recorded, train_dir, 2, *shape, batch_size=2))
    checkpoint = pretrained(train_dir, 2)
    from lerobot_pam.configuration_pam import PamConfig

    config = PamConfig.from_pretrained(checkpoint)
    assert config.sketch_dims == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]  # grippers left to the action stream
    assert config.output_features["action"].shape == (14,) and config.num_control_points == 10

    # the env renders 480x640; the policy resizes to the dataset's 96x128. LeRobot's own `aloha` env is
    # made by LeRobot, before any PAM code runs, and the plugin sets nothing at import: on a headless
    # machine the user names the backend (README), as here.
    # The data is 10 fps (--subsample 5) and LeRobot's `aloha` env runs at 50 Hz: the checkpoint refuses
    # that rate unless told; this smoke test of the pipeline says so, and the warning names both rates.
    env = {**os.environ, "MUJOCO_GL": rendering.ensure_mujoco_gl() or "egl"}
    result = run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--env.type=aloha",
            "--env.task=AlohaTransferCube-v0",
            "--env.episode_length=10",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            "--policy.device=cpu",
            "--policy.allow_rate_mismatch=true",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        env=env,
    )
    assert (
        "recorded at 10 fps, and lerobot-eval --env.type=aloha runs it at 50 fps"
        in result.stdout + result.stderr
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and 0.0 <= info["overall"]["avg_max_reward"] <= 4.0
