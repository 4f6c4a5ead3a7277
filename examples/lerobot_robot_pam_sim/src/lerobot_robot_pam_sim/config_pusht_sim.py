"""`PushTSimConfig` (`--robot.type=pusht_sim`)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.robots.config import RobotConfig


@RobotConfig.register_subclass("pusht_sim")
@dataclass
class PushTSimConfig(RobotConfig):
    """gym_pusht as a robot: a 2-DoF pusher (`x.pos`, `y.pos`) and one overhead camera.

    The pusher tracks the commanded position with gym_pusht's PD controller; one `send_action` is
    one 10 Hz control step of the simulator (run lerobot-rollout with `--fps=10`).
    """

    seed: int = 100000  # first episode's seed; each automatic reset uses the next one
    # Control steps after which the simulator resets itself (0: never); Push-T's time limit is 300.
    episode_length: int = 300
    reset_on_success: bool = True  # reset when the block covers the target (gym_pusht's success)
    camera: str = "top"  # camera name: the policy sees `observation.images.<camera>`
    image_size: int = 96  # camera resolution (Push-T policies are trained on 96 x 96)
    summary_path: str | None = (
        None  # episodes and achieved control rate (JSON), after each episode and on disconnect
    )
