"""gym_aloha env construction with control over what is rendered each step.

gym_aloha's task renders three 480x640 cameras (top, angle, front_close) in every step's
observation, though the gym env only returns ``top``. With software OpenGL that is ~0.1 s per
camera (the 4096^2 shadow map dominates, whatever the image size). :func:`set_cameras` swaps
the task instance's ``get_observation`` for one that renders only the cameras asked for (all
of them at the env's own 480x640, so frames are exactly the standard env's), or none at all;
physics, actions, rewards and ``agent_pos`` are untouched. The frames are kept in
``env.unwrapped.pam_images`` (name -> (H, W, 3) uint8); setting ``env.unwrapped.pam_render =
False`` skips rendering for the next observations (a recorder that subsamples uses this).
"""

from __future__ import annotations

import collections
import types
from collections.abc import Sequence

import numpy as np

from lerobot_pam.aloha import ensure_mujoco_gl
from lerobot_pam.aloha.expert import TASKS

CAMERAS = ("top", "angle", "front_close", "left_wrist", "right_wrist", "left_pillar", "right_pillar")
HEIGHT, WIDTH = 480, 640


def make_env(task: str = "transfer_cube", cameras: Sequence[str] = ("top",), max_episode_steps: int = 1000):
    """``gym.make("gym_aloha/<task id>", obs_type="pixels_agent_pos")`` rendering only `cameras`."""
    ensure_mujoco_gl()
    import gym_aloha  # noqa: F401  (registers the envs)
    import gymnasium as gym

    if task not in TASKS:
        raise ValueError(f"Unknown task {task!r}; choose one of {sorted(TASKS)}.")
    env = gym.make(
        f"gym_aloha/{TASKS[task]}",
        obs_type="pixels_agent_pos",
        max_episode_steps=max_episode_steps,
        disable_env_checker=True,
    )
    set_cameras(env, cameras)
    return env


def set_cameras(env, cameras: Sequence[str]) -> None:
    """Render only `cameras` (possibly none) in the env's observations, at 480x640."""
    unknown = [name for name in cameras if name not in CAMERAS]
    if unknown:
        raise ValueError(f"Unknown camera(s) {unknown}; gym_aloha's model has {list(CAMERAS)}.")
    base = env.unwrapped
    task = base._env.task
    blank = np.zeros((HEIGHT, WIDTH, 3), dtype=np.uint8)
    names = tuple(cameras)

    def get_observation(self, physics):
        observation = collections.OrderedDict()
        observation["qpos"] = self.get_qpos(physics)
        observation["qvel"] = self.get_qvel(physics)
        observation["env_state"] = self.get_env_state(physics)
        render = getattr(base, "pam_render", True)
        images = (
            {name: physics.render(height=HEIGHT, width=WIDTH, camera_id=name) for name in names}
            if render
            else {}
        )
        base.pam_images = images
        observation["images"] = {"top": images.get("top", blank), **images}
        return observation

    task.get_observation = types.MethodType(get_observation, task)
    base.pam_images = {}
    base.pam_render = True
