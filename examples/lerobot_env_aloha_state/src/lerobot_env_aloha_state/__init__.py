"""LeRobot env plugin `aloha_state`: gym_aloha at a chosen control rate, with object state or a small camera frame.

LeRobot's `register_third_party_plugins()` imports this module (the distribution is named
`lerobot_env_aloha_state`); importing it registers `AlohaStateEnvConfig` as
`--env.type=aloha_state` and the gym ids `lerobot_env_aloha_state/AlohaTransferCube-v0` and
`lerobot_env_aloha_state/AlohaInsertion-v0` (entry point `lerobot_pam.aloha.state_env:AlohaStateEnv`).
Importing loads neither MuJoCo nor gym_aloha; `gym.make` does.
"""

from gymnasium.envs.registration import register, registry

from lerobot_env_aloha_state.configuration import GYM_NAMESPACE, TASKS, AlohaStateEnvConfig

for _gym_task, _task in TASKS.items():
    if f"{GYM_NAMESPACE}/{_gym_task}" not in registry:
        register(
            id=f"{GYM_NAMESPACE}/{_gym_task}",
            entry_point="lerobot_pam.aloha.state_env:AlohaStateEnv",
            max_episode_steps=400,
            kwargs={"task": _task},
        )

__all__ = ["AlohaStateEnvConfig"]
