"""`--env.type=aloha_state`: the EnvConfig LeRobot's CLIs (lerobot-eval, lerobot-train's env eval) build from.

    lerobot-eval --policy.path=<ckpt> --env.type=aloha_state --env.task=AlohaTransferCube-v0 \\
        --env.action_repeat=5 --env.action_interpolation=linear --eval.n_episodes=50 --eval.batch_size=10 --seed=100000

- `task`: `AlohaTransferCube-v0` or `AlohaInsertion-v0`.
- `action_repeat` (k): each policy action spans k physics steps of 0.02 s, so the policy runs
  at `fps` = 50 / k (k must divide 50). Record the training data at the same rate and
  interpolation (`lerobot-pam-record-aloha --obs-type state --subsample k`). Over the k steps the
  reward is the maximum and success is any step's success.
- `action_interpolation`: `linear` (default; the actuators' target moves from the previous action
  to the new one over the k steps) or `hold` (the new action at every step).
- `episode_length`: control steps per episode (default: 8 s, 400 // k).
- `fps` follows from `action_repeat`; passing a different `--env.fps` is an error.

Features: `agent_pos` (14, the joint positions) -> `observation.state`; `environment_state`
(7: cube xyz + quaternion wxyz for TransferCube; 14: peg then socket for Insertion) ->
`observation.environment_state`; `action` (14). Frames are rendered only by `render()`
(lerobot-eval's videos of its first 10 episodes), at `visualization_height` x
`visualization_width`; `--env.render_shadows=false` makes them ~3x cheaper on a CPU.

`--env.obs_type=pixels_agent_pos`: the top camera and the joints, no object pose (what a real
robot has). `pixels/top` -> `observation.images.top`, rendered at `observation_height` x
`observation_width` (default 96 x 128), without shadows or multisampling unless
`--env.render_shadows` / `--env.render_antialias` say otherwise (~8 ms a frame on a CPU instead of
~60). Record the training data with `lerobot-pam-record-aloha --obs-type camera` at the same
size, rate and settings: the recorder builds the same env.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

ENV_FPS = 50  # gym_aloha's physics control rate (DT = 0.02 s)
EPISODE_SECONDS = 8
GYM_NAMESPACE = "lerobot_env_aloha_state"
TASKS = {"AlohaTransferCube-v0": "transfer_cube", "AlohaInsertion-v0": "insertion"}
INTERPOLATIONS = ("linear", "hold")  # lerobot_pam.aloha.state_env.INTERPOLATIONS
OBS_TYPES = ("state", "pixels_agent_pos")  # lerobot_pam.aloha.state_env.OBS_TYPES
CAMERA = "top"
ENV_STATE_DIMS = {"AlohaTransferCube-v0": 7, "AlohaInsertion-v0": 14}  # 7 per free object


@EnvConfig.register_subclass("aloha_state")
@dataclass
class AlohaStateEnvConfig(EnvConfig):
    task: str | None = "AlohaTransferCube-v0"
    action_repeat: int = 1
    action_interpolation: str = "linear"  # or "hold"
    fps: int | None = None  # = 50 // action_repeat
    episode_length: int | None = None  # control steps; default 8 s worth
    render_mode: str = "rgb_array"
    visualization_width: int = 640
    visualization_height: int = 480
    obs_type: str = "state"  # or "pixels_agent_pos": the top camera and the joints, no object pose
    observation_height: int = 96  # camera observations (pixels_agent_pos)
    observation_width: int = 128
    render_shadows: bool | None = None  # default: on for state (videos only), off for camera observations
    render_antialias: bool | None = None  # 4x multisampling; default as render_shadows
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(14,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(14,)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
            f"pixels/{CAMERA}": f"{OBS_IMAGES}.{CAMERA}",
        }
    )

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(
                f"--env.task={self.task!r} is not an aloha_state task; choose one of {list(TASKS)}."
            )
        if not isinstance(self.action_repeat, int) or self.action_repeat < 1 or ENV_FPS % self.action_repeat:
            raise ValueError(
                f"--env.action_repeat must divide gym_aloha's {ENV_FPS} Hz (1, 2, 5, 10, 25, 50), got {self.action_repeat!r}."
            )
        if self.action_interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"--env.action_interpolation must be one of {list(INTERPOLATIONS)}, got {self.action_interpolation!r}."
            )
        fps = ENV_FPS // self.action_repeat
        if self.fps is not None and self.fps != fps:
            raise ValueError(
                f"--env.fps={self.fps} contradicts --env.action_repeat={self.action_repeat} ({ENV_FPS} Hz / "
                f"{self.action_repeat} = {fps} fps); set the rate with --env.action_repeat only."
            )
        self.fps = fps
        if self.episode_length is None:
            self.episode_length = EPISODE_SECONDS * fps
        if self.episode_length < 1:
            raise ValueError(
                f"--env.episode_length counts control steps and must be >= 1, got {self.episode_length}."
            )
        if self.obs_type not in OBS_TYPES:
            raise ValueError(
                f"--env.obs_type must be one of {list(OBS_TYPES)} (object poses, or the top camera and the "
                f"joints), got {self.obs_type!r}."
            )
        if self.obs_type == "state":
            self.features["environment_state"] = PolicyFeature(
                type=FeatureType.ENV, shape=(ENV_STATE_DIMS[self.task],)
            )
        else:
            size = (self.observation_height, self.observation_width)
            if not all(isinstance(side, int) and 8 <= side <= 1024 for side in size):
                raise ValueError(
                    f"--env.observation_height/--env.observation_width must be 8..1024 pixels, got {size}."
                )
            self.features[f"pixels/{CAMERA}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(*size, 3))

    @property
    def package_name(self) -> str:
        return GYM_NAMESPACE  # importing it registers the gym ids

    @property
    def gym_kwargs(self) -> dict:
        return {
            "action_repeat": self.action_repeat,
            "action_interpolation": self.action_interpolation,
            "render_mode": self.render_mode,
            "visualization_width": self.visualization_width,
            "visualization_height": self.visualization_height,
            "render_shadows": self.render_shadows,
            "render_antialias": self.render_antialias,
            "obs_type": self.obs_type,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "max_episode_steps": self.episode_length,
        }
