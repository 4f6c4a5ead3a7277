"""``lerobot-pam-record-aloha``: scripted gym_aloha demonstrations into a LeRobotDataset v3.

Each attempt resets the standard gym_aloha env with the next seed (``--seed``, ``--seed`` + 1,
...; the seed sets the object poses), runs the scripted expert of :mod:`lerobot_pam.aloha.expert`
through ``env.step`` to the end of its script, and keeps the episode only if the env reported
success (``info["is_success"]``, the reward reaching 4, what ``lerobot-eval`` counts) at some
step. It stops after ``--num-episodes`` successes (or ``--max-tries`` attempts) and prints how
many it tried.

Features (names as in the Hub's ``lerobot/aloha_sim_*`` datasets):
  ``observation.state`` (14) float32: the env's ``agent_pos``, per arm (left first) waist,
      shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate (rad) and gripper (normalized,
      0 closed .. 1 open), named ``left_waist`` ... ``right_gripper``;
  ``action`` (14) float32: the command sent to ``env.step``, same layout and names;
  ``observation.images.<camera>`` video: the env's 480x640 frame of each ``--cameras`` camera,
      area-downsampled to ``--image-size`` (default 120x160; the policy resizes the env's
      480x640 frames to the same size with ``--policy.resize_shape``).

Rate: the env steps at 50 Hz. ``--subsample k`` (or ``--fps 50/k``) keeps every k-th step; the
action of a kept frame is the command of the last env step of its k-step interval (the joint
target the arm should reach by the next kept frame). ``lerobot-eval --env.type=aloha`` runs the
policy at the env's 50 Hz, one action per env step, so a policy meant for that must be trained
on 50 fps data (the default); ``--subsample 5`` gives 10 Hz data, close to the paper's 8 Hz,
for offline use.

    lerobot-pam-record-aloha --repo-id local/aloha_transfer_cube --root data/aloha_transfer_cube \\
        --num-episodes 50 --task transfer_cube --seed 0

State mode (``--obs-type state``): no camera is rendered; the features are
  ``observation.state`` (14) and ``action`` (14) as above, and
  ``observation.environment_state`` (7 or 14) float32: the object poses, gym_aloha's
      ``env_state`` (cube; peg then socket), xyz then quaternion wxyz, named ``cube_x`` ...
      (:data:`lerobot_pam.aloha.state_env.ENV_STATE_NAMES`).
The episode runs through :class:`~lerobot_pam.aloha.state_env.AlohaStateEnv` with
``action_repeat = --subsample`` and ``--action-interpolation``: the expert plans at 50 Hz, and
every k-th command (the one for the end of each k-step interval) is sent as one action, which
the env spreads over k physics steps (linear: from the previous action; hold: unchanged), which
is exactly what ``lerobot-eval --env.type=aloha_state --env.action_repeat=k
--env.action_interpolation=...`` executes. A frame is the state at the start of an interval and
the action sent for it; success is checked in that execution, so only demonstrations that
succeed at the policy's own control rate are kept.

    lerobot-pam-record-aloha --obs-type state --subsample 5 --repo-id local/aloha_state_tc \\
        --root data/aloha_state_tc --num-episodes 50 --task transfer_cube

Camera mode (``--obs-type camera``): as state mode (the same env, rate and interpolation), but
observed as a real robot is, through the top camera and the joints, with no object pose:
  ``observation.state`` (14) and ``action`` (14) as above, and
  ``observation.images.top`` video: the env's own observation frame, rendered at ``--image-size``
      (default 96x128) with its camera settings (no shadows, no multisampling), exactly what
      ``lerobot-eval --env.type=aloha_state --env.obs_type=pixels_agent_pos
      --env.observation_height=H --env.observation_width=W`` shows the policy (up to the video
      codec's loss).

    lerobot-pam-record-aloha --obs-type camera --subsample 10 --repo-id local/aloha_camera_tc \\
        --root data/aloha_camera_tc --num-episodes 50 --task transfer_cube
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lerobot_pam.aloha import ensure_mujoco_gl
from lerobot_pam.aloha.expert import ENV_FPS, STATE_NAMES, TASK_PROMPTS, TASKS, make_expert
from lerobot_pam.aloha.state_env import OBSERVATION_SIZE

DEFAULT_IMAGE_SIZE = (120, 160)
DEFAULT_CAMERAS = ("top",)
OBS_TYPES = ("image", "state", "camera")
STATE_ENV_OBS_TYPES = {"state": "state", "camera": "pixels_agent_pos"}  # the AlohaStateEnv behind each
RECORDING_FILE = "pam_recording.json"  # next to meta/: task, seeds kept and tried, rate, sizes


def aloha_features(cameras: Sequence[str], image_size: tuple[int, int]) -> dict[str, dict]:
    """LeRobot feature spec of a recording."""
    features = {
        f"observation.images.{camera}": {
            "dtype": "video",
            "shape": (*image_size, 3),
            "names": ["height", "width", "channel"],
        }
        for camera in cameras
    }
    features["observation.state"] = {"dtype": "float32", "shape": (14,), "names": list(STATE_NAMES)}
    features["action"] = {"dtype": "float32", "shape": (14,), "names": list(STATE_NAMES)}
    return features


def state_features(task: str) -> dict[str, dict]:
    """LeRobot feature spec of a state recording (no cameras)."""
    from lerobot_pam.aloha.state_env import ENV_STATE_NAMES

    names = ENV_STATE_NAMES[task]
    return {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": list(STATE_NAMES)},
        "observation.environment_state": {"dtype": "float32", "shape": (len(names),), "names": list(names)},
        "action": {"dtype": "float32", "shape": (14,), "names": list(STATE_NAMES)},
    }


def observed_features(observation: dict) -> dict[str, np.ndarray]:
    """An :class:`AlohaStateEnv` observation as the dataset's features (object state, or camera frames)."""
    features = {"observation.state": observation["agent_pos"].astype(np.float32)}
    if "environment_state" in observation:
        features["observation.environment_state"] = observation["environment_state"].astype(np.float32)
    for camera, frame in observation.get("pixels", {}).items():
        features[f"observation.images.{camera}"] = frame
    return features


