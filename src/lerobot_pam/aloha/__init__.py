"""Bimanual joint-space tasks in simulation: gym_aloha (MuJoCo) as a stand-in for a dual-arm rig.

Importing this package picks a headless OpenGL backend for MuJoCo when ``MUJOCO_GL`` is unset
(see :mod:`lerobot_pam.aloha.rendering`); it imports nothing heavy itself.

- :mod:`lerobot_pam.aloha.expert`: scripted experts (end-effector waypoints tracked with damped
  least-squares IK on each arm's 6 joints) for ``AlohaTransferCube-v0`` and ``AlohaInsertion-v0``.
- :mod:`lerobot_pam.aloha.record`: ``lerobot-pam-record-aloha``, demonstrations to a LeRobotDataset
  (camera frames, or object state with ``--obs-type state``).
- :mod:`lerobot_pam.aloha.state_env`: ``AlohaStateEnv``, gym_aloha observed through joint and object
  state (no camera), each action held ``action_repeat`` physics steps; LeRobot's
  ``--env.type=aloha_state`` (the ``lerobot_env_aloha_state`` plugin in examples/) builds it.
"""

from lerobot_pam.aloha.rendering import ensure_mujoco_gl

ensure_mujoco_gl()
