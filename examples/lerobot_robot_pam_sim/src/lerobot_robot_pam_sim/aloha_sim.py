"""`AlohaSim`: gym_aloha's bimanual ViperX (insertion / transfer cube) as a 14-joint robot."""

from __future__ import annotations

import os

import numpy as np

from lerobot_robot_pam_sim._sim import SimRobot
from lerobot_robot_pam_sim.config_aloha_sim import AlohaSimConfig

# gym_aloha's joint order (gym_aloha.constants.JOINTS, = the lerobot/aloha_sim_* state order).
ALOHA_JOINTS = tuple(
    f"{side}_arm_{joint}"
    for side in ("left", "right")
    for joint in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
)
ALOHA_ENV_IDS = {
    "insertion": "gym_aloha/AlohaInsertion-v0",
    "transfer_cube": "gym_aloha/AlohaTransferCube-v0",
}


class AlohaSim(SimRobot):
    """Observation: 14 joint positions `left_arm_waist.pos` ... `right_arm_gripper.pos` and camera
    `top`; action: the same 14 joint targets (grippers normalized, 0 closed .. 1 open)."""

    config_class = AlohaSimConfig
    name = "aloha_sim"
    joint_names = ALOHA_JOINTS

    @property
    def camera_shape(self) -> tuple[int, int, int]:
        return (self.config.image_height, self.config.image_width, 3)

    def _make_env(self):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; read when dm_control is imported
        try:
            import gym_aloha  # noqa: F401  (registers gym_aloha/*)
            import gymnasium as gym
        except ImportError as error:
            raise ImportError(
                "aloha_sim needs gym_aloha: pip install -e 'examples/lerobot_robot_pam_sim[aloha]' "
                f"(or pip install 'lerobot[aloha]'). ({error})"
            ) from error
        env = gym.make(
            ALOHA_ENV_IDS[self.config.task],
            obs_type="pixels_agent_pos",
            render_mode="rgb_array",
            observation_width=self.config.image_width,
            observation_height=self.config.image_height,
        )
        try:
            env.reset(seed=self.config.seed)
        except Exception as error:  # no OpenGL context: EGL/OSMesa missing or MUJOCO_GL wrong
            env.close()
            raise RuntimeError(
                f"aloha_sim could not render with MuJoCo (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {error}. "
                "On a headless machine install an EGL driver (e.g. libegl1 + Mesa) and set MUJOCO_GL=egl, "
                "or MUJOCO_GL=osmesa with libosmesa6."
            ) from error
        return env

    @property
    def physics(self):
        """The dm_control Physics of the simulator (for forward kinematics and cameras)."""
        return self.env.unwrapped._env.physics

    def _joint_positions(self, observation) -> np.ndarray:
        return np.asarray(observation["agent_pos"], dtype=np.float64)

    def _camera_frame(self, observation) -> np.ndarray:
        return observation["pixels"]["top"]