def run_state_episode(env, task: str, seed: int) -> tuple[dict[str, np.ndarray], dict]:
    """One scripted episode through an :class:`AlohaStateEnv` (which holds each command for its
    ``action_repeat`` physics steps); returns (frames: feature -> (T, ...) array, info).

    Frame t is the observation before control step t (object state or camera frames, as the env
    observes) and the command held over it: the expert's command for the last physics step of the
    interval. info as in :func:`run_episode`, with `env_steps` counted in physics steps and
    `first_success_step` in control steps.
    """
    k = env.unwrapped.action_repeat
    observation, _ = env.reset(seed=seed)
    expert = make_expert(task)
    expert.reset(env)
    observed, actions = [], []
    first_success, max_reward, step = None, 0.0, 0
    while not expert.done:
        for _ in range(k):
            action = expert.act()  # the plan at 50 Hz; the interval's last command is the one held
        observed.append(observed_features(observation))
        actions.append(action.astype(np.float32))
        observation, reward, _, _, info = env.step(action)  # keeps going after success, to the script's end
        step += 1
        max_reward = max(max_reward, float(reward))
        if info["is_success"] and first_success is None:
            first_success = step
    frames = {key: np.stack([frame[key] for frame in observed]) for key in observed[0]}
    frames["action"] = np.stack(actions)
    info = {
        "success": first_success is not None,
        "first_success_step": first_success,
        "env_steps": step * k,
        "max_reward": max_reward,
        "max_ik_error": expert.max_ik_error,
    }
    return frames, info


