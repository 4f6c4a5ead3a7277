"""gym_aloha at a chosen control rate, observed through object state or through a small camera frame.

:class:`AlohaStateEnv` runs gym_aloha's own ``AlohaEnv`` (same MuJoCo model, physics, reward
and success rule) with its cameras switched off (:func:`lerobot_pam.aloha.env.set_cameras`
with no camera), and observes (``obs_type="state"``, the default)

  ``agent_pos`` (14,) float64: gym_aloha's ``agent_pos``, per arm (left first) 6 joint angles
      (rad) and the normalized gripper (0 closed .. 1 open), named :data:`STATE_NAMES`;
  ``environment_state`` (7,) or (14,) float64: the free objects' poses, gym_aloha's
      ``env_state`` (``qpos[16:]``): position xyz (m) then orientation quaternion wxyz, for the
      cube (TransferCube) or the peg then the socket (Insertion); named :data:`ENV_STATE_NAMES`.

or (``obs_type="pixels_agent_pos"``: what a real robot has, no object pose)

  ``agent_pos`` (14,) float64: as above;
  ``pixels`` ``{camera: (observation_height, observation_width, 3) uint8}``: the ``top`` camera,
      rendered at that size (96 x 128 by default), not rendered at 480 x 640 and resized.

Camera observations render without shadows and without multisampling unless asked
(``render_shadows``, ``render_antialias``; both default to on for state observations, whose
only frames are videos). With software OpenGL a 96 x 128 top frame then costs ~8 ms, against
~60 ms with gym_aloha's 4096^2 shadow map and 4x multisampling (2-vCPU AMD EPYC, llvmpipe). Both
settings are read once, when the first frame creates the GL context, and hold for every frame of
the env: observations and ``render()`` alike. The recorder builds its env from the same arguments,
so the frames it stores are the frames ``lerobot-eval`` shows the policy.

Control rate: each ``step(action)`` spans ``action_repeat`` (k) physics steps of 0.02 s, so the
policy runs at 50 / k Hz. ``action_interpolation`` says what the joint-position actuators are
commanded over those k steps:

  ``"linear"`` (default): a first-order hold, from the previous action (at reset: the arms'
      start pose) to the new one, reached at the k-th step: a piecewise-linear target stream,
      close to the expert's smooth 50 Hz plan;
  ``"hold"``: a zero-order hold, the new action at each of the k steps.

Measured with the scripted expert on seeds 0-7 (its 50 Hz plan, every k-th command sent):
linear succeeds 8/8 on both tasks at k = 5 and 10; hold succeeds 7/8 (k = 5) and 6/8 (k = 10)
on TransferCube and 0/8 on Insertion (both objects grasped, never inserted).

Over the k physics steps the reward is the maximum (TransferCube and Insertion reward a stage,
0..4) and ``info["is_success"]`` is True if any of them succeeded (gym_aloha: reward 4); the
episode then terminates, as gym_aloha's does. All k steps always run. A command that makes
MuJoCo diverge (``PhysicsError``) ends the episode as terminated and failed (reward 0,
``info["physics_error"] = True``) instead of raising; the next ``reset`` starts clean.

With state observations nothing is rendered while stepping. ``render()`` draws the ``top`` camera
on demand (what ``lerobot-eval`` calls for its videos), at ``visualization_height`` x ``visualization_width``.
With software OpenGL a 480x640 frame costs ~0.08 s, mostly gym_aloha's 4096^2 shadow map;
``render_shadows=False`` drops the shadows (measured: 0.03 s at 480x640, 0.02 s at 240x320).
``metadata["render_fps"]`` is the control rate, so videos play in real time.

The LeRobot env plugin ``lerobot_env_aloha_state`` (examples/) registers this env under
``--env.type=aloha_state``; :mod:`lerobot_pam.aloha.record` records datasets through it.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lerobot_pam.aloha import ensure_mujoco_gl
from lerobot_pam.aloha.expert import ENV_FPS, STATE_NAMES, TASK_PROMPTS, TASKS

POSE = ("x", "y", "z", "qw", "qx", "qy", "qz")  # a MuJoCo free joint's qpos: position, quaternion wxyz
OBJECTS = {"transfer_cube": ("cube",), "insertion": ("peg", "socket")}  # in qpos order
ENV_STATE_NAMES = {
    task: [f"{obj}_{field}" for obj in objects for field in POSE] for task, objects in OBJECTS.items()
}
GYM_TASKS = {gym_task: task for task, gym_task in TASKS.items()}  # "AlohaTransferCube-v0" -> "transfer_cube"
ACTION_REPEATS = tuple(k for k in range(1, ENV_FPS + 1) if ENV_FPS % k == 0)  # integer control rates
INTERPOLATIONS = ("linear", "hold")
OBS_TYPES = ("state", "pixels_agent_pos")
OBSERVATION_SIZE = (96, 128)  # camera observations: height, width (the 480 x 640 frame's aspect)


def task_name(task: str) -> str:
    """``transfer_cube`` / ``insertion`` for either spelling (the gym id's or the expert's)."""
    if task in TASKS:
        return task
    if task in GYM_TASKS:
        return GYM_TASKS[task]
    raise ValueError(f"Unknown ALOHA task {task!r}; choose one of {sorted(GYM_TASKS)} (or {sorted(TASKS)}).")


def check_action_repeat(action_repeat: int) -> int:
    if action_repeat not in ACTION_REPEATS:
        raise ValueError(
            f"action_repeat must divide gym_aloha's {ENV_FPS} Hz so the control rate is a whole fps: "
            f"one of {list(ACTION_REPEATS)}, got {action_repeat!r}."
        )
    return action_repeat


def check_choice(name: str, value: str, choices: tuple[str, ...], meaning: str = "") -> str:
    """`value` if it is one of `choices`, else a ValueError naming the option, the choices and `meaning`."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}{meaning}, got {value!r}.")
    return value


