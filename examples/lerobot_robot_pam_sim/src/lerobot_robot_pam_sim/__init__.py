"""Simulated LeRobot robots: `pusht_sim` (gym_pusht) and `aloha_sim` (gym_aloha).

LeRobot's `register_third_party_plugins()` imports this module (the distribution is named
`lerobot_robot_pam_sim`); importing it registers both robot configs with `RobotConfig`, and
`make_robot_from_config` finds the robot classes next to them (`<Name>Config` -> `<Name>`).
Importing never imports a simulator: gym_pusht / gym_aloha load on `connect()`.
"""

from lerobot_robot_pam_sim.aloha_sim import AlohaSim
from lerobot_robot_pam_sim.config_aloha_sim import AlohaSimConfig
from lerobot_robot_pam_sim.config_pusht_sim import PushTSimConfig
from lerobot_robot_pam_sim.pusht_sim import PushTSim

__all__ = ["AlohaSim", "AlohaSimConfig", "PushTSim", "PushTSimConfig"]
