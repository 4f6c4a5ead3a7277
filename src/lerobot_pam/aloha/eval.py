"""``python -m lerobot_pam.aloha.eval``: ``lerobot-eval`` on gym_aloha, cheaper and crash-proof.

Two patches to gym_aloha, then LeRobot's own ``lerobot-eval`` main with the same arguments:

- gym_aloha's task renders three 480x640 cameras (top, angle, front_close) for every step's
  observation although its gym env returns only ``top``; with software OpenGL that triples the
  cost of an evaluation step. ``BimanualViperXTask.get_observation`` renders just ``top`` (the
  same call with the same arguments, so the frames the policy sees are the standard env's).
- A policy that commands violent jumps (an undertrained one, typically) can make MuJoCo diverge;
  dm_control then raises ``PhysicsError`` (mjWARN_BADQACC) from ``env.step`` and plain
  ``lerobot-eval`` dies, losing every episode. ``AlohaEnv.step`` instead ends that episode as
  terminated and failed (reward 0, ``info["physics_error"] = True``); the vector env's autoreset
  resets the physics before the next episode.

    python -m lerobot_pam.aloha.eval --policy.path=<ckpt> --env.type=aloha \\
        --env.task=AlohaTransferCube-v0 --eval.n_episodes=20 --eval.batch_size=10 --eval.use_async_envs=false

Keep ``--eval.use_async_envs=false``: async workers are fresh processes without the patch.
"""

from __future__ import annotations

import collections
import functools

from lerobot_pam.aloha import ensure_mujoco_gl


def patch_top_camera_only() -> None:
    """Make every gym_aloha task render only the top camera (idempotent)."""
    ensure_mujoco_gl()
    from gym_aloha.tasks.sim import BimanualViperXTask

    if getattr(BimanualViperXTask.get_observation, "_pam_top_only", False):
        return

    @functools.wraps(BimanualViperXTask.get_observation)
    def get_observation(self, physics):
        observation = collections.OrderedDict()
        observation["qpos"] = self.get_qpos(physics)
        observation["qvel"] = self.get_qvel(physics)
        observation["env_state"] = self.get_env_state(physics)
        observation["images"] = {"top": physics.render(height=480, width=640, camera_id="top")}
        return observation

    get_observation._pam_top_only = True
    BimanualViperXTask.get_observation = get_observation


def patch_physics_errors() -> None:
    """Turn a diverged simulation into a failed, terminated episode (idempotent)."""
    ensure_mujoco_gl()
    from dm_control.rl.control import PhysicsError
    from gym_aloha.env import AlohaEnv

    if getattr(AlohaEnv.step, "_pam_guarded", False):
        return
    step, reset = AlohaEnv.step, AlohaEnv.reset

    @functools.wraps(reset)
    def guarded_reset(self, *args, **kwargs):
        observation, info = reset(self, *args, **kwargs)
        self._pam_last_observation = observation
        return observation, info

    @functools.wraps(step)
    def guarded_step(self, action):
        try:
            observation, reward, terminated, truncated, info = step(self, action)
        except PhysicsError:
            return self._pam_last_observation, 0.0, True, False, {"is_success": False, "physics_error": True}
        self._pam_last_observation = observation
        return observation, reward, terminated, truncated, info

    guarded_step._pam_guarded = True
    AlohaEnv.step, AlohaEnv.reset = guarded_step, guarded_reset


def main() -> None:
    patch_top_camera_only()
    patch_physics_errors()
    from lerobot.scripts.lerobot_eval import main as lerobot_eval_main

    lerobot_eval_main()


if __name__ == "__main__":
    main()