def run_episode(
    env,
    task: str,
    seed: int,
    subsample: int = 1,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
) -> tuple[dict[str, np.ndarray], dict]:
    """One scripted episode; returns (frames: feature -> (T, ...) array, info).

    Frames are kept every `subsample` env steps, starting at the reset observation. info holds
    `success` (the env reported success at some step), `first_success_step`, `env_steps`,
    `max_reward`, `max_ik_error`.
    """
    from lerobot_pam.aloha.rendering import downsample

    base = env.unwrapped
    base.pam_render = bool(cameras)
    observation, _ = env.reset(seed=seed)
    expert = make_expert(task)
    expert.reset(env)
    states, actions, images = [], [], {camera: [] for camera in cameras}
    first_success, max_reward, step = None, 0.0, 0
    interval_start = None
    while not expert.done:
        if step % subsample == 0:
            interval_start = observation["agent_pos"].astype(np.float32)
            for camera in cameras:
                images[camera].append(downsample(base.pam_images[camera], *image_size))
        action = expert.act()
        base.pam_render = bool(cameras) and (step + 1) % subsample == 0  # render only kept frames
        observation, reward, _, _, info = env.step(action)
        step += 1
        max_reward = max(max_reward, float(reward))
        if info.get("is_success") and first_success is None:
            first_success = step
        if step % subsample == 0 or expert.done:
            states.append(interval_start)
            actions.append(action.astype(np.float32))
    frames = {"observation.state": np.stack(states), "action": np.stack(actions)}
    for camera in cameras:
        frames[f"observation.images.{camera}"] = np.stack(images[camera][: len(states)])
    info = {
        "success": first_success is not None,
        "first_success_step": first_success,
        "env_steps": step,
        "max_reward": max_reward,
        "max_ik_error": expert.max_ik_error,
    }
    return frames, info


def record(
    repo_id: str,
    root: str | Path | None,
    num_episodes: int,
    task: str = "transfer_cube",
    seed: int = 0,
    subsample: int = 1,
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    overwrite: bool = False,
    max_tries: int | None = None,
    progress: bool = True,
    obs_type: str = "image",
    action_interpolation: str = "linear",
) -> dict:
    """Record `num_episodes` successful scripted episodes; returns a summary dict (also saved as
    ``<root>/pam_recording.json``). `obs_type` "state" records object state and renders nothing
    (`cameras` and `image_size` are then unused); "camera" records the top camera at `image_size`
    as the state env observes it (`cameras` unused)."""
    ensure_mujoco_gl()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME
    from tqdm import tqdm

    from lerobot_pam.aloha.env import make_env
    from lerobot_pam.datasets.pusht import prepare_root, writing_dataset

    if task not in TASKS:
        raise ValueError(f"Unknown task {task!r}; choose one of {sorted(TASKS)}.")
    if num_episodes < 1:
        raise ValueError(f"--num-episodes must be >= 1, got {num_episodes}.")
    if obs_type not in OBS_TYPES:
        raise ValueError(f"--obs-type must be one of {list(OBS_TYPES)}, got {obs_type!r}.")
    if subsample < 1 or ENV_FPS % subsample:
        raise ValueError(
            f"--subsample must divide the env's {ENV_FPS} Hz (1, 2, 5, 10, 25, 50), got {subsample}."
        )
    max_tries = max_tries if max_tries is not None else 2 * num_episodes + 5
    root = Path(root).expanduser() if root is not None else HF_LEROBOT_HOME / repo_id
    prepare_root(root, overwrite)

    state = obs_type in STATE_ENV_OBS_TYPES  # through AlohaStateEnv, each command held k physics steps
    if state:
        from lerobot_pam.aloha.state_env import AlohaStateEnv

        cameras = ("top",) if obs_type == "camera" else ()
        env = AlohaStateEnv(
            task,
            action_repeat=subsample,
            action_interpolation=action_interpolation,
            obs_type=STATE_ENV_OBS_TYPES[obs_type],
            observation_height=image_size[0],
            observation_width=image_size[1],
        )
        features = aloha_features(cameras, image_size) if cameras else state_features(task)
    else:
        env = make_env(task, cameras=cameras)
        features = aloha_features(cameras, image_size)
    fps = ENV_FPS // subsample
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=fps,
        features=features,
        root=root,
        robot_type="aloha",
        use_videos=bool(cameras),
    )
    camera_render = None  # the state env's frames: the settings lerobot-eval must render them with
    if state and cameras:
        quality = env.unwrapped.physics.model.vis.quality
        camera_render = {"shadowsize": int(quality.shadowsize), "offsamples": int(quality.offsamples)}
    kept, failed, tried = [], [], 0
    start = time.perf_counter()
    bar = tqdm(total=num_episodes, desc=f"Recording {TASKS[task]}", unit="ep", disable=not progress)
    with writing_dataset():
        try:
            while len(kept) < num_episodes and tried < max_tries:
                episode_seed = seed + tried
                tried += 1
                if state:
                    frames, info = run_state_episode(env, task, episode_seed)
                else:
                    frames, info = run_episode(env, task, episode_seed, subsample, cameras, image_size)
                if not info["success"]:
                    failed.append(episode_seed)
                    bar.set_postfix(tried=tried, failed=len(failed))
                    continue
                for t in range(len(frames["action"])):
                    dataset.add_frame(
                        {key: values[t] for key, values in frames.items()} | {"task": TASK_PROMPTS[task]}
                    )
                dataset.save_episode()
                kept.append(episode_seed)
                bar.update(1)
                bar.set_postfix(tried=tried, failed=len(failed))
        finally:
            bar.close()
            dataset.finalize()
            env.close()
    summary = {
        "task": task,
        "env_id": f"{'lerobot_env_aloha_state' if state else 'gym_aloha'}/{TASKS[task]}",
        "repo_id": repo_id,
        "root": str(root),
        "episodes": len(kept),
        "tried": tried,
        "failed_seeds": failed,
        "seeds": kept,
        "first_seed": seed,
        "obs_type": obs_type,
        "fps": fps,
        "subsample": subsample,
        "action_interpolation": action_interpolation if state else None,
        "execution": f"every {subsample}-th command sent, spread over {subsample} physics steps "
        f"(AlohaStateEnv action_repeat={subsample}, action_interpolation={action_interpolation})"
        if state
        else "the expert's 50 Hz commands, every subsample-th frame kept",
        "image_size": list(image_size) if cameras else None,
        "camera_render": camera_render,
        "cameras": list(cameras),
        "seconds": round(time.perf_counter() - start, 1),
    }
    if kept:
        (root / RECORDING_FILE).write_text(json.dumps(summary, indent=2))
    return summary


