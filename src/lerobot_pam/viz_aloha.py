"""The sketch made visible on ALOHA: each gripper's path through forward kinematics, in the camera.

ALOHA's configuration is 14 joint values (per arm 6 joint angles + a normalized gripper); the
sketch describes the 12 arm joints (grippers are excluded), the action chunk all 14. To draw
them (the paper's Figures 1 and 5) every predicted configuration is set into a scratch copy of
the simulator's `qpos`, `mj_kinematics` places the bodies, and each arm's tool point (the site
between the fingers, `left_cam_focus` / `right_cam_focus`) is read in world coordinates; the
camera's pose (`cam_xpos`, `cam_xmat`) and vertical field of view (`cam_fovy`) project it to
pixels with a pinhole model. The live simulation is never touched.

    lerobot-pam-visualize --policy.path=<ALOHA PAM checkpoint> --env.type=aloha --env.task=insertion

A state checkpoint (``observation.environment_state``, trained on ``--obs-type state`` data)
rolls out in :class:`lerobot_pam.aloha.state_env.AlohaStateEnv` (``--env.type=aloha_state``,
with the data's ``--env.action_repeat``); the policy sees no image, and the top camera is
rendered only for the video, once per control step. A camera checkpoint trained on
``--obs-type camera`` data (``observation.images.top``, no object state) rolls out in the same env
observing the top camera at the checkpoint's image size (``--env.obs_type=pixels_agent_pos``); the
video is drawn on the env's full-size frame.

Orange: the sketch (remaining path of each gripper, never executed); blue: the action chunk.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch

from lerobot_pam.viz_common import CHUNK_COLOR, SKETCH_COLOR, RolloutResult, load_policy

ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
SIDES = ("left", "right")
TOOL_SITES = {"left": "left_cam_focus", "right": "right_cam_focus"}
STATE_DIM = 14  # per side: 6 arm joints, then the gripper
ENV_IDS = {"insertion": "gym_aloha/AlohaInsertion-v0", "transfer_cube": "gym_aloha/AlohaTransferCube-v0"}


class GripperProjector:
    """Forward kinematics of both grippers for ALOHA joint vectors, projected into a camera."""

    def __init__(self, physics, camera: str = "top"):
        import mujoco

        self._mujoco = mujoco
        self.model = physics.model.ptr
        self.live = physics.data.ptr
        self.scratch = mujoco.MjData(self.model)
        self.camera_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self.camera_id < 0:
            raise ValueError(f"The ALOHA model has no camera {camera!r}.")
        self.qpos_address = np.array(
            [
                self.model.jnt_qposadr[
                    mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, f"vx300s_{side}/{joint}")
                ]
                for side in SIDES
                for joint in ARM_JOINTS
            ]
        )  # (12,) qpos index of each arm joint, in state order without grippers
        self.site_ids = [
            mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, TOOL_SITES[side]) for side in SIDES
        ]

    @staticmethod
    def arm_joints(state: np.ndarray) -> np.ndarray:
        """(..., 14) ALOHA state or action -> (..., 12) arm joints (grippers dropped)."""
        state = np.asarray(state)
        return np.concatenate([state[..., 0:6], state[..., 7:13]], axis=-1)

    def tool_positions(self, arm_joints: np.ndarray) -> np.ndarray:
        """(N, 12) arm joint vectors -> (N, 2, 3) world positions of the left and right tool points."""
        arm_joints = np.atleast_2d(np.asarray(arm_joints, dtype=np.float64))
        out = np.empty((len(arm_joints), len(SIDES), 3))
        self.scratch.qpos[:] = self.live.qpos  # objects where they are; only the arms change
        for n, joints in enumerate(arm_joints):
            self.scratch.qpos[self.qpos_address] = joints
            self._mujoco.mj_kinematics(self.model, self.scratch)
            for s, site in enumerate(self.site_ids):
                out[n, s] = self.scratch.site_xpos[site]
        return out

    def project(self, points: np.ndarray, height: int, width: int) -> np.ndarray:
        """(..., 3) world points -> (..., 2) pixel coordinates (x right, y down) in an H x W image.

        MuJoCo cameras look along their local -z with +y up; cam_xmat holds the camera axes as
        columns in world coordinates, and fovy is the vertical field of view in degrees. Pixel
        (i, j) has its center at (i, j), as in dm_control's `Camera.matrix`.
        """
        position = self.live.cam_xpos[self.camera_id]
        rotation = self.live.cam_xmat[self.camera_id].reshape(3, 3)
        focal = 0.5 * height / np.tan(np.deg2rad(self.model.cam_fovy[self.camera_id]) / 2)
        local = (np.asarray(points, dtype=np.float64) - position) @ rotation  # rows: R^T (p - c)
        depth = np.maximum(-local[..., 2], 1e-6)
        u = (width - 1) / 2 + focal * local[..., 0] / depth
        v = (height - 1) / 2 - focal * local[..., 1] / depth
        return np.stack([u, v], axis=-1)

    def pixels(self, arm_joints: np.ndarray, height: int, width: int) -> np.ndarray:
        """(N, 12) arm joint vectors -> (N, 2, 2) pixels of the left and right tool points."""
        return self.project(self.tool_positions(arm_joints), height, width)


def draw_aloha_prediction(
    frame: np.ndarray,
    projector: GripperProjector,
    sketch_joints: np.ndarray | None,
    chunk_joints: np.ndarray | None,
) -> np.ndarray:
    """Draw each gripper's sketch path (P, 12 arm joints) and chunk (n, 12) on an RGB camera frame."""
    frame = np.ascontiguousarray(frame.copy())
    height, width = frame.shape[:2]
    thickness = max(1, height // 192)
    if sketch_joints is not None:
        paths = np.round(projector.pixels(sketch_joints, height, width)).astype(np.int32)  # (P, 2, 2)
        for side in range(len(SIDES)):
            cv2.polylines(
                frame, [np.ascontiguousarray(paths[:, side])], False, SKETCH_COLOR, thickness, cv2.LINE_AA
            )
            cv2.circle(
                frame, tuple(int(c) for c in paths[-1, side]), 3 * thickness, SKETCH_COLOR, -1, cv2.LINE_AA
            )
    if chunk_joints is not None:
        points = np.round(projector.pixels(chunk_joints, height, width)).astype(np.int32)  # (n, 2, 2)
        for point in points.reshape(-1, 2):
            cv2.circle(frame, tuple(int(c) for c in point), 2 * thickness, CHUNK_COLOR, -1, cv2.LINE_AA)
    return frame


def sketch_to_arm_joints(policy, sketch_path: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Decoded sketch (P, d_q) over the policy's sketch dims -> (P, 12) arm joints (others held at `state`)."""
    full = np.repeat(np.asarray(state, dtype=np.float64)[None], len(sketch_path), axis=0)  # (P, 14)
    full[:, policy.config.sketch_dims] = sketch_path
    return GripperProjector.arm_joints(full)


def make_aloha_env(task: str):
    """gym_aloha rendering only the top camera where lerobot_pam.aloha is there, else the stock env."""
    try:
        from lerobot_pam.aloha.env import make_env

        return make_env(task, cameras=("top",))
    except ImportError:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import gym_aloha  # noqa: F401
        import gymnasium as gym

        return gym.make(ENV_IDS[task], obs_type="pixels_agent_pos")


def make_aloha_state_env(
    task: str,
    action_repeat: int = 1,
    action_interpolation: str = "linear",
    observation_size: tuple[int, int] | None = None,
):
    """The object-state env (no camera in its observations; ``render()`` draws the top camera), or with
    `observation_size` (height, width) the camera env observing the top camera at that size."""
    from lerobot_pam.aloha.state_env import AlohaStateEnv

    if observation_size is None:
        return AlohaStateEnv(task, action_repeat=action_repeat, action_interpolation=action_interpolation)
    height, width = observation_size
    return AlohaStateEnv(
        task,
        action_repeat=action_repeat,
        action_interpolation=action_interpolation,
        obs_type="pixels_agent_pos",
        observation_height=height,
        observation_width=width,
    )


TOP_IMAGE = "observation.images.top"


def camera_observation_size(config) -> tuple[int, int] | None:
    """(height, width) of a checkpoint's top-camera input, or None when it takes no camera."""
    feature = config.input_features.get(TOP_IMAGE)
    return None if feature is None else tuple(int(side) for side in feature.shape[1:])


def record_aloha_rollout(
    checkpoint: str | Path | None,
    output_path: str | Path,
    task: str = "insertion",
    seed: int = 100000,
    max_steps: int = 400,
    device: str = "cpu",
    policy_and_processors: tuple | None = None,
    fps: int = 50,
    env_type: str = "aloha",
    action_repeat: int = 1,
    action_interpolation: str = "linear",
) -> RolloutResult:
    """Roll a PAM checkpoint out in gym_aloha; write the top camera with both grippers' sketch and chunk.

    `env_type` "aloha": the image env at 50 Hz (frames are the policy's own observations);
    "aloha_state": :class:`AlohaStateEnv`, each action spanning `action_repeat` physics steps,
    rendered only for the video (which then plays at 50 / `action_repeat` fps; `max_steps`
    counts control steps).
    """
    from lerobot.envs.utils import preprocess_observation
    from lerobot.utils.io_utils import write_video
    from tqdm import trange

    policy, pre, post = policy_and_processors or load_policy(checkpoint, device)
    if not policy.config.use_sketch:
        raise ValueError("This checkpoint has no sketch (use_sketch=false); there is nothing to draw.")
    state_dim = policy.config.input_features["observation.state"].shape[0]
    if state_dim != STATE_DIM:
        raise ValueError(
            f"An ALOHA checkpoint has a {STATE_DIM}-d observation.state; this one has {state_dim}."
        )
    uses_env_state = "observation.environment_state" in policy.config.input_features
    if env_type == "aloha_state":
        camera_size = None if uses_env_state else camera_observation_size(policy.config)
        if not uses_env_state and camera_size is None:
            raise ValueError(
                f"This checkpoint takes neither observation.environment_state nor {TOP_IMAGE} "
                f"(it takes {sorted(policy.config.input_features)}); roll it out with --env.type=aloha."
            )
        env = make_aloha_state_env(task, action_repeat, action_interpolation, camera_size)
        fps = env.metadata["render_fps"]
        camera_frame = lambda observation: env.render()  # noqa: E731
    elif env_type == "aloha":
        if uses_env_state:
            raise ValueError(
                "This checkpoint takes observation.environment_state; roll it out with --env.type=aloha_state."
            )
        env = make_aloha_env(task)
        camera_frame = lambda observation: np.ascontiguousarray(observation["pixels"]["top"]).copy()  # noqa: E731
    else:
        raise ValueError(f"env_type must be 'aloha' or 'aloha_state', got {env_type!r}.")
    observation, _ = env.reset(seed=seed)
    projector = GripperProjector(env.unwrapped._env.physics, "top")
    policy.reset()
    frames, sketch, chunk, replans, max_reward, success = [], None, None, 0, 0.0, False
    step = 0
    for step in trange(max_steps, desc="PAM ALOHA rollout", leave=False):  # noqa: B007  (step is reported after the loop)
        batch = pre(preprocess_observation({k: _batched(v) for k, v in observation.items()}))
        replanning = len(policy._queues["action"]) == 0
        with torch.inference_mode():
            action = policy.select_action(batch)
        if replanning:
            replans += 1
            state = np.asarray(observation["agent_pos"])
            sketch = sketch_to_arm_joints(policy, policy.last_sketch_path[0].cpu().numpy(), state)
            queued = [action] + list(policy._queues["action"])
            chunk = GripperProjector.arm_joints(np.stack([post(a)[0].cpu().numpy() for a in queued]))
        frames.append(draw_aloha_prediction(camera_frame(observation), projector, sketch, chunk))
        observation, reward, terminated, truncated, info = env.step(post(action)[0].cpu().numpy())
        max_reward = max(max_reward, float(reward))
        success = success or bool(info.get("is_success", False))
        if terminated or truncated:
            break
    frames.append(draw_aloha_prediction(camera_frame(observation), projector, sketch, chunk))
    env.close()
    output_path = Path(output_path)
    output_path.parent.mkdir(parents=True, exist_ok=True)
    write_video(str(output_path), frames, fps=fps)
    return RolloutResult(output_path, max_reward, success, step + 1, replans)


def _batched(value):
    if isinstance(value, dict):
        return {k: _batched(v) for k, v in value.items()}
    return np.ascontiguousarray(value)[None]  # MuJoCo frames may be negative-stride views
