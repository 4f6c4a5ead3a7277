"""The sketch made visible: Push-T rollouts with the predicted sketch and action chunk drawn on.

Push-T's configuration is the pusher position in the 512 x 512 world, so the decoded sketch
path and the action chunk are drawn directly in pixel space (the paper's Figures 1 and 5).
At every replan the overlay is refreshed; in between, the latest prediction stays drawn.
ALOHA (joint space) goes through forward kinematics into the camera: see viz_aloha.py; what
both share (colors, the rollout record, checkpoint loading, contact sheets) is in viz_common.py.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from lerobot.utils.io_utils import write_video
from tqdm import trange

from lerobot_pam.viz_common import CHUNK_COLOR, SKETCH_COLOR, RolloutResult, load_policy, write_contact_sheet

PUSHT_WORLD_SIZE = 512.0


def draw_prediction(
    frame: np.ndarray,
    sketch_path: np.ndarray | None,
    action_chunk: np.ndarray | None,
    world_size: float = PUSHT_WORLD_SIZE,
) -> np.ndarray:
    """Draw a sketch path (P, 2) and an action chunk (n, 2), both in world units, on an RGB frame."""
    frame = np.ascontiguousarray(frame.copy())
    scale = frame.shape[1] / world_size
    to_pixels = lambda points: np.round(np.asarray(points, dtype=np.float64) * scale).astype(np.int32)  # noqa: E731
    thickness = max(1, frame.shape[0] // 192)
    if sketch_path is not None:
        cv2.polylines(frame, [to_pixels(sketch_path)], False, SKETCH_COLOR, thickness, cv2.LINE_AA)
        cv2.circle(frame, tuple(to_pixels(sketch_path[-1])), 3 * thickness, SKETCH_COLOR, -1, cv2.LINE_AA)
    if action_chunk is not None:
        for point in to_pixels(action_chunk):
            cv2.circle(frame, tuple(point), 2 * thickness, CHUNK_COLOR, -1, cv2.LINE_AA)
    return frame


def record_pusht_rollout(
    checkpoint: str | Path,
    output_path: str | Path,
    obs_type: str = "environment_state_agent_pos",
    seed: int = 100000,
    max_steps: int = 300,
    size: int = 384,
    device: str = "cpu",
) -> RolloutResult:
    """Roll a PAM checkpoint out in gym_pusht and write a video with sketch and chunk drawn on."""
    import gym_pusht  # noqa: F401  (registers the env)

    policy, pre, post = load_policy(checkpoint, device)
    if not policy.config.use_sketch:
        raise ValueError("This checkpoint has no sketch (use_sketch=false); there is nothing to draw.")
    env = gym.make(
        "gym_pusht/PushT-v0",
        obs_type=obs_type,
        render_mode="rgb_array",
        visualization_width=size,
        visualization_height=size,
        max_episode_steps=max_steps,
    )
    observation, _ = env.reset(seed=seed)
    policy.reset()
    frames, sketch, chunk, replans, max_reward, success = [], None, None, 0, 0.0, False
    for step in trange(max_steps, desc="PAM rollout", leave=False):  # noqa: B007  (step is reported after the loop)
        batch = pre(preprocess_observation({k: np.asarray(v)[None] for k, v in observation.items()}))
        replanning = len(policy._queues["action"]) == 0
        with torch.inference_mode():
            action = policy.select_action(batch)
        if replanning:
            replans += 1
            sketch = policy.last_sketch_path[0].cpu().numpy()
            queued = [action] + list(policy._queues["action"])
            chunk = np.stack([post(a)[0].cpu().numpy() for a in queued])
        frames.append(draw_prediction(env.render(), sketch, chunk))
        observation, reward, terminated, truncated, info = env.step(post(action)[0].cpu().numpy())
        max_reward = max(max_reward, float(reward))
        success = success or bool(info.get("is_success", False))
        if terminated or truncated:
            break
    frames.append(draw_prediction(env.render(), sketch, chunk))
    env.close()
    output_path = Path(output_path)
    output_path.parent.mkdir(parents=True, exist_ok=True)
    write_video(str(output_path), frames, fps=env.metadata.get("render_fps", 10))
    return RolloutResult(output_path, max_reward, success, step + 1, replans)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lerobot-pam-visualize",
        description="Render a Push-T or ALOHA rollout of a PAM checkpoint with the predicted sketch and action chunk drawn.",
    )
    parser.add_argument(
        "--policy.path", dest="policy_path", required=True, help="PAM pretrained_model folder"
    )
    parser.add_argument("--output", default="outputs/pam_rollout.mp4")
    parser.add_argument(
        "--env.type",
        dest="env_type",
        choices=["pusht", "aloha", "aloha_state"],
        default=None,
        help="default: aloha for a 14-d observation.state (aloha_state when it also takes "
        "observation.environment_state, or was trained on lerobot-pam-record-aloha --obs-type camera "
        "data), else pusht",
    )
    parser.add_argument(
        "--env.task",
        dest="task",
        default=None,
        help="ALOHA: insertion or transfer_cube (or AlohaInsertion-v0, AlohaTransferCube-v0); default: "
        "aloha_state: the task whose object state the checkpoint takes, aloha: insertion",
    )
    parser.add_argument(
        "--env.action_repeat",
        dest="action_repeat",
        type=int,
        default=None,
        help="aloha_state: physics steps per action (default: 50 / the training data's fps)",
    )
    parser.add_argument(
        "--env.action_interpolation",
        dest="action_interpolation",
        choices=["linear", "hold"],
        default=None,
        help="aloha_state: default: the training data's (else linear)",
    )
    parser.add_argument(
        "--env.obs_type", dest="obs_type", default=None, help="Push-T; default: from the checkpoint"
    )
    parser.add_argument("--seed", type=int, default=100000)
    parser.add_argument("--max-steps", type=int, default=None, help="default: 300 (Push-T), 400 (ALOHA)")
    parser.add_argument("--size", type=int, default=384)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--stills", default=None, help="also write a PNG of 4 evenly spaced frames here")
    args = parser.parse_args(argv)
    checkpoint = Path(args.policy_path)
    if not (checkpoint / "config.json").exists():
        parser.error(f"{checkpoint} is not a checkpoint folder (no config.json); pass .../pretrained_model.")
    env_type = args.env_type or _env_type_of(checkpoint)
    if env_type in ("aloha", "aloha_state"):
        from lerobot_pam.aloha.state_env import task_name
        from lerobot_pam.viz_aloha import record_aloha_rollout

        try:
            task = task_name(args.task) if args.task else _task_of(checkpoint, env_type)
        except ValueError as error:
            parser.error(str(error))
        repeat, interpolation = 1, "linear"
        if env_type == "aloha_state":
            recorded_repeat, recorded_interpolation = _control_of(checkpoint)
            repeat = args.action_repeat or recorded_repeat
            interpolation = args.action_interpolation or recorded_interpolation
        max_steps = args.max_steps or 400 // repeat
        result = record_aloha_rollout(
            checkpoint,
            args.output,
            task,
            args.seed,
            max_steps,
            args.device,
            env_type=env_type,
            action_repeat=repeat,
            action_interpolation=interpolation,
        )
    else:
        obs_type = args.obs_type or _obs_type_of(checkpoint)
        result = record_pusht_rollout(
            checkpoint, args.output, obs_type, args.seed, args.max_steps or 300, args.size, args.device
        )
    print(
        f"wrote {result.video_path}: {result.steps} steps, {result.replans} replans, "
        f"max reward {result.max_reward:.3f}, success {result.success}"
    )
    if args.stills:
        print(f"wrote {write_contact_sheet(result.video_path, args.stills)}")
    return 0


def _env_type_of(checkpoint: Path) -> str:
    import json

    features = json.loads((checkpoint / "config.json").read_text()).get("input_features", {})
    if list(features.get("observation.state", {}).get("shape", [])) != [14]:
        return "pusht"
    if "observation.environment_state" in features:
        return "aloha_state"
    return "aloha_state" if _recording_of(checkpoint).get("obs_type") == "camera" else "aloha"


def _recording_of(checkpoint: Path) -> dict:
    """lerobot-pam-record-aloha's notes (pam_recording.json) on the checkpoint's training data; {} where
    the data is not on this machine."""
    import json

    try:
        root = Path(json.loads((checkpoint / "train_config.json").read_text())["dataset"]["root"])
        return json.loads((root / "pam_recording.json").read_text())
    except (OSError, KeyError, TypeError, ValueError):
        return {}


def _task_of(checkpoint: Path, env_type: str) -> str:
    """The ALOHA task a checkpoint was trained on, told by the size of its object state (aloha_state:
    7 numbers, the cube's pose, for TransferCube; 14, the peg's and the socket's, for Insertion)."""
    import json

    from lerobot_pam.aloha.state_env import ENV_STATE_NAMES, task_name

    if env_type != "aloha_state":
        return "insertion"
    features = json.loads((checkpoint / "config.json").read_text()).get("input_features", {})
    if "observation.environment_state" not in features:  # a camera checkpoint: its recording names the task
        recorded = _recording_of(checkpoint).get("task")
        if recorded is None:
            raise ValueError(
                f"{checkpoint} takes no object state and its training data's pam_recording.json is not on this "
                "machine, so its task is unknown; pass --env.task=transfer_cube or --env.task=insertion."
            )
        return task_name(recorded)
    shape = list(features.get("observation.environment_state", {}).get("shape", []))
    tasks = [task for task, names in ENV_STATE_NAMES.items() if shape == [len(names)]]
    if len(tasks) != 1:
        raise ValueError(
            f"{checkpoint} takes an observation.environment_state of shape {shape}, which is no ALOHA task's "
            f"object state ({ {t: len(n) for t, n in ENV_STATE_NAMES.items()} }); pass --env.task."
        )
    return tasks[0]


def _control_of(checkpoint: Path) -> tuple[int, str]:
    """(action_repeat, action_interpolation) of the data the checkpoint was trained on: 50 Hz / its
    fps, and what lerobot-pam-record-aloha noted; (1, "linear") where unknown."""
    import json

    try:
        root = Path(json.loads((checkpoint / "train_config.json").read_text())["dataset"]["root"])
        fps = json.loads((root / "meta" / "info.json").read_text())["fps"]
    except (OSError, KeyError, TypeError, ValueError):
        print(
            "lerobot-pam-visualize: the training data's fps is unknown; one physics step per action "
            "(pass --env.action_repeat to change)"
        )
        return 1, "linear"
    try:
        interpolation = (
            json.loads((root / "pam_recording.json").read_text()).get("action_interpolation") or "linear"
        )
    except (OSError, ValueError):
        interpolation = "linear"
    return max(1, 50 // int(fps)), interpolation


def _obs_type_of(checkpoint: Path) -> str:
    import json

    features = json.loads((checkpoint / "config.json").read_text()).get("input_features", {})
    return (
        "pixels_agent_pos"
        if any(k.startswith("observation.image") for k in features)
        else "environment_state_agent_pos"
    )


if __name__ == "__main__":
    raise SystemExit(main())