# ----------------------------------------------------------------------------- CLI


def _size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(part) for part in text.lower().replace(",", "x").split("x"))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected HxW like 120x160, got {text!r}") from error
    if height < 8 or width < 8 or height > 480 or width > 640:
        raise argparse.ArgumentTypeError(f"image size must lie within 8x8 .. 480x640, got {text!r}")
    return height, width


def _cameras(text: str) -> list[str]:
    from lerobot_pam.aloha.env import CAMERAS

    if text.strip().lower() in ("none", ""):
        return []
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in CAMERAS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"cameras must be a comma-separated subset of {list(CAMERAS)} (or 'none'), got {text!r}"
        )
    return names


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lerobot-pam-record-aloha",
        description="Record scripted gym_aloha demonstrations (IK expert) into a LeRobotDataset v3; "
        "only successful episodes are kept.",
    )
    parser.add_argument("--repo-id", default=None, help="dataset id (default local/aloha_<task>)")
    parser.add_argument(
        "--root", type=Path, default=None, help="output dir (default $HF_LEROBOT_HOME/<repo-id>)"
    )
    parser.add_argument(
        "--num-episodes", type=int, default=50, help="successful episodes to keep (default %(default)s)"
    )
    parser.add_argument("--task", choices=sorted(TASKS), default="transfer_cube")
    parser.add_argument(
        "--seed", type=int, default=0, help="env seed of the first attempt; attempt i uses seed + i"
    )
    rate = parser.add_mutually_exclusive_group()
    rate.add_argument(
        "--subsample",
        type=int,
        default=None,
        help="keep every k-th 50 Hz env step (default 1); state: hold each command k physics steps",
    )
    rate.add_argument(
        "--fps", type=int, default=None, help="dataset rate; must divide 50 (50, 25, 10, 5, ...)"
    )
    parser.add_argument(
        "--obs-type",
        choices=OBS_TYPES,
        default="image",
        help="image: camera frames (lerobot-eval --env.type=aloha); state: object poses as "
        "observation.environment_state, nothing rendered, each command held for --subsample "
        "physics steps (lerobot-eval --env.type=aloha_state --env.action_repeat=k); camera: as state, "
        "with the top camera rendered at --image-size (default 96x128) instead of object poses "
        "(lerobot-eval --env.type=aloha_state --env.obs_type=pixels_agent_pos)",
    )
    parser.add_argument(
        "--action-interpolation",
        choices=("linear", "hold"),
        default=None,
        help="state, camera: how each action spreads over its --subsample physics steps (default "
        "linear: from the previous action; hold: unchanged); evaluate with the same",
    )
    parser.add_argument(
        "--image-size",
        type=_size,
        default=None,
        help="HxW of the stored frames (default 120x160; camera: 96x128, rendered at that size)",
    )
    parser.add_argument(
        "--cameras",
        type=_cameras,
        default=None,
        help="comma-separated cameras (default top; lerobot-eval's aloha env only gives top); "
        "'none' records states and actions only (fast: no rendering)",
    )
    parser.add_argument(
        "--max-tries", type=int, default=None, help="give up after this many attempts (default 2N+5)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    if args.fps is not None:
        if args.fps < 1 or ENV_FPS % args.fps:
            parser.error(f"--fps must divide the env's {ENV_FPS} Hz (50, 25, 10, 5, 2, 1), got {args.fps}")
        subsample = ENV_FPS // args.fps
    else:
        subsample = args.subsample or 1
    state, camera = args.obs_type == "state", args.obs_type == "camera"
    if state and (args.cameras is not None or args.image_size is not None):
        parser.error(
            "--cameras and --image-size apply to --obs-type image or camera; a state recording renders nothing"
        )
    if camera and args.cameras is not None:
        parser.error("--obs-type camera records the top camera (the one the env observes); drop --cameras")
    if args.obs_type == "image" and args.action_interpolation is not None:
        parser.error(
            "--action-interpolation applies to --obs-type state or camera (image recordings keep the 50 Hz "
            "commands)"
        )
    args.action_interpolation = args.action_interpolation or "linear"
    cameras = [] if state else (args.cameras if args.cameras is not None else list(DEFAULT_CAMERAS))
    image_size = args.image_size or (OBSERVATION_SIZE if camera else DEFAULT_IMAGE_SIZE)
    repo_id = (
        args.repo_id or f"local/aloha_{'' if args.obs_type == 'image' else args.obs_type + '_'}{args.task}"
    )
    try:
        summary = record(
            repo_id,
            args.root,
            args.num_episodes,
            args.task,
            args.seed,
            subsample,
            image_size,
            cameras,
            args.overwrite,
            args.max_tries,
            obs_type=args.obs_type,
            action_interpolation=args.action_interpolation,
        )
    except (FileExistsError, ValueError) as error:
        print(f"lerobot-pam-record-aloha: error: {error}", file=sys.stderr)
        return 2
    print(
        f"Kept {summary['episodes']} successful episodes of {summary['tried']} tried "
        f"(failed seeds: {summary['failed_seeds'] or 'none'}) at {summary['fps']} fps -> {summary['root']} "
        f"in {summary['seconds']} s"
    )
    if summary["episodes"] and camera:
        h, w = image_size
        print(
            f"Train PAM on it, then evaluate with the same camera, size and rate:\n"
            f"  lerobot-train --policy.type=pam --dataset.repo_id={repo_id} --dataset.root={summary['root']}\n"
            f"  lerobot-eval --policy.path=<checkpoint> --env.type=aloha_state --env.task={TASKS[args.task]} "
            f"--env.obs_type=pixels_agent_pos --env.observation_height={h} --env.observation_width={w} "
            f"--env.action_repeat={subsample} --env.action_interpolation={args.action_interpolation}"
        )
    elif summary["episodes"] and state:
        print(
            f"Train PAM on it, then evaluate at the same rate:\n"
            f"  lerobot-train --policy.type=pam --dataset.repo_id={repo_id} --dataset.root={summary['root']}\n"
            f"  lerobot-eval --policy.path=<checkpoint> --env.type=aloha_state --env.task={TASKS[args.task]} "
            f"--env.action_repeat={subsample} --env.action_interpolation={args.action_interpolation}"
        )
    elif summary["episodes"] and cameras:
        h, w = image_size
        print(
            f"Train PAM on it (the env renders 480x640; resize_shape makes the policy take both):\n"
            f"  lerobot-train --policy.type=pam --dataset.repo_id={repo_id} --dataset.root={summary['root']} "
            f"--policy.resize_shape=[{h},{w}] --policy.crop_shape=[{h - h // 12},{w - w // 12}]"
        )
    return 0 if summary["episodes"] == args.num_episodes else 1


if __name__ == "__main__":
    sys.exit(main())
