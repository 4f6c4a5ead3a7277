"""`PushTSim`: gym_pusht's Push-T as a 2-DoF robot with one overhead camera."""

from __future__ import annotations

import numpy as np

from lerobot_robot_pam_sim._sim import SimRobot
from lerobot_robot_pam_sim.config_pusht_sim import PushTSimConfig


class PushTSim(SimRobot):
    """Observation: pusher position `x.pos`, `y.pos` (world pixels, 0..512) and camera `top`;
    action: the commanded pusher position `x.pos`, `y.pos` (clipped to the workspace)."""

    config_class = PushTSimConfig
    name = "pusht_sim"
    joint_names = ("x", "y")

    @property
    def camera_shape(self) -> tuple[int, int, int]:
        return (self.config.image_size, self.config.image_size, 3)

    def _make_env(self):
        import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
        import gymnasium as gym

        size = self.config.image_size
        return gym.make(
            "gym_pusht/PushT-v0",
            obs_type="pixels_agent_pos",
            render_mode="rgb_array",
            observation_width=size,
            observation_height=size,
        )

    def _joint_positions(self, observation) -> np.ndarray:
        return np.asarray(observation["agent_pos"], dtype=np.float64)

    def _camera_frame(self, observation) -> np.ndarray:
        return observation["pixels"]

    def block_keypoints(self) -> np.ndarray:
        """(16,) the T block's 8 keypoints, flattened: what an object tracker would report.

        Not an observation feature: lerobot-rollout only routes `.pos`/`.vel` scalars and cameras
        to a policy, so keypoint (`observation.environment_state`) checkpoints cannot be deployed
        through it. Benchmarks and scripts that drive the policy themselves use this.
        """
        env = self.env.unwrapped
        return env.get_keypoints(env._block_shapes).flatten().astype(np.float32)

    def render(self, size: int = 384) -> np.ndarray:
        """A larger RGB view of the scene for videos (not an observation)."""
        env = self.env.unwrapped
        env.visualization_width = env.visualization_height = size
        return np.ascontiguousarray(env.render()).copy()
