"""`AlohaSimConfig` (`--robot.type=aloha_sim`)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.robots.config import RobotConfig

ALOHA_TASKS = ("insertion", "transfer_cube")


@RobotConfig.register_subclass("aloha_sim")
@dataclass
class AlohaSimConfig(RobotConfig):
    """gym_aloha as a robot: two ViperX 6-DoF arms with grippers (14 `.pos` joints), one camera.

    Joint commands are absolute joint angles (rad); grippers are normalized (0 closed, 1 open), as
    in gym_aloha and the lerobot/aloha_sim_* datasets. One `send_action` is one 50 Hz control step
    (run lerobot-rollout with `--fps=50`). Needs gym_aloha and a MuJoCo OpenGL backend; headless
    machines use EGL (`MUJOCO_GL=egl`, the default this robot sets when MUJOCO_GL is unset).
    """

    task: str = "insertion"  # "insertion" or "transfer_cube"
    seed: int = 100000
    episode_length: int = 400  # control steps after which the simulator resets itself (0: never)
    reset_on_success: bool = True
    camera: str = "top"
    image_height: int = 480
    image_width: int = 640
    summary_path: str | None = (
        None  # episodes and achieved control rate (JSON), after each episode and on disconnect
    )

    def __post_init__(self):
        super().__post_init__()
        if self.task not in ALOHA_TASKS:
            raise ValueError(f"aloha_sim task must be one of {ALOHA_TASKS}, got {self.task!r}")