def check_interpolation(action_interpolation: str) -> str:
    return check_choice("action_interpolation", action_interpolation, INTERPOLATIONS)


def check_obs_type(obs_type: str) -> str:
    return check_choice("obs_type", obs_type, OBS_TYPES, " (object poses, or the top camera and the joints)")


def held_commands(
    previous: np.ndarray, action: np.ndarray, action_repeat: int, action_interpolation: str
) -> np.ndarray:
    """(k, 14) float32 actuator commands for the k physics steps of one control step; the last is `action`."""
    if action_interpolation == "hold":
        return np.repeat(action[None], action_repeat, axis=0)
    fractions = np.arange(1, action_repeat + 1, dtype=np.float64)[:, None] / action_repeat  # (k, 1)
    commands = previous.astype(np.float64) + fractions * (action.astype(np.float64) - previous)
    commands[-1] = action
    return commands.astype(np.float32)


class AlohaStateEnv(gym.Env):
    """gym_aloha TransferCube / Insertion observed through joint and object state (see module doc)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": ENV_FPS}

    def __init__(
        self,
        task: str = "transfer_cube",
        action_repeat: int = 1,
        action_interpolation: str = "linear",
        render_mode: str = "rgb_array",
        visualization_width: int = 640,
        visualization_height: int = 480,
        camera: str = "top",
        render_shadows: bool | None = None,
        obs_type: str = "state",
        observation_height: int = OBSERVATION_SIZE[0],
        observation_width: int = OBSERVATION_SIZE[1],
        render_antialias: bool | None = None,
    ):
        ensure_mujoco_gl()
        from gym_aloha.env import AlohaEnv

        from lerobot_pam.aloha.env import CAMERAS, set_cameras

        if render_mode != "rgb_array":
            raise ValueError(f"AlohaStateEnv renders rgb_array frames only, got render_mode={render_mode!r}.")
        if camera not in CAMERAS:
            raise ValueError(f"Unknown camera {camera!r}; gym_aloha's model has {list(CAMERAS)}.")
        self.task = task_name(task)
        self.task_description = TASK_PROMPTS[self.task]
        self.action_repeat = check_action_repeat(action_repeat)
        self.action_interpolation = check_interpolation(action_interpolation)
        self.obs_type = check_obs_type(obs_type)
        self.observation_height, self.observation_width = observation_height, observation_width
        for name, value in (
            ("observation_height", observation_height),
            ("observation_width", observation_width),
        ):
            if not isinstance(value, int) or not 8 <= value <= 1024:
                raise ValueError(f"{name} must be a whole number of pixels in 8..1024, got {value!r}.")
        self.render_mode = render_mode
        self.visualization_width, self.visualization_height, self.camera = (
            visualization_width,
            visualization_height,
            camera,
        )
        self.metadata = {**self.metadata, "render_fps": ENV_FPS // self.action_repeat}
        self._aloha = AlohaEnv(self.task, obs_type="pixels_agent_pos", render_mode=render_mode)
        set_cameras(self._aloha, ())  # observations render nothing
        self._env = (
            self._aloha._env
        )  # the dm_control env: the expert and the sketch projector read its physics
        full = self.obs_type == "state"  # only videos: gym_aloha's own look; observations: fast
        quality = self.physics.model.vis.quality  # read when the first render creates the GL context
        if not (full if render_shadows is None else render_shadows):
            quality.shadowsize = 0
        if not (full if render_antialias is None else render_antialias):
            quality.offsamples = 0
        agent_pos = spaces.Box(-1000.0, 1000.0, shape=(len(STATE_NAMES),), dtype=np.float64)
        if full:
            env_dim = len(ENV_STATE_NAMES[self.task])
            env_state = spaces.Box(-1000.0, 1000.0, shape=(env_dim,), dtype=np.float64)
            self.observation_space = spaces.Dict({"agent_pos": agent_pos, "environment_state": env_state})
        else:
            frame = spaces.Box(0, 255, shape=(observation_height, observation_width, 3), dtype=np.uint8)
            self.observation_space = spaces.Dict(
                {"agent_pos": agent_pos, "pixels": spaces.Dict({camera: frame})}
            )
        self.action_space = self._aloha.action_space
        self._last_observation: dict[str, np.ndarray] | None = None
        self._command: np.ndarray | None = None  # the last action sent (the interpolation's start)

    @property
    def physics(self):
        return self._env.physics

    def _observe(self, agent_pos: np.ndarray) -> dict:
        observation = {"agent_pos": np.asarray(agent_pos, dtype=np.float64).copy()}
        if self.obs_type == "state":
            observation["environment_state"] = np.asarray(
                self._env.task.get_env_state(self.physics), dtype=np.float64
            )
        else:
            frame = self._frame(self.observation_height, self.observation_width)
            observation["pixels"] = {self.camera: frame}
        self._last_observation = observation
        return observation

    def _frame(self, height: int, width: int) -> np.ndarray:
        """The camera's frame now, (height, width, 3) uint8, C-contiguous (MuJoCo can hand out negative strides)."""
        return np.ascontiguousarray(self.physics.render(height=height, width=width, camera_id=self.camera))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        observation, _ = self._aloha.reset(seed=seed)
        self._command = np.asarray(
            observation["agent_pos"], dtype=np.float64
        )  # the start pose the actuators hold
        return self._observe(observation["agent_pos"]), {"is_success": False, "physics_error": False}

    def step(self, action):
        from dm_control.rl.control import PhysicsError

        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"An ALOHA action is {self.action_space.shape} (14 joint targets), got shape {action.shape}."
            )
        if self._command is None:
            raise RuntimeError("AlohaStateEnv.step before reset: call env.reset() first.")
        best_reward, success = 0.0, False
        for command in held_commands(self._command, action, self.action_repeat, self.action_interpolation):
            try:
                observation, reward, _, _, info = self._aloha.step(command)
            except PhysicsError:
                return self._last_observation, 0.0, True, False, {"is_success": False, "physics_error": True}
            best_reward = max(best_reward, float(reward))
            success = success or bool(info["is_success"])
        self._command = action
        return (
            self._observe(observation["agent_pos"]),
            best_reward,
            success,
            False,
            {
                "is_success": success,
                "physics_error": False,
            },
        )

    def render(self) -> np.ndarray:
        """The camera frame now, (visualization_height, visualization_width, 3) uint8."""
        return self._frame(self.visualization_height, self.visualization_width)

    def close(self) -> None:
        self._aloha.close()
